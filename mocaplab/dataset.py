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
import tempfile
import warnings
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from .camera import Rig
from .errors import DatasetError, FrameCountError, ImageError, RigFileError
from .rigfile import rig_from_dict, rig_from_toml, rig_to_dict, rig_to_toml

__all__ = [
    "Dataset",
    "DatasetMeta",
    "MemoryDataset",
    "atomic_write_bytes",
    "atomic_write_text",
    "read_frames",
    "read_image",
    "read_rig",
    "write_rig",
]

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".pgm", ".jpg", ".jpeg")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv")
KINDS = ("frames", "calibration")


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
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, _FILE_MODE)  # mkstemp makes private files; ours are ordinary ones
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as 8-bit grey, shape (H, W).

    Colour images are converted with :func:`mocaplab.images.to_grey`.
    """
    import cv2

    from .images import to_grey

    path = Path(path)
    data = np.fromfile(path, dtype=np.uint8) if path.is_file() else None
    if data is None:
        raise ImageError(f"{path}: image file not found")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise ImageError(f"{path}: not a readable image (expected {', '.join(IMAGE_SUFFIXES)})")
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        else:
            raise ImageError(f"{path}: expected 8- or 16-bit pixels, got {img.dtype}")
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


def read_frames(source: str | Path, *, frames: Sequence[int] | None = None) -> np.ndarray:
    """Read a camera's frames from an image folder or a video file.

    Parameters
    ----------
    source : path
        A folder of images (sorted by name) or a video file.
    frames : sequence of int, optional
        Which frames to read (default all).

    Returns
    -------
    images : ndarray of uint8, shape (T, H, W)
    """
    import cv2

    from .images import to_grey

    source = Path(source)
    if source.is_dir():
        files = _image_files(source)
        if not files:
            raise ImageError(f"{source}: no image files ({', '.join(IMAGE_SUFFIXES)})")
        if frames is not None:
            try:
                files = [files[i] for i in frames]
            except IndexError:
                raise FrameCountError(f"{source}: asked for frames up to {max(frames)}, "
                                      f"the folder has {len(files)}") from None
        imgs = [read_image(f) for f in files]
        shapes = {im.shape for im in imgs}
        if len(shapes) > 1:
            bad = next(f for f, im in zip(files, imgs, strict=True) if im.shape != imgs[0].shape)
            raise ImageError(f"{bad}: image size {imgs[0].shape[::-1]} expected (as {files[0].name}),"
                             f" got {read_image(bad).shape[::-1]}")
        return np.stack(imgs)
    if source.is_file() and source.suffix.lower() in VIDEO_SUFFIXES:
        cap = cv2.VideoCapture(str(source))
        if not cap.isOpened():
            raise ImageError(f"{source}: cannot open video")
        out = []
        want = None if frames is None else set(frames)
        i = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            if want is None or i in want:
                out.append(to_grey(img, order="bgr"))
            i += 1
        cap.release()
        if i == 0:
            raise ImageError(f"{source}: the video has no readable frames")
        if want is not None and len(out) != len(want):
            raise FrameCountError(f"{source}: asked for frames up to {max(want)}, the video has {i}")
        return np.stack(out)
    if source.exists():
        raise ImageError(f"{source}: expected an image folder or a video "
                         f"({', '.join(VIDEO_SUFFIXES)})")
    raise DatasetError(f"{source}: not found")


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
        ``(width, height)`` of a full frame.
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

    def to_dict(self) -> dict:
        d = asdict(self)
        d["cameras"] = list(self.cameras)
        d["image_size"] = list(self.image_size)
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
        if (not isinstance(size, list) or len(size) != 2
                or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0 for s in size)):
            raise bad("image_size", "[width, height] in whole pixels > 0", size)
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
        return cls(
            name=name, cameras=tuple(cams), fps=float(fps), frame_count=count,
            image_size=(size[0], size[1]), interlaced=interlaced, parity=parity, first_field=first,
            field_delay=float(delay), bar_length=None if bar is None else float(bar),
            calibration_count=calib, source=src, extra=dict(extra))


_META_KEYS = frozenset(f.name for f in fields(DatasetMeta)) | {"format", "version"}


# -- the dataset ----------------------------------------------------------------------------
class _Base:
    """What :class:`Dataset` and :class:`MemoryDataset` share: checks over the raw accessors."""

    def load_frames(self, camera: str | None = None, *, kind: str = "frames",
                    frames: Sequence[int] | None = None) -> np.ndarray:
        """Images of one camera (T, H, W) or of all cameras (T, C, H, W), uint8.

        Raises :class:`FrameCountError` when cameras disagree on the number of
        frames (or with ``dataset.json``) and :class:`ImageError` when sizes do.
        """
        meta = self.load_meta()
        if kind not in KINDS:
            raise DatasetError(f"kind: expected one of {KINDS}, got {kind!r}")
        if camera is not None:
            if camera not in meta.cameras:
                raise DatasetError(f"camera {camera!r} is not in dataset.json "
                                   f"(cameras: {list(meta.cameras)})")
            imgs = self._read_camera(kind, camera, frames)
            self._check_images(kind, camera, imgs, meta, frames)
            return imgs
        per = [self.load_frames(c, kind=kind, frames=frames) for c in meta.cameras]
        counts = {c: len(x) for c, x in zip(meta.cameras, per, strict=True)}
        if len(set(counts.values())) > 1:
            raise FrameCountError(f"{self._where(kind)}: cameras disagree on the number of "
                                  f"images: {counts}")
        return np.stack(per, axis=1)

    def _check_images(self, kind, camera, imgs, meta: DatasetMeta, frames) -> None:
        W, H = meta.image_size
        if imgs.shape[1:] != (H, W):
            raise ImageError(f"{self._where(kind, camera)}: images are {imgs.shape[2]}x"
                             f"{imgs.shape[1]}, dataset.json says image_size {W}x{H}")
        if frames is None:
            want = meta.frame_count if kind == "frames" else meta.calibration_count
            if want and len(imgs) != want:
                raise FrameCountError(f"{self._where(kind, camera)}: {len(imgs)} images, "
                                      f"dataset.json says {want}")

    def load_field(self, camera: str | None = None, **kw) -> np.ndarray:
        """The processed field ``frame[parity::2]`` of the frames (see :meth:`load_frames`)."""
        from .images import field as take_field

        meta = self.load_meta()
        imgs = self.load_frames(camera, **kw)
        return take_field(imgs, meta.parity) if meta.interlaced else imgs

    def load_field_rig(self, rig: Rig | None = None) -> Rig:
        """The rig in the coordinates of the processed images (field or frame)."""
        meta = self.load_meta()
        rig = self.load_rig() if rig is None else rig
        return rig.field(meta.parity) if meta.interlaced else rig


class Dataset(_Base):
    """A dataset folder (see the module docstring for the layout)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r})"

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
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
        return DatasetMeta.from_dict(d, source=str(path))

    def save_meta(self, meta: DatasetMeta) -> None:
        atomic_write_text(self.root / "dataset.json", json.dumps(meta.to_dict(), indent=2) + "\n")

    # images
    def _camera_source(self, kind: str, camera: str) -> Path:
        folder = self.root / kind / camera
        if folder.is_dir():
            return folder
        for suffix in VIDEO_SUFFIXES:
            video = self.root / kind / f"{camera}{suffix}"
            if video.is_file():
                return video
        raise DatasetError(f"{folder}: missing camera folder (or {camera}.mp4/.avi) for camera "
                           f"{camera!r} of dataset.json")

    def _read_camera(self, kind, camera, frames):
        return read_frames(self._camera_source(kind, camera), frames=frames)

    def save_frames(self, camera: str, images: np.ndarray, *, kind: str = "frames",
                    start: int = 0) -> None:
        """Write images (T, H, W) uint8 as PNG files ``<kind>/<camera>/000000.png`` ..."""
        images = _check_frames(images)
        for i, img in enumerate(images):
            self.save_image(camera, start + i, img, kind=kind)

    def save_image(self, camera: str, index: int, image: np.ndarray, *, kind: str = "frames"):
        atomic_write_bytes(self.root / kind / camera / f"{index:06d}.png", encode_png(image))

    # rig
    def load_rig(self, name: str = "rig.json") -> Rig:
        return read_rig(self.root / name)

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

    def save_json(self, relpath: str, obj: Any) -> None:
        atomic_write_text(self.root / relpath, json.dumps(obj, indent=2, default=_json_default)
                          + "\n")

    def load_json(self, relpath: str) -> Any:
        path = self.root / relpath
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            raise DatasetError(f"{path}: file not found") from None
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

    @classmethod
    def from_dataset(cls, source: Dataset | MemoryDataset, *, rigs: Sequence[str] = ("rig.json",)
                     ) -> MemoryDataset:
        """An in-memory copy of a dataset's metadata, images and rigs (not its results).

        Stages run on the copy exactly as on the folder, and write nothing to
        disk: the way to try a configuration on a recording, or to run a
        stage in a test, without touching the dataset.

        Parameters
        ----------
        source : Dataset or MemoryDataset
        rigs : sequence of str
            Rig files to copy where they exist (e.g. ``"truth/rig.json"`` too).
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
        return twin

    def _where(self, kind: str, camera: str | None = None) -> str:
        return f"<memory>/{kind}/{camera}" if camera else f"<memory>/{kind}"

    def load_meta(self) -> DatasetMeta:
        if self._meta is None:
            raise DatasetError("<memory>: no dataset.json (save_meta first)")
        return self._meta

    def save_meta(self, meta: DatasetMeta) -> None:
        self._meta = meta

    def _read_camera(self, kind, camera, frames):
        key = (kind, camera)
        if key not in self._images:
            raise DatasetError(f"{self._where(kind, camera)}: missing camera images for "
                               f"camera {camera!r}")
        imgs = self._images[key]
        return imgs.copy() if frames is None else imgs[list(frames)].copy()

    def save_frames(self, camera: str, images: np.ndarray, *, kind: str = "frames",
                    start: int = 0) -> None:
        images = _check_frames(images)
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
        return self._rigs[name]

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
