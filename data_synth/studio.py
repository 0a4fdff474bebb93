"""Synthesize a whole studio dataset: walk images, bar images and ground truth."""

from __future__ import annotations

import glob
import os
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from mocaplab.body.skeleton import default_skeleton
from mocaplab.dataset import Dataset, DatasetMeta
from mocaplab.errors import DatasetError
from mocaplab.progress import progress_bar

from . import bar as barmod
from .body import body_scales, build_body, noise
from .cameras import studio_rig
from .config import StudioConfig, check_config, preset
from .motion import walk_states
from .photos import photo_tile
from .render import Scene, pixel_normalized_map, render_view

__all__ = ["cache_root", "cached_dataset", "code_digest", "notebook_dataset", "synthesize"]


def cache_root() -> Path:
    """Where synthesized datasets are cached: ``$MOCAPLAB_CACHE`` or ``~/.cache/mocaplab``."""
    env = os.environ.get("MOCAPLAB_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "mocaplab"


def code_digest() -> str:
    """Hash of the studio's own code and the skeleton data: a changed renderer makes new data."""
    import hashlib

    import mocaplab.body

    h = hashlib.sha256()
    files = sorted(Path(__file__).parent.glob("*.py"))
    files.append(Path(mocaplab.body.__file__).parent / "data" / "human.toml")
    for f in files:
        h.update(f.read_bytes())
    return h.hexdigest()[:8]


def cached_dataset(name: str | StudioConfig = "small", *, seed: int = 0,
                   root: str | Path | None = None, progress: bool = False) -> Dataset:
    """The dataset of a preset (or config), synthesized once and then reused.

    The folder name holds the config's digest and the studio code's, so a
    changed parameter or renderer makes a new dataset; a folder is only ever
    complete (written under a temporary name, then renamed).
    """
    cfg = preset(name, seed=seed) if isinstance(name, str) else name
    folder = Path(root) if root is not None else cache_root() / "studio"
    target = folder / f"{cfg.name}-{cfg.digest()}-{code_digest()}"
    if not (target / "dataset.json").is_file():
        synthesize(target, cfg, progress=progress)
    return Dataset(target)


def notebook_dataset(*, quick: bool | None = None) -> Dataset:
    """The dataset a notebook works on, the same way in every notebook.

    ``$MOCAPLAB_DATASET`` names a dataset folder (the demo's, or a recording
    of your own); the notebook reads it and its stages write their results
    into it.  Without it, the studio's cached dataset (the ``small`` preset
    when ``quick``, by default when ``$MOCAPLAB_QUICK`` is ``1``, else
    ``default``) is copied once into ``<cache>/notebooks/`` and that working
    copy is returned, so that running the notebooks never writes into the
    shared cache that the tests and benchmarks read.
    """
    path = os.environ.get("MOCAPLAB_DATASET")
    if path:
        return Dataset(path)
    if quick is None:
        quick = os.environ.get("MOCAPLAB_QUICK") == "1"
    source = cached_dataset("small" if quick else "default")
    work = cache_root() / "notebooks" / source.root.name
    if not (work / "dataset.json").is_file():
        work.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=work.name + ".partial-", dir=work.parent))
        try:
            shutil.copytree(source.root, staging, dirs_exist_ok=True)
            if (work / "dataset.json").is_file():  # another run finished the copy first
                shutil.rmtree(staging)
            else:
                if work.exists():
                    work.rmdir()
                os.replace(staging, work)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    return Dataset(work)


def _rngs(seed: int):
    ss = np.random.SeedSequence(seed)
    names = ["body", "motion", "cameras", "render", "bar"]
    return dict(zip(names, (np.random.default_rng(s) for s in ss.spawn(len(names))), strict=True))


def _backdrop(cfg: StudioConfig, rig, rng):
    """Wall behind the walking line and floor textures (used when background='textured')."""
    h = np.deg2rad(cfg.motion.heading_deg)
    walk = np.array([np.cos(h), np.sin(h), 0.0])
    away = -np.array([np.sin(h), -np.cos(h), 0.0])  # from the cameras across the walk
    c = np.array([*cfg.motion.centre, 0.0])
    texel = 0.004
    wall = np.clip(0.45 + 0.12 * noise((512, 512), 3.0, rng) + 0.08 * noise((512, 512), 12.0, rng),
                   0.05, 0.95).astype(np.float64)
    floor = np.clip(0.30 + 0.10 * noise((512, 512), 2.5, rng), 0.05, 0.95).astype(np.float64)
    return dict(wall_point=c + 2.5 * away, wall_normal=away, wall_u=walk,
                wall_v=np.array([0.0, 0.0, 1.0]), wall_texture=wall, floor_texture=floor,
                background_texel=texel)


# Photographs (names of photos.PHOTOS) for the photographic backdrop: a brick wall, a
# gravel or grass floor, and the panels' pictures, each at most once while they last.
_WALL_PHOTOS = ("brick",)
_FLOOR_PHOTOS = ("gravel", "grass")
_PANEL_PHOTOS = ("astronaut", "camera", "cell", "chelsea", "clock", "coffee", "coins", "moon",
                 "page", "rocket", "text")


def _plane(point, normal, u, v, half_u, half_v, texel, light, ambient):
    """One row of ``render.Scene.planes``: Lambertian shading factor of the plane's normal."""
    shade = ambient + (1.0 - ambient) * max(0.0, float(np.dot(normal, light)))
    return np.concatenate([point, normal, u, v, [half_u, half_v, texel, shade]])


def _photo_backdrop(cfg: StudioConfig, light, rng) -> dict:
    """Wall, floor and panels of the photographic backdrop (background='photo').

    Rows of ``planes``: 0 the wall 2.5 m behind the walking line, 1 the floor,
    then ``cfg.render.panels`` upright rectangles 0.6-2.1 m behind the walking
    line (never between the cameras and the walker), 0.4-1.2 m wide and
    0.4-1.5 m tall, standing on the floor or hung up to 0.9 m above it, turned
    up to 30 degrees about the vertical, each with its own photograph, mean
    albedo and contrast.  Photographs are laid at ``cfg.render.photo_texel_mm``
    per pixel and mirror-tiled at a random phase.
    """
    h = np.deg2rad(cfg.motion.heading_deg)
    walk = np.array([np.cos(h), np.sin(h), 0.0])
    away = -np.array([np.sin(h), -np.cos(h), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    c = np.array([*cfg.motion.centre, 0.0])
    texel = cfg.render.photo_texel_mm / 1000.0
    amb = cfg.render.ambient
    inf = np.inf
    rows = [_plane(c + 2.5 * away, -away, walk, up, inf, inf, texel, light, amb),
            _plane(np.zeros(3), up, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), inf, inf,
                   texel, light, amb)]
    tiles = [photo_tile(_WALL_PHOTOS[int(rng.integers(len(_WALL_PHOTOS)))], mean=0.45,
                        std=0.12, rng=rng),
             photo_tile(_FLOOR_PHOTOS[int(rng.integers(len(_FLOOR_PHOTOS)))], mean=0.35,
                        std=0.10, rng=rng)]
    order = rng.permutation(len(_PANEL_PHOTOS))
    for k in range(cfg.render.panels):
        back, along = rng.uniform(0.6, 2.1), rng.uniform(-2.2, 2.2)
        width, height, bottom = rng.uniform(0.4, 1.2), rng.uniform(0.4, 1.5), rng.uniform(0, 0.9)
        yaw = np.deg2rad(rng.uniform(-30.0, 30.0))
        n = np.cos(yaw) * -away + np.sin(yaw) * walk
        u = np.cross(up, n)
        centre = c + along * walk + back * away + (bottom + height / 2) * up
        rows.append(_plane(centre, n, u / np.linalg.norm(u), up, width / 2, height / 2, texel,
                           light, amb))
        tiles.append(photo_tile(_PANEL_PHOTOS[order[k % len(order)]],
                                mean=rng.uniform(0.3, 0.6), std=rng.uniform(0.10, 0.20), rng=rng))
    tiles = [np.clip(t, 0.03, 0.97).astype(np.float32) for t in tiles]
    sizes = np.array([t.size for t in tiles])
    return dict(planes=np.array(rows), plane_atlas=np.concatenate([t.ravel() for t in tiles]),
                plane_offset=np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64),
                plane_rows=np.array([t.shape[0] for t in tiles], np.int64),
                plane_cols=np.array([t.shape[1] for t in tiles], np.int64))


def _field_times(cfg: StudioConfig) -> np.ndarray:
    T = cfg.motion.frames
    t0 = np.arange(T) / cfg.motion.fps
    times = np.stack([t0, t0], axis=1)
    if cfg.render.interlaced:
        times[:, 1 - cfg.render.first_field] += cfg.render.field_delay
    return times


_PARTIAL_MARK = ".mocaplab-synth-partial"


def _is_synthetic_dataset(folder: Path) -> bool:
    """True for a folder that ``synthesize`` wrote (its dataset.json and studio record)."""
    return (folder / "dataset.json").is_file() and (folder / "truth" / "studio.json").is_file()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _sibling_mark(work: Path) -> Path:
    """The marker beside a work folder, kept while the folder is moved into or out of place."""
    return work.parent / (work.name + _PARTIAL_MARK)


def _dead_owner(mark: Path) -> bool:
    """True when ``mark`` names a process of this machine that no longer exists."""
    try:
        pid = int(mark.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return False
    return not _pid_alive(pid)


def _remove_stale_partials(folder: Path) -> None:
    """Remove the work folders (``<folder>.partial-*``, ``<folder>.old-*``) of synth runs that
    died on this machine, and their markers.

    Only folders that carry this module's marker (inside them while rendering,
    beside them while they are moved), written by a process that no longer
    exists, are removed: nothing another program (or a live run) wrote is touched.
    """
    stem = glob.escape(folder.name)
    for pattern in (".partial-*", ".old-*"):
        for work in folder.parent.glob(stem + pattern):
            if not work.is_dir():
                continue
            beside = _sibling_mark(work)
            if _dead_owner(work / _PARTIAL_MARK) or _dead_owner(beside):
                shutil.rmtree(work, ignore_errors=True)
                beside.unlink(missing_ok=True)
    for mark in folder.parent.glob(stem + ".*" + _PARTIAL_MARK):  # a run died just after a move
        if mark.is_file() and not (mark.parent / mark.name[: -len(_PARTIAL_MARK)]).exists() \
                and _dead_owner(mark):
            mark.unlink(missing_ok=True)


def _check_target(folder: Path, overwrite: bool) -> None:
    if not folder.exists():
        return
    if not folder.is_dir():
        raise DatasetError(f"{folder}: exists and is not a folder; refusing to replace it")
    if _is_synthetic_dataset(folder):
        if not overwrite:
            raise DatasetError(f"{folder}: a synthetic dataset is already there "
                               "(pass --overwrite on the command line, overwrite=True in Python)")
        return
    if any(folder.iterdir()):
        raise DatasetError(f"{folder}: exists and is not a mocaplab synthetic dataset (no "
                           "dataset.json and truth/studio.json); refusing to write into it or "
                           "replace it, even with --overwrite: choose another folder")


def _publish(work: Path, folder: Path, overwrite: bool) -> None:
    """Move the finished ``work`` folder to ``folder``, swapping out an old dataset last."""
    if folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()
    if not folder.exists():
        os.replace(work, folder)
        return
    if not overwrite or not _is_synthetic_dataset(folder):
        # Another run finished the same dataset first (the cache) or the folder
        # changed under us: keep what is there, discard our own copy.
        shutil.rmtree(work)
        return
    old = Path(tempfile.mkdtemp(prefix=folder.name + ".old-", dir=folder.parent))
    _sibling_mark(old).write_text(f"{os.getpid()}\n")
    os.replace(folder, old / folder.name)
    os.replace(work, folder)
    shutil.rmtree(old)
    _sibling_mark(old).unlink()


def synthesize(folder: str | Path, cfg: StudioConfig | None = None, *, progress: bool = True,
               overwrite: bool = False) -> Dataset:
    """Render a studio dataset into ``folder`` (see ``data_synth`` and DESIGN's layout).

    The dataset is written to a work folder beside ``folder``
    (``<folder>.partial-XXXX``) and moved into place only when complete, so an
    interrupted run leaves neither a half dataset nor a lost old one: with
    ``overwrite=True`` the old dataset is swapped out at the very end.  A
    folder that is not a synthetic dataset written by this function (any
    other non-empty folder) is never written into or replaced.

    Raises
    ------
    ConfigError
        A key of ``cfg`` holds a value it does not allow.
    DatasetError
        ``folder`` holds a synthetic dataset and ``overwrite`` is False, or it
        holds anything else.

    Returns
    -------
    Dataset
    """
    cfg = check_config(cfg or StudioConfig())
    folder = Path(folder)
    _check_target(folder, overwrite)
    folder.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_partials(folder)
    work = Path(tempfile.mkdtemp(prefix=folder.name + ".partial-", dir=folder.parent))
    (work / _PARTIAL_MARK).write_text(f"{os.getpid()}\n")
    beside = _sibling_mark(work)
    try:
        _render_dataset(work, cfg, progress)
        beside.write_text(f"{os.getpid()}\n")  # the marker goes beside while the folder moves
        (work / _PARTIAL_MARK).unlink()
        _publish(work, folder, overwrite)
        beside.unlink()
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        beside.unlink(missing_ok=True)
        raise
    return Dataset(folder)


def _render_dataset(work: Path, cfg: StudioConfig, progress: bool) -> None:
    """Render the walk, the bar sequence and the truth of ``cfg`` into ``work``."""
    ds = Dataset(work)
    t_start = time.perf_counter()
    rngs = _rngs(cfg.seed)

    skeleton = default_skeleton()
    scales = body_scales(skeleton, cfg.subject)
    mesh = build_body(skeleton, cfg.subject, rngs["body"])
    feet = [skeleton.part_index(n) for n in ("foot_l", "foot_r")]
    foot_v = [mesh.vertices[mesh.vertex_part == p] for p in feet]

    def lowest_point(states):
        T = skeleton.part_transforms(states, scales)
        z = [np.einsum("tj,vj->tv", T[:, p, 2, :3], fv) + T[:, p, 2, 3, None]
             for p, fv in zip(feet, foot_v, strict=True)]
        return np.minimum(z[0].min(1), z[1].min(1))

    times = _field_times(cfg)
    Tn = cfg.motion.frames
    states = walk_states(skeleton, cfg.motion, times.ravel(), rngs["motion"],
                         lowest_point).reshape(Tn, 2, -1)
    part_T = skeleton.part_transforms(states, scales)  # (T, 2, P, 4, 4)
    joints = skeleton.joint_positions(states, scales)

    rig, gains, offsets = studio_rig(cfg.cameras, rngs["cameras"],
                                     heading_deg=cfg.motion.heading_deg, centre=cfg.motion.centre)
    light = np.asarray(cfg.render.light, dtype=np.float64)
    light = light / np.linalg.norm(light)
    backdrop = _backdrop(cfg, rig, rngs["render"])
    photo = cfg.render.background == "photo"
    if photo:
        backdrop.update(_photo_backdrop(cfg, light, rngs["render"]))
    scene = Scene(mesh.faces, mesh.face_part, mesh.tex, mesh.atlas, mesh.atlas_offset,
                  mesh.atlas_rows, mesh.atlas_cols, light, cfg.render.ambient,
                  cfg.render.background, cfg.render.background_level, **backdrop)
    nms = [pixel_normalized_map(cam) for cam in rig]
    render_seed = int(rngs["render"].integers(2**32))

    fields = [0, 1] if cfg.render.interlaced else [None]
    H, W = cfg.cameras.image_height, cfg.cameras.width

    def render_frame(job):
        k, c = job
        cam = rig[c]
        frame = np.zeros((H, W), np.uint8)
        tri = np.full((H, W), -1, np.int32)
        depth = np.full((H, W), np.inf, np.float32)
        index = np.full((H, W), -1, np.int8)
        for p in fields:
            ti = 0 if p is None else p
            V, N = mesh.posed(part_T[k, ti])
            row0, step = (0, 1) if p is None else (p, 2)
            view = render_view(scene, cam, nms[c], V, N, row0=row0, row_step=step,
                               supersample=cfg.render.supersample)
            img = view.radiance.astype(np.float64) * 255.0 * cfg.render.exposure
            if cfg.render.blur > 0:
                sy = cfg.render.blur / step
                img = cv2.GaussianBlur(img, (0, 0), sigmaX=cfg.render.blur, sigmaY=sy)
            rng = np.random.default_rng([render_seed, k, c, ti])
            img = gains[c] * img + offsets[c] + rng.normal(0.0, cfg.render.noise, img.shape)
            frame[row0::step] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
            tri[row0::step] = view.tri
            depth[row0::step] = view.depth
            if photo:
                index[row0::step] = view.backdrop
        ds.save_image(cam.name, k, frame)
        maps = {"tri": tri, "depth": depth, **({"backdrop": index} if photo else {})}
        ds.save_arrays(f"truth/maps/{cam.name}/{k:06d}", maps, compress=True)
        return job

    jobs = [(k, c) for k in range(Tn) for c in range(len(rig))]
    with ThreadPoolExecutor(max_workers=max(1, min(2, os.cpu_count() or 1))) as pool:
        for _ in progress_bar(pool.map(render_frame, jobs), total=len(jobs), desc="walk",
                              disable=not progress):
            pass

    # The reference bar.
    bt = barmod.bar_truth(cfg.bar, rig, rngs["bar"])
    bar_seed = int(rngs["bar"].integers(2**32))
    strays = []

    def render_bar(job):
        pidx, c = job
        rng = np.random.default_rng([bar_seed, pidx, c])
        img, st = barmod.render_bar_image(cfg.bar, rig, c, bt.targets[pidx], bt.state[c, pidx],
                                          gains[c], offsets[c], rng)
        ds.save_image(rig[c].name, pidx, img, kind="calibration")
        return [(c, pidx, x, y) for x, y in st]

    bjobs = [(p, c) for p in range(len(bt.targets)) for c in range(len(rig))]
    with ThreadPoolExecutor(max_workers=2) as pool:
        for st in progress_bar(pool.map(render_bar, bjobs), total=len(bjobs), desc="bar",
                               disable=not progress):
            strays += st

    # Ground truth.
    ds.save_rig(rig, "truth/rig.json")
    ds.save_arrays("truth/states", {
        "times": times, "states": states, "scales": scales,
        "dof_names": np.array(skeleton.dof_names), "part_names": np.array(skeleton.part_names),
        "part_transforms": part_T, "joints": joints,
        "bone_lengths": skeleton.bone_lengths(scales),
    })
    V0 = np.stack([mesh.posed(part_T[k, 0])[0] for k in range(Tn)]).astype(np.float32)
    ds.save_arrays("truth/mesh", {
        "faces": mesh.faces, "vertex_part": mesh.vertex_part, "rest_vertices": mesh.vertices,
        "rest_normals": mesh.normals, "tex": mesh.tex, "posed_vertices": V0,
    }, compress=True)
    ds.save_arrays("truth/texture", {"atlas": mesh.atlas, "offset": mesh.atlas_offset,
                                     "rows": mesh.atlas_rows, "cols": mesh.atlas_cols},
                   compress=True)
    ds.save_arrays("truth/bar", {
        "targets": bt.targets, "state": bt.state, "projections": bt.projections,
        "strays": np.array(strays, dtype=np.float64).reshape(-1, 4),
        "gains": gains, "offsets": offsets,
    })
    ds.save_json("clicks.json", simulated_clicks(skeleton, scales, states, rig, cfg))
    ds.save_json("truth/studio.json", {"config": cfg.to_dict(), "digest": cfg.digest(),
                                       "code": code_digest(),
                                       "seconds": round(time.perf_counter() - t_start, 2)})
    ds.save_meta(DatasetMeta(
        name=cfg.name, cameras=tuple(rig.names), fps=cfg.motion.fps, frame_count=Tn,
        image_size=(W, H), interlaced=cfg.render.interlaced, parity=0,
        first_field=cfg.render.first_field, field_delay=cfg.render.field_delay,
        bar_length=cfg.bar.length, calibration_count=len(bt.targets),
        source=f"mocaplab synthetic studio, seed {cfg.seed}, config {cfg.digest()}",
        extra={"focal_guess": cfg.cameras.focal}))


#: Standard deviation of the simulated clicks' 3-D error, metres, per coordinate.
CLICK_NOISE = 0.03


def simulated_clicks(skeleton, scales, states, rig, cfg: StudioConfig, *, frame: int = 0) -> dict:
    """``clicks.json``: the joints a user would click in one frame, simulated.

    The true joints of ``frame`` (the proximal ends of the parts the fitting
    asks for, ``mocaplab.fitting.initial.CLICK_JOINTS``) with an independent
    3-D error of :data:`CLICK_NOISE` per coordinate (a person clicks a few
    centimetres off: a joint's centre is inside the body), projected into
    every camera's processed image (the first field of interlaced frames),
    as ``mocaplab.fitting.initial.clicks_to_dict`` writes them.
    """
    from mocaplab.fitting.initial import CLICK_JOINTS, Clicks, clicks_to_dict

    parity = 0 if cfg.render.interlaced else None
    column = 0
    W = skeleton.forward(states[frame, column], scales)
    X = np.array([W[skeleton.parts[skeleton.part_index(p)].node, :3, 3] for p in CLICK_JOINTS])
    rng = np.random.default_rng([cfg.seed, 7, frame])
    X = X + rng.normal(0.0, CLICK_NOISE, X.shape)
    view = rig.field(parity) if parity is not None else rig
    xy = np.stack([cam.project(X) for cam in view])
    clicks = Clicks(frame, CLICK_JOINTS, xy, note=(
        f"simulated clicks: the studio's true joints with a {100 * CLICK_NOISE:.0f} cm "
        "(per coordinate) 3-D error, projected into every camera"))
    return clicks_to_dict(clicks, list(rig.names))


def describe(ds: Dataset) -> str:
    """One line about a synthesized dataset."""
    info = ds.load_json("truth/studio.json")
    m = ds.load_meta()
    return (f"{m.name}: {len(m.cameras)} cameras, {m.frame_count} frames "
            f"{m.image_size[0]}x{m.image_size[1]}, {m.calibration_count} bar positions, "
            f"synthesized in {info['seconds']} s")
