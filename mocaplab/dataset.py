"""Datasets: one folder per recording, behind ``load_x`` / ``save_x`` pairs.

Layout (see the README's Conventions)::

    <dataset>/
      dataset.json        name, cameras, fps, interlacing, bar length, frame count
      calibration/<cam>/  reference-bar images (or calibration/<cam>.mp4 / .avi)
      frames/<cam>/       subject images (or frames/<cam>.mp4 / .avi)
      rig.json            calibration result
      truth/              synthetic datasets only: ground truth
      results/<stage>/    stage outputs (npz, no pickles); results/reports/<stage>.json
      exports/            bvh, glb, c3d, trc, ply

All file access of the package goes through this module and ``export``.  Every
write is atomic (a temporary file in the same folder, then a rename), so an
interrupted run never leaves a half-written file.  :class:`MemoryDataset` has
the same interface and keeps everything in memory, for tests.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
import warnings
import zipfile
import zlib
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from .camera import Rig
from .errors import DatasetError, FrameCountError, ImageError, RigError, RigFileError
from .rigfile import rig_from_dict, rig_from_toml, rig_to_dict, rig_to_toml

__all__ = [
    "BIT_DEPTHS",
    "Dataset",
    "DatasetMeta",
    "FrameSource",
    "MemoryDataset",
    "Probe",
    "atomic_write_bytes",
    "atomic_write_text",
    "bit_depth_of",
    "create_dataset",
    "probe",
    "read_frames",
    "read_image",
    "read_rig",
    "write_rig",
]

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".pgm", ".jpg", ".jpeg")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv")
KINDS = ("frames", "calibration", "background")


# -- atomic file writes ---------------------------------------------------------
def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # the writer's process id in the name: a file left by a killed writer is recognised as such
    # (remove_stale_temporaries) and a live writer's is never touched
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}.",
                               suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, _FILE_MODE)  # mkstemp makes private files; ours are ordinary ones
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


#: The random part of :func:`tempfile.mkstemp`'s names.
_MKSTEMP_NAME = re.compile(r"[a-z0-9_]{8}")


def remove_stale_temporaries(root: str | Path) -> list[Path]:
    """Remove the temporary files of :func:`atomic_write_bytes` whose writer died, under ``root``.

    Only files named ``.<name>.<pid>.<random>.tmp`` (``<random>`` the eight
    characters of :func:`tempfile.mkstemp`) whose process no longer exists on
    this machine are removed; returns them.  Other files of the dataset's
    folders, e.g. a user's ``.take.2024.v1.tmp`` beside the frames, are not
    touched.
    """
    out = []
    for p in Path(root).rglob(".*.tmp"):
        parts = p.name.split(".")
        if len(parts) < 5 or not _MKSTEMP_NAME.fullmatch(parts[-2]):
            continue
        try:
            pid = int(parts[-3])
        except ValueError:
            continue
        try:
            os.kill(pid, 0)
            continue
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        p.unlink(missing_ok=True)
        out.append(p)
    return out


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def _npz_bytes(arrays: Mapping[str, np.ndarray], compress: bool) -> bytes:
    import io

    buf = io.BytesIO()
    (np.savez_compressed if compress else np.savez)(buf, **{k: np.asarray(v)
                                                            for k, v in arrays.items()})
    return buf.getvalue()


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise DatasetError(f"{path}: file not found") from None
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as e:
        raise DatasetError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})") from None


# -- images and videos --------------------------------------------------------------
BIT_DEPTHS = (8, 10, 12, 14, 16)
"""The significant bits a 16-bit image file may hold (its values in ``0 .. 2**bits - 1``)."""


def _is_bit_depth(value) -> bool:
    """Whether ``value`` is None (not stated) or one of :data:`BIT_DEPTHS`."""
    return value is None or (not isinstance(value, bool) and value in BIT_DEPTHS)


def _decode_raw(path: Path) -> np.ndarray:
    """An image file's pixels as stored (8 or 16 bits, grey or colour)."""
    import cv2

    data = np.fromfile(path, dtype=np.uint8) if path.is_file() else None
    if data is None:
        raise ImageError(f"{path}: image file not found")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise ImageError(f"{path}: not a readable image (expected {', '.join(IMAGE_SUFFIXES)})")
    if img.dtype not in (np.uint8, np.uint16):
        raise ImageError(f"{path}: expected 8- or 16-bit pixels, got {img.dtype}")
    return img


def bit_depth_of(images) -> int:
    """The smallest of :data:`BIT_DEPTHS` that holds every value of 16-bit images.

    A camera's 10-, 12- or 14-bit pixels are stored in 16-bit files in one of
    two ways: scaled to the whole 16-bit range (PNG's rule; such files hold
    values above 2**14 and read as 16 bits) or as they come off the sensor, in
    the low bits (many machine-vision TIFFs).  Reading the second kind as 16
    bits would leave 16 grey levels of a 12-bit image.
    """
    top = max((int(np.max(a)) if np.size(a) else 0) for a in images)
    return next(b for b in BIT_DEPTHS if top < 1 << b)


def _to_8bit(img: np.ndarray, bits: int, path: Path, *, clip: bool = False) -> np.ndarray:
    """16-bit pixels of ``bits`` significant bits to 8 bits (their top 8 bits)."""
    if img.dtype == np.uint8:
        return img
    if bits == 16 or int(img.max(initial=0)) < 1 << bits:
        return (img >> (bits - 8)).astype(np.uint8)
    if not clip:
        raise ImageError(f"{path}: values up to {int(img.max())}, above the {bits}-bit range "
                         f"(0..{(1 << bits) - 1}) given by bit_depth")
    return np.minimum(img >> (bits - 8), 255).astype(np.uint8)


def read_image(path: str | Path, *, bit_depth: int | None = None) -> np.ndarray:
    """Read an image file as 8-bit grey, shape (H, W).

    Colour images are converted with :func:`mocaplab.images.to_grey`.
    16-bit files keep the top 8 of their ``bit_depth`` significant bits
    (one of :data:`BIT_DEPTHS`); by default the depth is the smallest that
    holds this image's values (:func:`bit_depth_of`).  A sequence should
    read every frame with one depth: :class:`FrameSource` finds it once for
    a folder, and ``dataset.json``'s ``bit_depth`` states it.

    Raises
    ------
    ImageError
        The file is missing or not an 8- or 16-bit image, ``bit_depth`` is
        not one of :data:`BIT_DEPTHS`, or the image holds values above it.
    """
    from .images import to_grey

    path = Path(path)
    if not _is_bit_depth(bit_depth):
        raise ImageError(f"bit_depth: expected one of {BIT_DEPTHS}, got {bit_depth!r}")
    img = _decode_raw(path)
    if img.dtype == np.uint16:
        img = _to_8bit(img, bit_depth_of([img]) if bit_depth is None else bit_depth, path)
    return to_grey(img, order="bgr")


def encode_png(image: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ImageError("could not encode image as PNG")
    return buf.tobytes()


def _check_frames(images) -> np.ndarray:
    """Images to save: uint8 of shape (T, H, W), else an ``ImageError`` that says what came."""
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim != 3:
        raise ImageError(f"images: expected uint8 of shape (T, H, W), got {images.dtype} "
                         f"{images.shape}")
    return images


def _image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES
                  and not p.name.startswith("."))


class FrameSource:
    """One camera's images, read one at a time when asked for, with a small cache.

    The way to stream a recording: memory holds the frames a stage asks for
    and the ``cache`` most recent ones, never the whole sequence.  Videos
    are decoded in order with a cursor (asking for the next frame, or one a
    few frames ahead, costs one decode each) and seek otherwise; image
    folders read one file per frame.  Colour is converted to 8-bit grey
    by OpenCV (:func:`mocaplab.images.to_grey`).

    Parameters
    ----------
    source : path or ndarray
        A folder of images (sorted by name), a video file, or an array of
        images (T, H, W) uint8 (what :class:`MemoryDataset` streams).
    cache : int
        How many decoded frames to keep (least recently used out first).
    name : str, optional
        How messages name the source (default: its path).
    bit_depth : int, optional
        The significant bits of a folder's 16-bit images (one of
        :data:`BIT_DEPTHS`; a value above it is an ``ImageError``).  By
        default the smallest depth that holds the values of the folder's
        first, middle and last images, found once and used for every frame,
        so that one grey level means the same in all of them (a later image
        brighter than those three is clipped at 255, with a warning).

    Attributes
    ----------
    kind : {"video", "images", "memory"}
    fps : float or None
        The frame rate a video's header gives (None for images).

    Examples
    --------
    >>> src = FrameSource(np.zeros((3, 4, 5), np.uint8))
    >>> len(src), src.size, src[2].shape
    (3, (5, 4), (4, 5))

    Notes
    -----
    ``src[i]`` is read-only (it is the cached frame itself): copy it to
    change it.  A cached frame whose file has changed since (size or
    modification time) is read again; :meth:`changed` says whether images
    were added, removed or a video rewritten.  The length of a video is its
    header's frame count (counted by decoding when the header has none); a
    video whose header overstates it raises
    :class:`~mocaplab.errors.FrameCountError` at the first frame it cannot
    decode.
    """

    def __init__(self, source, *, cache: int = 4, name: str | None = None,
                 bit_depth: int | None = None):
        import cv2

        if isinstance(cache, bool) or not isinstance(cache, int) or cache < 0:
            raise DatasetError(f"cache: expected a whole number of frames >= 0, got {cache!r}")
        if not _is_bit_depth(bit_depth):
            raise DatasetError(f"bit_depth: expected one of {BIT_DEPTHS} or None, "
                               f"got {bit_depth!r}")
        self._bits, self._bits_stated, self._clipped = bit_depth, bit_depth is not None, False
        self._cache: OrderedDict[int, tuple[Any, np.ndarray]] = OrderedDict()
        self._keep = cache
        self._cap = None
        self._next = 0
        self.fps: float | None = None
        self._size: tuple[int, int] | None = None
        self._size_from = "the header"
        if isinstance(source, np.ndarray):
            self.kind, self.path, self._array = "memory", None, _check_frames(source)
            self.name = name or "<memory>"
            self._count = len(source)
            self._size = (source.shape[2], source.shape[1])
            return
        path = Path(source)
        self.path, self.name = path, name or str(path)
        try:
            st = path.stat()
            self._opened = (st.st_size, st.st_mtime_ns)
        except OSError:
            self._opened = None
        if path.is_dir():
            self.kind, self._files = "images", _image_files(path)
            if not self._files:
                raise ImageError(f"{path}: no image files ({', '.join(IMAGE_SUFFIXES)})")
            self._count = len(self._files)
        elif path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES:
            self.kind = "video"
            self._open()
            cap = self._cap
            self._count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            fps = float(cap.get(cv2.CAP_PROP_FPS))
            self.fps = fps if math.isfinite(fps) and fps > 0 else None
            w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            self._size = (w, h) if w > 0 and h > 0 else None
            if self._count <= 0:  # no count in the header: count by decoding
                n = 0
                while cap.grab():
                    n += 1
                self._count = n
                self._rewind()
            if self._count == 0:
                raise ImageError(f"{path}: the video has no readable frames")
        elif path.exists():
            raise ImageError(f"{path}: expected an image folder or a video "
                             f"({', '.join(VIDEO_SUFFIXES)})")
        else:
            raise DatasetError(f"{path}: not found")

    @classmethod
    def from_array(cls, images, *, cache: int = 4, name: str | None = None) -> FrameSource:
        """Stream an array of images (T, H, W) uint8 (no copy)."""
        return cls(_check_frames(images), cache=cache, name=name)

    def __repr__(self) -> str:
        return f"FrameSource({self.name!r}, {self.kind}, {len(self)} frames)"

    def __len__(self) -> int:
        return self._count

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` of the frames."""
        if self._size is None:
            img = self[0]
            self._size = (img.shape[1], img.shape[0])
        return self._size

    def _open(self) -> None:
        import cv2

        self._cap = cv2.VideoCapture(str(self.path))
        self._next = 0
        if not self._cap.isOpened():
            self._cap = None
            raise ImageError(f"{self.path}: cannot open video")

    def _rewind(self) -> None:
        self._cap.release()
        self._open()

    def _stamp(self, i: int):
        """What changes when frame ``i``'s file does (size and modification time)."""
        if self.kind == "memory":
            return None
        try:
            st = (self._files[i] if self.kind == "images" else self.path).stat()
        except OSError:
            return None
        return (st.st_size, st.st_mtime_ns)

    def changed(self) -> bool:
        """Whether the files changed since the source was opened (new, removed or rewritten
        images; a rewritten video): open a new source then."""
        if self.kind == "memory":
            return False
        try:
            st = self.path.stat()
        except OSError:
            return True
        return (st.st_size, st.st_mtime_ns) != self._opened

    def _decode(self, i: int) -> np.ndarray:
        import cv2

        from .images import to_grey

        if self.kind == "memory":
            return self._array[i]
        if self.kind == "images":
            img = _decode_raw(self._files[i])
            if img.dtype == np.uint16:
                img = self._to_8bit(img, i)
            img = to_grey(img, order="bgr")
            if self._size is not None and img.shape != (self._size[1], self._size[0]):
                raise ImageError(f"{self._files[i]}: image size {self._size} expected (as "
                                 f"{self._size_from}), got {img.shape[::-1]}")
            return img
        if self._cap is None:
            self._open()
        if not self._next <= i <= self._next + 16:  # behind the cursor, or far ahead: seek
            if i == 0:
                self._rewind()
            else:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, i)
                self._next = i
        cap = self._cap
        while self._next < i:
            if not cap.grab():
                break
            self._next += 1
        ok, img = cap.read() if self._next == i else (False, None)
        if not ok:
            self._next = -(1 << 30)  # unknown position: seek next time
            raise FrameCountError(f"{self.path}: cannot decode frame {i} (the header says "
                                  f"{self._count} frames)")
        self._next = i + 1
        return to_grey(img, order="bgr")

    @property
    def bit_depth(self) -> int | None:
        """The significant bits of a folder's 16-bit images: as given, else as found
        once a 16-bit image was read; None for 8-bit images, videos and arrays."""
        return self._bits

    def _to_8bit(self, img: np.ndarray, i: int) -> np.ndarray:
        """Frame ``i``'s 16-bit pixels at the folder's one bit depth (see ``bit_depth``)."""
        if self._bits is None:
            n = len(self._files)
            picks = sorted({0, n // 2, n - 1})
            self._bits = bit_depth_of(img if j == i else _decode_raw(self._files[j])
                                      for j in picks)
        out = _to_8bit(img, self._bits, self._files[i], clip=not self._bits_stated)
        if not self._clipped and int(img.max(initial=0)) >= 1 << self._bits:
            self._clipped = True
            warnings.warn(f"{self._files[i]}: values up to {int(img.max())} lie above the "
                          f"{self._bits}-bit range found from the folder's first, middle and "
                          f"last images and are clipped at 255; state bit_depth in "
                          f"dataset.json to read every frame at one depth", stacklevel=4)
        return out

    def __getitem__(self, index) -> np.ndarray:
        """Frame ``index`` (negative counts from the end), (H, W) uint8, read-only."""
        if isinstance(index, bool) or not isinstance(index, int | np.integer):
            raise DatasetError(f"index: expected a frame number, got {index!r}")
        i = int(index) + (self._count if index < 0 else 0)
        if not 0 <= i < self._count:
            raise FrameCountError(f"{self.name}: asked for frame {int(index)}, there are "
                                  f"{self._count} (0..{self._count - 1})")
        stamp = self._stamp(i)
        hit = self._cache.get(i)
        if hit is not None and hit[0] == stamp:
            self._cache.move_to_end(i)
            return hit[1]
        if hit is not None and self.kind == "video":  # the video was rewritten: decode anew
            self.close()
        img = self._decode(i)
        if self.kind == "memory":
            img = img.view()
        if self._size is None:
            self._size = (img.shape[1], img.shape[0])
            if self.kind == "images":
                self._size_from = self._files[i].name
        img.flags.writeable = False
        if self._keep:
            self._cache[i] = (stamp, img)
            while len(self._cache) > self._keep:
                self._cache.popitem(last=False)
        return img

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def read(self, frames: Sequence[int] | None = None) -> np.ndarray:
        """Several frames as one array (T, H, W) uint8, decoded in order, written in place."""
        idx = list(range(len(self))) if frames is None else [int(i) for i in frames]
        if not idx:
            return np.zeros((0, self.size[1], self.size[0]), np.uint8)
        out = None
        for pos in np.argsort(idx, kind="stable"):  # decode in order, place where asked
            img = self[idx[pos]]
            if out is None:
                out = np.empty((len(idx), *img.shape), np.uint8)
            out[pos] = img
        return out

    def close(self) -> None:
        """Release the video decoder and the cache (reopened when asked again)."""
        if self._cap is not None:
            self._cap.release()
            self._cap = None
        self._cache.clear()

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        cap = getattr(self, "_cap", None)
        if cap is not None:
            cap.release()

    def __getstate__(self):  # a decoder does not travel to another process; it is reopened
        state = dict(self.__dict__)
        state["_cap"], state["_cache"], state["_next"] = None, OrderedDict(), 0
        return state


def read_frames(source: str | Path, *, frames: Sequence[int] | None = None,
                bit_depth: int | None = None) -> np.ndarray:
    """Read a camera's frames from an image folder or a video file.

    Parameters
    ----------
    source : path
        A folder of images (sorted by name) or a video file.
    frames : sequence of int, optional
        Which frames to read (default all).
    bit_depth : int, optional
        The significant bits of 16-bit images (see :class:`FrameSource`).

    Returns
    -------
    images : ndarray of uint8, shape (T, H, W)

    See Also
    --------
    FrameSource : the same files one frame at a time.
    """
    src = FrameSource(source, cache=0, bit_depth=bit_depth)
    try:
        if frames is not None and any(not 0 <= int(i) < len(src) for i in frames):
            raise FrameCountError(f"{source}: asked for frames up to {max(frames)}, the "
                                  f"{'folder' if src.kind == 'images' else 'video'} has {len(src)}")
        return src.read(frames)
    finally:
        src.close()


# -- rig files ------------------------------------------------------------------------------
def read_rig(path: str | Path) -> Rig:
    """Read a rig from ``rig.json`` (the project's format) or an anipose ``.toml``."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise RigFileError(f"{path}: rig file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise RigFileError(f"{path}: cannot read ({e})") from None
    if path.suffix.lower() == ".toml":
        return rig_from_toml(text, source=str(path))
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise RigFileError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    return rig_from_dict(d, source=str(path))


def write_rig(path: str | Path, rig: Rig) -> None:
    """Write a rig as ``.json`` (the project's format) or ``.toml`` (anipose), by suffix."""
    path = Path(path)
    if path.suffix.lower() == ".toml":
        atomic_write_text(path, rig_to_toml(rig))
    else:
        atomic_write_text(path, json.dumps(rig_to_dict(rig), indent=2) + "\n")


# -- metadata -----------------------------------------------------------------------------
@dataclass(frozen=True)
class DatasetMeta:
    """The contents of ``dataset.json``.

    Attributes
    ----------
    name : str
    cameras : tuple of str
        Camera names, in rig order (left to right); also the image folder names.
    fps : float
        Frames per second.
    frame_count : int
    image_size : tuple of int
        ``(width, height)`` of a full frame; with cameras of different sizes,
        the largest width and the largest height (the size of the padded
        stacks of :meth:`Dataset.load_frames`).
    interlaced : bool
        Frames hold two fields exposed ``field_delay`` seconds apart.
    parity : int
        The field that is processed, ``frame[parity::2]``.
    first_field : int
        The parity of the field exposed first (at the frame's time stamp).
    field_delay : float
        Seconds between the two fields.
    bar_length : float or None
        Distance between the reference bar's targets (metres), if recorded.
    source : str
        Where the data came from.
    extra : mapping
        Anything else (e.g. ``focal_guess``, pixels, for the calibration).
    image_sizes : tuple of (int, int)
        ``(width, height)`` per camera, in camera order, when the cameras'
        sizes differ; empty when every camera has ``image_size``.  In
        ``dataset.json``, ``image_size`` is then an object naming each camera's
        size: ``{"left": [1920, 1080], "center": [1916, 1080], ...}``.
        Use :meth:`size_of` for one camera's size.
    files : mapping
        Image folders or videos kept outside the usual places, by kind and
        camera: ``{"frames": {"left": "/data/left.mp4"}}``; a relative path
        is relative to the dataset folder.  Written by ``mocaplab new``.
    bit_depth : int or None
        The significant bits of 16-bit image files, one of :data:`BIT_DEPTHS`
        (12 for a 12-bit camera whose files hold 0..4095); every frame keeps
        its top 8 bits.  None (the default, and no field in ``dataset.json``):
        found per camera from its first, middle and last images
        (:class:`FrameSource`).  Unused for 8-bit images and videos.
    """

    name: str
    cameras: tuple[str, ...]
    fps: float
    frame_count: int
    image_size: tuple[int, int]
    interlaced: bool = False
    parity: int = 0
    first_field: int = 0
    field_delay: float = 0.02
    bar_length: float | None = None
    calibration_count: int = 0
    source: str = ""
    extra: Mapping[str, Any] = field(default_factory=dict)
    image_sizes: tuple[tuple[int, int], ...] = ()
    files: Mapping[str, Mapping[str, str]] = field(default_factory=dict)
    bit_depth: int | None = None

    def __post_init__(self):
        if not _is_bit_depth(self.bit_depth):
            raise DatasetError(f"bit_depth: expected one of {BIT_DEPTHS} or None, "
                               f"got {self.bit_depth!r}")
        cams = tuple(self.cameras)
        object.__setattr__(self, "cameras", cams)
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        sizes = tuple(tuple(int(v) for v in wh) for wh in self.image_sizes)
        if sizes and len(sizes) != len(cams):
            raise DatasetError(f"image_sizes: expected one (width, height) per camera "
                               f"({len(cams)}), got {len(sizes)}")
        if sizes and any(len(wh) != 2 or min(wh) <= 0 for wh in sizes):
            raise DatasetError(f"image_sizes: expected (width, height) pairs > 0, got {sizes}")
        if sizes and len(set(sizes)) == 1:
            sizes = ()
        if sizes:
            largest = (max(w for w, _ in sizes), max(h for _, h in sizes))
            if self.image_size != largest:
                raise DatasetError(f"image_size: expected the largest width and height of "
                                   f"image_sizes {largest}, got {self.image_size}")
        elif self.image_sizes and self.image_size != tuple(self.image_sizes[0]):
            raise DatasetError(f"image_size: expected the cameras' size {tuple(self.image_sizes[0])}"
                               f", got {self.image_size}")
        object.__setattr__(self, "image_sizes", sizes)
        object.__setattr__(self, "files", {k: dict(v) for k, v in self.files.items()})

    def size_of(self, camera: str) -> tuple[int, int]:
        """``(width, height)`` of one camera's full frames."""
        if camera not in self.cameras:
            raise DatasetError(f"camera {camera!r} is not in dataset.json "
                               f"(cameras: {list(self.cameras)})")
        return self.image_sizes[self.cameras.index(camera)] if self.image_sizes else self.image_size

    def to_dict(self) -> dict:
        d = asdict(self)
        d["cameras"] = list(self.cameras)
        del d["image_sizes"]
        d["image_size"] = ({c: list(wh) for c, wh in zip(self.cameras, self.image_sizes,
                                                         strict=True)}
                           if self.image_sizes else list(self.image_size))
        if not self.files:
            del d["files"]
        if self.bit_depth is None:
            del d["bit_depth"]
        d["format"] = "mocaplab-dataset"
        d["version"] = 1
        return d

    @classmethod
    def from_dict(cls, d: Mapping, *, source: str = "dataset.json") -> DatasetMeta:
        """Validate and read ``dataset.json``'s object.

        Types are strict (a boolean is ``true`` or ``false``, never the string
        ``"false"``; numbers are finite), and a key this version does not know
        is a warning naming it (it would otherwise be silently ignored).

        Raises
        ------
        DatasetError
            Naming ``source`` and the field, with what was expected and what came.
        """
        if not isinstance(d, Mapping):
            raise DatasetError(f"{source}: expected a JSON object, got {type(d).__name__}")

        def bad(key, what, v):
            return DatasetError(f"{source}: field {key!r}: expected {what}, got {v!r}")

        def number(key, v, what):
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise bad(key, what, v)
            return v

        def need(key, what):
            if key not in d:
                raise DatasetError(f"{source}: missing field {key!r} ({what})")
            return d[key]

        def whole(key, v, what, lo):
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise bad(key, what, v)
            return v

        unknown = sorted(set(d) - _META_KEYS)
        if unknown:
            warnings.warn(f"{source}: unknown field(s) {unknown} ignored (known: "
                          f"{sorted(_META_KEYS)})", stacklevel=3)
        fmt = d.get("format", "mocaplab-dataset")
        if fmt != "mocaplab-dataset":
            raise bad("format", "'mocaplab-dataset'", fmt)
        name = need("name", "a string")
        if not isinstance(name, str):
            raise bad("name", "a string", name)
        cams = need("cameras", "a list of camera names")
        if (not isinstance(cams, list) or not cams or not all(isinstance(c, str) and c for c in cams)
                or len(set(cams)) != len(cams)):
            raise bad("cameras", "a list of unique non-empty names", cams)
        size = need("image_size", "[width, height]")

        def pair(v):
            return (isinstance(v, list) and len(v) == 2
                    and all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in v))

        sizes = ()
        if isinstance(size, Mapping):
            if set(size) != set(cams) or not all(pair(v) for v in size.values()):
                raise bad("image_size", f"[width, height] in whole pixels > 0, or an object of "
                          f"such pairs for exactly the cameras {cams}", size)
            sizes = tuple(tuple(size[c]) for c in cams)
            size = [max(w for w, _ in sizes), max(h for _, h in sizes)]
        elif not pair(size):
            raise bad("image_size", "[width, height] in whole pixels > 0 (or an object of such "
                      "pairs, one per camera)", size)
        files = d.get("files", {})
        if (not isinstance(files, Mapping)
                or not all(k in KINDS and isinstance(v, Mapping) and set(v) <= set(cams)
                           and all(isinstance(f, str) and f for f in v.values())
                           for k, v in files.items())):
            raise bad("files", f"an object {{kind: {{camera: path}}}} with kinds in {KINDS} and "
                      "cameras of 'cameras'", files)
        fps = number("fps", need("fps", "frames per second"), "frames per second > 0")
        if fps <= 0:
            raise bad("fps", "frames per second > 0", fps)
        count = whole("frame_count", need("frame_count", "a whole number"), "a whole number >= 0", 0)
        interlaced = d.get("interlaced", False)
        if not isinstance(interlaced, bool):
            raise bad("interlaced", "true or false", interlaced)
        parity = d.get("parity", 0)
        first = d.get("first_field", 0)
        for key, v in (("parity", parity), ("first_field", first)):
            if isinstance(v, bool) or v not in (0, 1):
                raise bad(key, "0 or 1", v)
        delay = number("field_delay", d.get("field_delay", 0.02), "seconds > 0")
        if delay <= 0:
            raise bad("field_delay", "seconds > 0", delay)
        bar = d.get("bar_length")
        if bar is not None and number("bar_length", bar, "metres > 0") <= 0:
            raise bad("bar_length", "metres > 0", bar)
        calib = whole("calibration_count", d.get("calibration_count", 0), "a whole number >= 0", 0)
        src = d.get("source", "")
        if not isinstance(src, str):
            raise bad("source", "a string", src)
        extra = d.get("extra", {})
        if not isinstance(extra, Mapping):
            raise bad("extra", "an object", extra)
        bits = d.get("bit_depth")
        if not _is_bit_depth(bits):
            raise bad("bit_depth", f"one of {list(BIT_DEPTHS)} (the significant bits of "
                      "16-bit image files) or null", bits)
        return cls(
            name=name, cameras=tuple(cams), fps=float(fps), frame_count=count,
            image_size=(size[0], size[1]), interlaced=interlaced, parity=parity, first_field=first,
            field_delay=float(delay), bar_length=None if bar is None else float(bar),
            calibration_count=calib, source=src, extra=dict(extra), image_sizes=sizes,
            files=files, bit_depth=None if bits is None else int(bits))


_META_KEYS = frozenset(f.name for f in fields(DatasetMeta)) | {"format", "version"}


# -- the dataset ----------------------------------------------------------------------------
class _Base:
    """What :class:`Dataset` and :class:`MemoryDataset` share: checks over the raw accessors.

    Images are read through one :class:`FrameSource` per kind and camera,
    opened on first use and kept (:meth:`source`); :meth:`close` releases
    them.
    """

    #: Decoded frames each camera's source keeps (see :class:`FrameSource`).
    frame_cache = 4
    #: The background model is the median of at most this many images, evenly spaced.
    background_frames = 100

    # -- streaming: one frame at a time -------------------------------------------------
    def _sources(self) -> dict:
        return self.__dict__.setdefault("_open_sources", {})

    def source(self, camera: str, *, kind: str = "frames") -> FrameSource:
        """The lazy sequence of one camera's images (opened once, then kept).

        Checked on opening against ``dataset.json``: the number of images
        (:class:`~mocaplab.errors.FrameCountError`) and the image size
        (:class:`~mocaplab.errors.ImageError`), each naming the camera's
        folder or file.
        """
        meta = self.load_meta()
        if kind not in KINDS:
            raise DatasetError(f"kind: expected one of {KINDS}, got {kind!r}")
        if camera not in meta.cameras:
            raise DatasetError(f"camera {camera!r} is not in dataset.json "
                               f"(cameras: {list(meta.cameras)})")
        cache = self._sources()
        src = cache.get((kind, camera))
        if src is not None and src.changed():
            src.close()
            src = None
        if src is None:
            src = self._open_source(kind, camera)
            W, H = meta.size_of(camera)
            if src.size != (W, H):
                raise ImageError(f"{src.name}: images are {src.size[0]}x{src.size[1]}, "
                                 f"dataset.json says image_size {W}x{H}"
                                 + (f" for camera {camera!r}" if meta.image_sizes else ""))
            want = {"frames": meta.frame_count, "calibration": meta.calibration_count}.get(kind)
            if want and len(src) != want:
                raise FrameCountError(f"{src.name}: {len(src)} images, dataset.json says {want}")
            cache[(kind, camera)] = src
        return src

    def _check_cameras_agree(self, kind: str) -> list[FrameSource]:
        """Every camera's source, after checking that counts and video rates agree."""
        meta = self.load_meta()
        srcs = [self.source(c, kind=kind) for c in meta.cameras]
        counts = {c: len(x) for c, x in zip(meta.cameras, srcs, strict=True)}
        if len(set(counts.values())) > 1:
            raise FrameCountError(f"{self._where(kind)}: cameras disagree on the number of "
                                  f"images: {counts}")
        rates = [(c, x) for c, x in zip(meta.cameras, srcs, strict=True) if x.fps is not None]
        for c, x in rates[1:]:
            c0, x0 = rates[0]
            if abs(x.fps / x0.fps - 1) > 1e-4:
                raise FrameCountError(f"{x.name}: camera {c!r} records {x.fps:g} frames per "
                                      f"second, camera {c0!r} ({x0.name}) {x0.fps:g}: the "
                                      "cameras' videos must have one frame rate")
        return srcs

    def frame(self, camera: str, index: int, *, kind: str = "frames") -> np.ndarray:
        """One full frame of one camera, (H, W) uint8, read-only (see :class:`FrameSource`)."""
        return self.source(camera, kind=kind)[index]

    def field(self, camera: str, index: int, *, kind: str = "frames") -> np.ndarray:
        """One processed image: the field ``frame[parity::2]`` of interlaced video, else the frame.

        The image the stages measure in, in the coordinates of
        :meth:`load_field_rig`.
        """
        from .images import field as take_field

        meta = self.load_meta()
        img = self.frame(camera, index, kind=kind)
        return take_field(img, meta.parity) if meta.interlaced else img

    def frames_at(self, index: int, *, kind: str = "frames") -> list[np.ndarray]:
        """Frame ``index`` of every camera, in camera order: C arrays (H_c, W_c) uint8.

        A list, since cameras may differ in size; ``np.stack`` it when they
        do not, or :func:`mocaplab.images.stack_padded`.  A stage that walks
        through the sequence (frame i and i + 1 of every camera, then i + 1
        and i + 2, ...) reads each frame once: the sources cache the latest
        few.
        """
        self._check_cameras_agree(kind)
        return [self.frame(c, index, kind=kind) for c in self.load_meta().cameras]

    def fields_at(self, index: int, *, kind: str = "frames") -> list[np.ndarray]:
        """The processed image (see :meth:`field`) of every camera at frame ``index``."""
        self._check_cameras_agree(kind)
        return [self.field(c, index, kind=kind) for c in self.load_meta().cameras]

    def close(self) -> None:
        """Release every open video decoder and frame cache (they reopen when needed)."""
        for src in self._sources().values():
            src.close()
        self._sources().clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _forget(self, kind: str, camera: str) -> None:
        """Images of ``camera`` changed: drop its open source and its kept background."""
        src = self._sources().pop((kind, camera), None)
        if src is not None:
            src.close()
        self.__dict__.setdefault("_backgrounds", {}).pop(camera, None)

    # -- whole sequences ------------------------------------------------------------------
    def load_frames(self, camera: str | None = None, *, kind: str = "frames",
                    frames: Sequence[int] | None = None) -> np.ndarray:
        """Images of one camera (T, H, W) or of all cameras (T, C, H, W), uint8.

        Cameras of different sizes are stacked padded: each camera's image
        sits at the top left of the (T, C, H, W) array, whose H and W are the
        largest of all cameras (``dataset.json``'s ``image_size``), and the
        rest is 0.  Pixel coordinates are those of each camera's own image;
        its size is ``meta.size_of(camera)`` (and the rig's ``Camera.size``).

        Raises :class:`FrameCountError` when cameras disagree on the number of
        frames (or with ``dataset.json``), or their videos on the frame rate,
        and :class:`ImageError` when sizes disagree with ``dataset.json``.
        """
        if camera is not None:
            return self.source(camera, kind=kind).read(frames)
        meta = self.load_meta()
        srcs = self._check_cameras_agree(kind)
        idx = list(range(len(srcs[0]))) if frames is None else [int(i) for i in frames]
        W, H = meta.image_size
        out = (np.zeros if meta.image_sizes else np.empty)((len(idx), len(srcs), H, W), np.uint8)
        for c, src in enumerate(srcs):
            w, h = src.size
            for pos in np.argsort(idx, kind="stable"):
                out[pos, c, :h, :w] = src[idx[pos]]
        return out

    def load_field(self, camera: str | None = None, **kw) -> np.ndarray:
        """The processed field ``frame[parity::2]`` of the frames (see :meth:`load_frames`)."""
        from .images import field as take_field

        meta = self.load_meta()
        imgs = self.load_frames(camera, **kw)
        return take_field(imgs, meta.parity) if meta.interlaced else imgs

    def input_fingerprint(self, kind: str = "frames") -> str:
        """A digest of every camera's input files of ``kind`` (names, sizes, modification
        times; in memory, a version counter): changes when any image changes."""
        meta = self.load_meta()
        parts = [(c, self._fingerprint(kind, c)[1:]) for c in meta.cameras]
        return _key_text(parts)

    def remove_stale_temporaries(self) -> list:
        """Remove the temporary files interrupted writes into this dataset left behind
        (nothing to do in memory)."""
        return []

    def load_field_rig(self, rig: Rig | None = None) -> Rig:
        """The rig in the coordinates of the processed images (field or frame)."""
        meta = self.load_meta()
        rig = self.load_rig() if rig is None else rig
        return rig.field(meta.parity) if meta.interlaced else rig

    # -- the background model ---------------------------------------------------------------
    def has_images(self, camera: str, *, kind: str = "frames") -> bool:
        """Whether the dataset holds images of ``kind`` for ``camera`` (without reading them)."""
        return self._has_source(kind, camera)

    def background(self, camera: str) -> np.ndarray:
        """The empty scene as one camera sees it, in processed images: (H, W) float32.

        The temporal median (:func:`mocaplab.images.median_background`) of
        the camera's empty-scene recording ``background/<camera>/`` (or
        ``background/<camera>.mp4``) when there is one, else of its frames;
        of at most :attr:`background_frames` images, evenly spaced.
        Computed once and kept in ``results/background/<camera>.npz`` with a
        fingerprint of the images it came from: changed images are computed
        again, and a file that does not read back is computed again with a
        warning.
        """
        from .images import field as take_field
        from .images import median_background

        meta = self.load_meta()
        kind = "background" if self.has_images(camera, kind="background") else "frames"
        src = self.source(camera, kind=kind)
        n = len(src)
        idx = (np.arange(n) if n <= self.background_frames else
               np.unique(np.linspace(0, n - 1, self.background_frames).round().astype(int)))
        key = _key_text(self._fingerprint(kind, camera), meta.interlaced, meta.parity, idx.tolist())
        kept = self.__dict__.setdefault("_backgrounds", {})
        if kept.get(camera, (None,))[0] == key:
            return kept[camera][1]
        rel = f"results/background/{camera}"
        bg = None
        if self.has_arrays(rel):
            try:
                old = self.load_arrays(rel)
                if str(old.get("key", "")) == key and old["background"].shape[::-1] == (
                        src.size[0], (src.size[1] - meta.parity + 1) // 2 if meta.interlaced
                        else src.size[1]):
                    bg = old["background"].astype(np.float32)
            except (DatasetError, KeyError) as e:
                warnings.warn(f"{rel}.npz: {e}; computing the background again", stacklevel=2)
        if bg is None:
            w, h = src.size
            rows = (h - meta.parity + 1) // 2 if meta.interlaced else h
            stack = np.empty((len(idx), rows, w), np.uint8)
            for pos, i in enumerate(idx):
                img = src[int(i)]
                stack[pos] = take_field(img, meta.parity) if meta.interlaced else img
            bg = median_background(stack)
            del stack
            self.save_arrays(rel, {"background": bg, "key": np.array(key),
                                   "source": np.array(kind)})
        kept[camera] = (key, bg)
        return bg

    def foreground_mask(self, camera: str, index: int, *, threshold: float = 12.0,
                        min_area: int = 200) -> np.ndarray:
        """The subject in one processed image (see :meth:`field`): (H, W) bool.

        :func:`mocaplab.images.subtract_background` of the camera's kept
        :meth:`background`; equal to :func:`mocaplab.images.foreground_mask`
        of the whole processed sequence when there is no empty-scene
        recording and the sequence is no longer than :attr:`background_frames`.
        """
        from .images import subtract_background

        return subtract_background(self.field(camera, index), self.background(camera),
                                   threshold=threshold, min_area=min_area)

    # -- the rig against the dataset ------------------------------------------------------
    def check_rig(self, rig: Rig, name: str = "rig.json") -> Rig:
        """``rig`` if its cameras are the dataset's (names, order, full-frame sizes), else a
        :class:`~mocaplab.errors.RigError` naming the rig file and ``dataset.json``."""
        meta = self.load_meta()
        where = f"{self._path(name)} against {self._path('dataset.json')}"
        if rig.names != list(meta.cameras):
            what = ("the same cameras in another order" if sorted(rig.names) == sorted(meta.cameras)
                    else "other cameras")
            raise RigError(f"{where}: the rig has cameras {rig.names}, the dataset "
                           f"{list(meta.cameras)} ({what})")
        for cam in rig:
            if cam.size != meta.size_of(cam.name):
                W, H = meta.size_of(cam.name)
                raise RigError(f"{where}: camera {cam.name!r} is {cam.width}x{cam.height} in the "
                               f"rig, {W}x{H} in the dataset")
        return rig


def _key_text(*parts) -> str:
    import hashlib

    return hashlib.sha256(json.dumps(parts, default=str).encode()).hexdigest()[:20]


class Dataset(_Base):
    """A dataset folder (see the module docstring for the layout)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r})"

    def __reduce__(self):
        # a dataset travels to another process or machine as its path: open sources and kept
        # backgrounds are not shipped, the receiver reads what it needs from the folder
        return (type(self), (self.root,))

    def _where(self, kind: str, camera: str | None = None) -> str:
        return str(self.root / kind / camera) if camera else str(self.root / kind)

    # metadata
    def load_meta(self) -> DatasetMeta:
        path = self.root / "dataset.json"
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: dataset folder not found")
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise DatasetError(f"{path}: missing (every dataset folder has a dataset.json)") from None
        except UnicodeDecodeError:
            raise DatasetError(f"{path}: not UTF-8 text (expected JSON)") from None
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
        return DatasetMeta.from_dict(d, source=str(path))

    def save_meta(self, meta: DatasetMeta) -> None:
        atomic_write_text(self.root / "dataset.json", json.dumps(meta.to_dict(), indent=2) + "\n")

    def _path(self, name: str) -> str:
        return str(self.root / name)

    # images
    def _camera_source(self, kind: str, camera: str) -> Path:
        files = self.load_meta().files.get(kind, {})
        if camera in files:
            path = self.root / files[camera]  # an absolute path stays itself
            if not path.exists():
                raise DatasetError(f"{path}: not found (dataset.json's files.{kind}.{camera})")
            return path
        folder = self.root / kind / camera
        if folder.is_dir():
            return folder
        for suffix in VIDEO_SUFFIXES:
            video = self.root / kind / f"{camera}{suffix}"
            if video.is_file():
                return video
        raise DatasetError(f"{folder}: missing camera folder (or {camera}.mp4/.avi) for camera "
                           f"{camera!r} of dataset.json")

    def camera_path(self, camera: str, *, kind: str = "frames") -> Path:
        """The image folder or video file ``camera``'s images of ``kind`` are read from."""
        return self._camera_source(kind, camera)

    def _has_source(self, kind: str, camera: str) -> bool:
        try:
            self._camera_source(kind, camera)
        except DatasetError:
            return False
        return True

    def _open_source(self, kind: str, camera: str) -> FrameSource:
        return FrameSource(self._camera_source(kind, camera), cache=self.frame_cache,
                           bit_depth=self.load_meta().bit_depth)

    def _fingerprint(self, kind: str, camera: str) -> list:
        """Names, sizes and modification times of the files a camera's images come from
        (and ``dataset.json``'s ``bit_depth`` when it is stated: it changes the grey levels)."""
        path = self._camera_source(kind, camera)
        files = _image_files(path) if path.is_dir() else [path]
        bits = self.load_meta().bit_depth
        return ([str(path)] + ([("bit_depth", bits)] if bits is not None else [])
                + [(f.name, f.stat().st_size, f.stat().st_mtime_ns) for f in files])

    def save_frames(self, camera: str, images: np.ndarray, *, kind: str = "frames",
                    start: int = 0) -> None:
        """Write images (T, H, W) uint8 as PNG files ``<kind>/<camera>/000000.png`` ..."""
        images = _check_frames(images)
        for i, img in enumerate(images):
            self.save_image(camera, start + i, img, kind=kind)

    def save_image(self, camera: str, index: int, image: np.ndarray, *, kind: str = "frames"):
        self._forget(kind, camera)
        atomic_write_bytes(self.root / kind / camera / f"{index:06d}.png", encode_png(image))

    # rig
    def load_rig(self, name: str = "rig.json") -> Rig:
        """Read a rig file of the dataset, checked against ``dataset.json`` (:meth:`check_rig`)."""
        rig = read_rig(self.root / name)
        return self.check_rig(rig, name) if (self.root / "dataset.json").is_file() else rig

    def save_rig(self, rig: Rig, name: str = "rig.json") -> None:
        write_rig(self.root / name, rig)

    def has_rig(self, name: str = "rig.json") -> bool:
        return (self.root / name).is_file()

    # arrays: truth and results
    def save_arrays(self, relpath: str, arrays: Mapping[str, np.ndarray], *,
                    compress: bool = False) -> None:
        """Write ``arrays`` to ``<root>/<relpath>.npz`` (no pickles)."""
        atomic_write_bytes(self.root / f"{relpath}.npz", _npz_bytes(arrays, compress))

    def load_arrays(self, relpath: str) -> dict[str, np.ndarray]:
        return _read_npz(self.root / f"{relpath}.npz")

    def has_arrays(self, relpath: str) -> bool:
        return (self.root / f"{relpath}.npz").is_file()

    def remove_arrays(self, relpath: str) -> None:
        """Delete ``<root>/<relpath>.npz`` (nothing to do when there is none)."""
        (self.root / f"{relpath}.npz").unlink(missing_ok=True)

    def save_json(self, relpath: str, obj: Any) -> None:
        atomic_write_text(self.root / relpath, json.dumps(obj, indent=2, default=_json_default)
                          + "\n")

    def load_json(self, relpath: str) -> Any:
        path = self.root / relpath
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            raise DatasetError(f"{path}: file not found") from None
        except UnicodeDecodeError:
            raise DatasetError(f"{path}: not UTF-8 text (expected JSON)") from None
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None

    def save_result(self, stage: str, name: str, arrays: Mapping[str, np.ndarray]) -> None:
        self.save_arrays(f"results/{stage}/{name}", arrays)

    def load_result(self, stage: str, name: str) -> dict[str, np.ndarray]:
        return self.load_arrays(f"results/{stage}/{name}")

    def save_report(self, stage: str, report: Mapping) -> None:
        self.save_json(f"results/reports/{stage}.json", report)

    def load_report(self, stage: str) -> dict:
        return self.load_json(f"results/reports/{stage}.json")

    # exports: files for other programs, under exports/
    def save_export(self, relpath: str, data: bytes) -> None:
        """Write ``data`` (a file's bytes) to ``<root>/exports/<relpath>``."""
        atomic_write_bytes(self.root / "exports" / relpath, data)

    def load_export(self, relpath: str) -> bytes:
        path = self.root / "exports" / relpath
        try:
            return path.read_bytes()
        except FileNotFoundError:
            raise DatasetError(f"{path}: file not found") from None

    def has_export(self, relpath: str) -> bool:
        return (self.root / "exports" / relpath).is_file()

    def remove_stale_temporaries(self) -> list[Path]:
        """Remove the temporary files interrupted writes into this dataset left behind."""
        return remove_stale_temporaries(self.root)

    def size_on_disk(self) -> int:
        """Bytes of every file below the root."""
        return sum(p.stat().st_size for p in self.root.rglob("*") if p.is_file())


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot write {type(o).__name__} to JSON")


class MemoryDataset(_Base):
    """The in-memory twin of :class:`Dataset`, for tests and the studio.

    Images are kept per (kind, camera) as arrays; arrays and JSON per path.
    """

    def __init__(self, meta: DatasetMeta | None = None):
        self._meta = meta
        self._images: dict[tuple[str, str], np.ndarray] = {}
        self._arrays: dict[str, dict[str, np.ndarray]] = {}
        self._json: dict[str, Any] = {}
        self._rigs: dict[str, Rig] = {}
        self._exports: dict[str, bytes] = {}
        self._versions: dict[tuple[str, str], int] = {}

    @classmethod
    def from_dataset(cls, source: Dataset | MemoryDataset, *, rigs: Sequence[str] = ("rig.json",),
                     inputs: Sequence[str] = ("clicks.json", "keypoints.json")) -> MemoryDataset:
        """An in-memory copy of a dataset's metadata, images, rigs and clicked inputs (not its
        results).

        Stages run on the copy exactly as on the folder, and write nothing to
        disk: the way to try a configuration on a recording, or to run a
        stage in a test, without touching the dataset.

        Parameters
        ----------
        source : Dataset or MemoryDataset
        rigs : sequence of str
            Rig files to copy where they exist (e.g. ``"truth/rig.json"`` too).
        inputs : sequence of str
            JSON files a person made to copy where they exist (the clicked
            joints and key points).
        """
        meta = source.load_meta()
        twin = cls(meta)
        for kind in KINDS:
            for cam in meta.cameras:
                try:
                    twin._images[(kind, cam)] = source.load_frames(cam, kind=kind)
                except DatasetError:
                    if kind == "frames":
                        raise
        for name in rigs:
            if source.has_rig(name):
                twin._rigs[name] = source.load_rig(name)
        for name in inputs:
            try:
                twin.save_json(name, source.load_json(name))
            except DatasetError:
                pass
        return twin

    def _where(self, kind: str, camera: str | None = None) -> str:
        return f"<memory>/{kind}/{camera}" if camera else f"<memory>/{kind}"

    def load_meta(self) -> DatasetMeta:
        if self._meta is None:
            raise DatasetError("<memory>: no dataset.json (save_meta first)")
        return self._meta

    def save_meta(self, meta: DatasetMeta) -> None:
        self._meta = meta

    def _path(self, name: str) -> str:
        return f"<memory>/{name}"

    def _has_source(self, kind: str, camera: str) -> bool:
        return (kind, camera) in self._images

    def _open_source(self, kind: str, camera: str) -> FrameSource:
        key = (kind, camera)
        if key not in self._images:
            raise DatasetError(f"{self._where(kind, camera)}: missing camera images for "
                               f"camera {camera!r}")
        return FrameSource.from_array(self._images[key], cache=0, name=self._where(kind, camera))

    def _fingerprint(self, kind: str, camera: str) -> list:
        return [self._where(kind, camera), self._versions.get((kind, camera), 0)]

    def save_frames(self, camera: str, images: np.ndarray, *, kind: str = "frames",
                    start: int = 0) -> None:
        images = _check_frames(images)
        self._forget(kind, camera)
        self._versions[(kind, camera)] = self._versions.get((kind, camera), 0) + 1
        old = self._images.get((kind, camera))
        if old is None or (start == 0 and len(images) >= len(old)):
            self._images[(kind, camera)] = images.copy()
        else:
            new = np.concatenate([old[:start], images, old[start + len(images):]])
            self._images[(kind, camera)] = new

    def save_image(self, camera: str, index: int, image: np.ndarray, *, kind: str = "frames"):
        self.save_frames(camera, np.asarray(image)[None], kind=kind, start=index)

    def load_rig(self, name: str = "rig.json") -> Rig:
        if name not in self._rigs:
            raise RigFileError(f"<memory>/{name}: rig file not found")
        return self._rigs[name] if self._meta is None else self.check_rig(self._rigs[name], name)

    def save_rig(self, rig: Rig, name: str = "rig.json") -> None:
        # Through the dictionary form, so that the twin validates as the folder does.
        self._rigs[name] = (rig_from_toml(rig_to_toml(rig)) if name.endswith(".toml")
                            else rig_from_dict(rig_to_dict(rig), source=name))

    def has_rig(self, name: str = "rig.json") -> bool:
        return name in self._rigs

    def save_arrays(self, relpath: str, arrays: Mapping[str, np.ndarray], *,
                    compress: bool = False) -> None:
        self._arrays[relpath] = {k: np.array(v) for k, v in arrays.items()}

    def load_arrays(self, relpath: str) -> dict[str, np.ndarray]:
        if relpath not in self._arrays:
            raise DatasetError(f"<memory>/{relpath}.npz: file not found")
        return {k: v.copy() for k, v in self._arrays[relpath].items()}

    def has_arrays(self, relpath: str) -> bool:
        return relpath in self._arrays

    def remove_arrays(self, relpath: str) -> None:
        self._arrays.pop(relpath, None)

    def save_json(self, relpath: str, obj: Any) -> None:
        self._json[relpath] = json.loads(json.dumps(obj, default=_json_default))

    def load_json(self, relpath: str) -> Any:
        if relpath not in self._json:
            raise DatasetError(f"<memory>/{relpath}: file not found")
        return json.loads(json.dumps(self._json[relpath]))

    def save_export(self, relpath: str, data: bytes) -> None:
        self._exports[relpath] = bytes(data)

    def load_export(self, relpath: str) -> bytes:
        if relpath not in self._exports:
            raise DatasetError(f"<memory>/exports/{relpath}: file not found")
        return self._exports[relpath]

    def has_export(self, relpath: str) -> bool:
        return relpath in self._exports

    save_result = Dataset.save_result
    load_result = Dataset.load_result
    save_report = Dataset.save_report
    load_report = Dataset.load_report


# -- a dataset for one's own recording ---------------------------------------------------------
@dataclass(frozen=True)
class Probe:
    """What a camera's image folder or video holds (see :func:`probe`)."""

    path: Path
    kind: str                    # "video" or "images"
    size: tuple[int, int]        # (width, height)
    count: int
    fps: float | None            # the video's frame rate, None for images
    codec: str = ""              # the video's FourCC
    bit_depth: int | None = None  # a folder of 16-bit images: the significant bits found

    def describe(self) -> str:
        what = (f"video {self.codec or '?'}, {self.fps:g} fps" if self.kind == "video"
                else "image folder" + (f", 16-bit files holding {self.bit_depth}-bit values"
                                       if self.bit_depth else ""))
        return f"{self.path} ({what}): {self.count} frames of {self.size[0]}x{self.size[1]}"


def probe(path: str | Path) -> Probe:
    """Look into an image folder or video: its size, frame count, rate and codec.

    Reads the header of a video (and decodes its first frame), or the first
    image of a folder (and of 16-bit images its middle and last, for their
    bit depth, :class:`FrameSource`).  Raises :class:`~mocaplab.errors.ImageError` for what
    OpenCV cannot read.
    """
    import cv2

    src = FrameSource(path, cache=0)
    try:
        size, codec = src.size, ""
        if src.kind == "video":
            code = int(src._cap.get(cv2.CAP_PROP_FOURCC)) if src._cap is not None else 0
            codec = "".join(chr((code >> 8 * k) & 0xFF) for k in range(4)).strip("\0 ")
            first = src[0]
            size = (first.shape[1], first.shape[0])
        return Probe(Path(path), src.kind, size, len(src), src.fps, codec, src.bit_depth)
    finally:
        src.close()


def _standard_place(root: Path, kind: str, camera: str, path: Path) -> Path:
    return root / kind / (camera if path.is_dir() else f"{camera}{path.suffix.lower()}")


def create_dataset(root: str | Path, frames: Sequence[str | Path], *,
                   calibration: Sequence[str | Path] = (), names: Sequence[str] | None = None,
                   rig: str | Path | None = None, interlaced: int | None = None,
                   first_field: int | None = None, fps: float | None = None,
                   bar_length: float | None = None, focal: float | None = None,
                   name: str | None = None, copy: bool = False, overwrite: bool = False,
                   bit_depth: int | None = None) -> tuple[DatasetMeta, list[str]]:
    """Write ``dataset.json`` for one's own recording by looking into its files.

    Parameters
    ----------
    root : path
        The dataset folder (made if missing).
    frames : sequence of path, length C
        One image folder or video per camera, of the subject.
    calibration : sequence of path, length C or 0
        The reference-bar recording, one per camera in the same order.
    names : sequence of str, optional
        Camera names (default: the files' names without suffix).  With a
        rig the cameras take the rig's order, matched by name.
    rig : path, optional
        A rig of these cameras: the project's ``rig.json`` or an
        anipose/Pose2Sim ``calibration.toml``; checked against the files
        (names, image sizes) and written as ``<root>/rig.json``.
    interlaced : {0, 1}, optional
        The frames are interlaced and this field is processed
        (``frame[parity::2]``).
    first_field : {0, 1}, optional
        The field exposed first (default 0).
    fps : float, optional
        Frames per second; default the videos' rate, which must then agree.
        Needed for image folders.
    bar_length, focal : float, optional
        The bar's length (metres) and a focal length guess (pixels) for
        the calibration stage.
    name : str, optional
        The dataset's name (default the folder's).
    copy : bool
        Copy the files into ``frames/`` and ``calibration/``; by default a
        file outside its usual place is referenced where it is
        (``dataset.json``'s ``files``), and nothing is copied or linked.
    overwrite : bool
        Replace an existing ``dataset.json`` (and ``rig.json`` with ``rig``).
    bit_depth : {8, 10, 12, 14, 16}, optional
        The significant bits of 16-bit image files (``DatasetMeta.bit_depth``);
        by default found from each folder's first, middle and last images,
        as the notes say.

    Returns
    -------
    meta : DatasetMeta
        What was written.
    notes : list of str
        What was found and done, in words.

    Raises
    ------
    DatasetError
        An existing ``dataset.json`` without ``overwrite``; cameras that
        disagree on frame counts (:class:`FrameCountError`), frame rates or
        between their calibration and subject images (:class:`ImageError`),
        each naming the camera and the file; bad options (naming the option).
    RigError
        A rig whose cameras are not these (names, sizes), naming the rig file.
    """
    from .errors import ConfigError

    root = Path(root)
    frames = [Path(p) for p in frames]
    calibration = [Path(p) for p in calibration]
    if not frames:
        raise ConfigError("frames: expected one image folder or video per camera, got none")
    if calibration and len(calibration) != len(frames):
        raise ConfigError(f"calibration: expected one recording per camera ({len(frames)}, in "
                          f"the order of frames), got {len(calibration)}")
    for opt, v in (("fps", fps), ("bar_length", bar_length), ("focal", focal)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)
                              or not math.isfinite(v) or v <= 0):
            raise ConfigError(f"{opt}: expected a number > 0, got {v!r}")
    for opt, v in (("interlaced", interlaced), ("first_field", first_field)):
        if v is not None and (isinstance(v, bool) or v not in (0, 1)):
            raise ConfigError(f"{opt}: expected the field parity 0 or 1, got {v!r}")
    if not _is_bit_depth(bit_depth):
        raise ConfigError(f"bit_depth: expected one of {BIT_DEPTHS} (the significant bits of "
                          f"16-bit image files), got {bit_depth!r}")
    if (root / "dataset.json").exists() and not overwrite:
        raise DatasetError(f"{root / 'dataset.json'}: already there (overwrite=True, "
                           "or --overwrite, replaces it)")
    names = list(names) if names is not None else [p.stem if p.is_file() else p.name
                                                   for p in frames]
    if len(names) != len(frames):
        raise ConfigError(f"names: expected one per camera ({len(frames)}), got {len(names)}")
    if len(set(names)) != len(names) or not all(names):
        raise ConfigError(f"names: expected unique camera names, got {names} (the files' names;"
                          " give --names)")
    notes: list[str] = []
    found = {c: probe(p) for c, p in zip(names, frames, strict=True)}
    bar = {c: probe(p) for c, p in zip(names, calibration, strict=False)}  # none, or C
    for c in names:
        notes.append(f"camera {c!r}: {found[c].describe()}")
        if c in bar:
            notes.append(f"camera {c!r} calibration: {bar[c].describe()}")
            if bar[c].size != found[c].size:
                raise ImageError(f"{bar[c].path}: camera {c!r}'s calibration images are "
                                 f"{bar[c].size[0]}x{bar[c].size[1]}, its frames "
                                 f"({found[c].path}) {found[c].size[0]}x{found[c].size[1]}")
    for probes, what in ((found, "frames"), (bar, "calibration images")):
        first = next(iter(probes), None)
        for c, pr in probes.items():
            if pr.count != probes[first].count:
                raise FrameCountError(f"{pr.path}: camera {c!r} has {pr.count} {what}, camera "
                                      f"{first!r} ({probes[first].path}) {probes[first].count}")
        videos = [(c, pr) for c, pr in probes.items() if pr.fps is not None]
        for c, pr in videos[1:]:
            c0, p0 = videos[0]
            if abs(pr.fps / p0.fps - 1) > 1e-4:
                raise FrameCountError(f"{pr.path}: camera {c!r} records {pr.fps:g} frames per "
                                      f"second, camera {c0!r} ({p0.path}) {p0.fps:g}")
    rates = [pr.fps for pr in found.values() if pr.fps is not None]
    if fps is None:
        if not rates:
            raise ConfigError("fps: image folders carry no frame rate: give it (--fps)")
        fps = rates[0]
    elif rates and abs(rates[0] / fps - 1) > 1e-4:
        notes.append(f"the videos say {rates[0]:g} frames per second; dataset.json says {fps:g}"
                     " (as asked)")
    rig_obj = None
    if rig is not None:
        rig_obj = read_rig(rig)
        if sorted(rig_obj.names) != sorted(names):
            raise RigError(f"{rig}: the rig has cameras {rig_obj.names}, the files give "
                           f"{names} (name the cameras as the rig does with --names)")
        if rig_obj.names != names:
            notes.append(f"cameras in the rig's order: {rig_obj.names}")
        names = rig_obj.names
        for cam in rig_obj:
            if cam.size != found[cam.name].size:
                raise RigError(f"{rig}: camera {cam.name!r} is {cam.width}x{cam.height} in the "
                               f"rig, {found[cam.name].size[0]}x{found[cam.name].size[1]} in "
                               f"{found[cam.name].path}")
        if (root / "rig.json").exists() and not overwrite and \
                Path(rig).resolve() != (root / "rig.json").resolve():
            raise DatasetError(f"{root / 'rig.json'}: already there (overwrite=True, "
                               f"or --overwrite, replaces it with the rig of {rig})")
    sizes = [found[c].size for c in names]
    files: dict[str, dict[str, str]] = {}
    root.mkdir(parents=True, exist_ok=True)
    for kind, probes in (("frames", found), ("calibration", bar)):
        for c, pr in probes.items():
            place = _standard_place(root, kind, c, pr.path)
            if place.exists() and place.resolve() == pr.path.resolve():
                notes.append(f"{kind} of {c!r}: in place ({place})")
            elif copy:
                import shutil

                if place.exists():
                    raise DatasetError(f"{place}: already there; not copying {pr.path} over it")
                place.parent.mkdir(parents=True, exist_ok=True)
                tmp = place.with_name(f".{place.name}.partial")
                (shutil.copytree if pr.path.is_dir() else shutil.copy2)(pr.path, tmp)
                os.replace(tmp, place)
                notes.append(f"{kind} of {c!r}: copied to {place}")
            else:
                ref = pr.path.resolve()
                try:
                    ref = ref.relative_to(root.resolve())
                except ValueError:
                    pass
                files.setdefault(kind, {})[c] = str(ref)
                notes.append(f"{kind} of {c!r}: referenced where it is ({ref}), not copied")
    deep = {pr.bit_depth for pr in (*found.values(), *bar.values()) if pr.bit_depth}
    if deep and bit_depth is None:
        notes.append(f"16-bit images: read as {'- and '.join(map(str, sorted(deep)))}-bit values "
                     "(the largest value of each folder's first, middle and last images); "
                     "give bit_depth (--bit-depth) to state the cameras' depth")
    if len(set(sizes)) > 1:
        notes.append("cameras of different sizes: " + ", ".join(
            f"{c} {w}x{h}" for c, (w, h) in zip(names, sizes, strict=True)))
    if rig_obj is not None:
        write_rig(root / "rig.json", rig_obj)
        notes.append(f"rig: {rig} written as {root / 'rig.json'}")
    largest = (max(w for w, _ in sizes), max(h for _, h in sizes))
    meta = DatasetMeta(
        name=name or root.resolve().name, cameras=tuple(names), fps=float(fps),
        frame_count=found[names[0]].count, image_size=largest, image_sizes=tuple(sizes),
        interlaced=interlaced is not None, parity=interlaced or 0,
        first_field=first_field or 0, bar_length=None if bar_length is None else float(bar_length),
        calibration_count=bar[names[0]].count if bar else 0,
        source=f"mocaplab new: {len(names)} cameras",
        extra={} if focal is None else {"focal_guess": float(focal)}, files=files,
        bit_depth=bit_depth)
    Dataset(root).save_meta(meta)
    ds = Dataset(root)
    for kind in ("frames", "calibration") if bar else ("frames",):
        ds._check_cameras_agree(kind)  # read back as every stage will
    ds.close()
    notes.append(f"written: {root / 'dataset.json'}")
    return meta, notes
