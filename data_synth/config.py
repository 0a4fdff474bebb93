"""Studio parameters: one frozen dataclass per part of the studio, presets, TOML overrides."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mocaplab.errors import ConfigError

__all__ = [
    "CHOICES",
    "LATER_KEYS",
    "PRESETS",
    "RANGES",
    "BarConfig",
    "CameraConfig",
    "MotionConfig",
    "RenderConfig",
    "StudioConfig",
    "SubjectConfig",
    "check_config",
    "load_config",
    "preset",
]


@dataclass(frozen=True)
class SubjectConfig:
    height: float = 1.75          # standing height in metres; all bone lengths scale with it
    girth: float = 1.0            # multiplies every cross-section radius
    limb_girth: dict = field(default_factory=dict)  # per part name, e.g. {"thigh_l": 1.1}
    leg_length: float = 1.0       # extra coefficient on thighs and shanks
    arm_length: float = 1.0       # extra coefficient on upper arms and forearms
    texel_mm: float = 1.5         # texture resolution on the body surface
    mesh_edge_mm: float = 9.0     # approximate triangle edge length of the body mesh
    cloth_texture: str = "procedural"  # shirt and trousers: "procedural" (noise, stripes,
    #                               twill) or "photo" (a real photograph per part; shoes and
    #                               hair stay procedural)
    skin_texture: str = "procedural"   # skin of the head, neck, forearms, hands: the same
    photo_texel_mm: float = 2.0   # size of one photograph pixel on the body: half the
    #                               footprint of a default image pixel at the walking line
    #                               (3.9 mm), so the photographs' finest detail reaches the
    #                               images' Nyquist frequency and the S x S area sampling and the
    #                               optical blur filter what lies above it (neither blurred away
    #                               nor aliased); photographs are prefiltered when the texel_mm
    #                               atlas is coarser than this


@dataclass(frozen=True)
class MotionConfig:
    frames: int = 30              # number of frames
    fps: float = 25.0             # frames per second
    speed: float = 1.35           # walking speed, m/s
    cycle: float = 1.10           # gait cycle duration, s (cadence = 120 / cycle steps/min)
    heading_deg: float = 0.0      # walking direction in the ground plane (0 = world +x)
    phase: float = 0.0            # gait phase of frame 0 (0 = left heel strike)
    centre: tuple = (0.0, 0.0)    # ground point passed at mid-sequence (x, y), metres
    arm_swing: float = 1.0        # scales shoulder and elbow swing
    style_noise_deg: float = 1.5  # amplitude of smooth random deviations added to every angle


@dataclass(frozen=True)
class CameraConfig:
    count: int = 3                # cameras in a line, left to right
    baseline: float = 0.65        # distance between neighbouring cameras, metres
    distance: float = 3.5         # from the line of cameras to the walking line, metres
    height: float = 1.0           # camera height, metres
    aim_height: float = 0.95      # height of the convergence point on the walking line
    width: int = 768              # image width, pixels
    image_height: int = 576       # image height, pixels
    focal: float = 900.0          # focal length in pixels (square pixels in frames)
    k1: float = -0.08             # radial distortion (normalised units), per camera jittered
    k2: float = 0.06
    k3: float = 0.0
    tangential: float = 2e-4      # size of p1, p2 (random sign per camera)
    principal_jitter_px: float = 6.0  # principal points scatter around the image centre
    gain_jitter: float = 0.08     # per-camera gain = 1 +- this
    offset_jitter: float = 6.0    # per-camera offset +- this many grey levels


@dataclass(frozen=True)
class RenderConfig:
    supersample: int = 3          # samples per pixel side: each pixel integrates S x S samples
    interlaced: bool = True       # two fields per frame, exposed field_delay apart
    field_delay: float = 0.02     # seconds between the fields (PAL)
    first_field: int = 0          # parity of the field exposed first
    noise: float = 2.0            # Gaussian sensor noise, grey levels
    blur: float = 0.5             # optical blur, Gaussian sigma in pixels
    background: str = "plain"     # "plain", "textured" (a procedural wall and floor) or
    #                               "photo": a cluttered photographic backdrop, a wall and a
    #                               floor textured with different photographs and `panels`
    #                               photo-textured flat panels at other depths behind the walker
    #                               (its depth is in the truth maps, see studio.py)
    photo_texel_mm: float = 3.0   # size of one photograph pixel on the backdrop: half a default
    #                               image pixel's footprint on the wall (6.7 mm at 6 m); the
    #                               panels, nearer, get slightly coarser than half a pixel
    panels: int = 4               # photo-textured panels between the walker and the wall
    background_level: float = 0.30  # albedo of the plain background
    exposure: float = 1.0         # radiance to grey scale
    ambient: float = 0.35         # ambient light
    light: tuple = (-0.35, -0.8, 0.5)  # direction towards the key light (world)


@dataclass(frozen=True)
class BarConfig:
    length: float = 1.0           # distance between the two targets, metres
    positions: int = 100          # bar positions in the volume
    target_radius: float = 0.010  # radius of the retro-reflective target, metres
    volume: tuple = ((-1.1, 1.1), (-0.7, 0.7), (0.25, 1.75))  # x, y, z ranges of the bar centre
    occlusion_rate: float = 0.03  # probability a target is occluded in one camera
    partial_rate: float = 0.02    # probability a target is half covered in one camera
    stray_rate: float = 0.15      # probability an image shows a stray reflection
    noise: float = 2.0            # sensor noise, grey levels
    blur: float = 0.6             # optical blur sigma, pixels


@dataclass(frozen=True)
class StudioConfig:
    name: str = "studio"
    seed: int = 0
    subject: SubjectConfig = field(default_factory=SubjectConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    cameras: CameraConfig = field(default_factory=CameraConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    bar: BarConfig = field(default_factory=BarConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def digest(self) -> str:
        """Short hash of every parameter: the cache key of a synthesized dataset.

        Keys of :data:`LATER_KEYS` are left out while they hold their default
        values, so a config that does not use them keeps the digest it had
        before they existed.
        """
        values = self.to_dict()
        for section, keys in LATER_KEYS.items():
            default = dataclasses.asdict(type(getattr(self, section))())
            for k in keys:
                if values[section][k] == default[k]:
                    del values[section][k]
        text = json.dumps(values, sort_keys=True, default=list)
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    def with_overrides(self, overrides: dict, *, source: str = "overrides") -> StudioConfig:
        """A copy with ``{section: {key: value}}`` (or top-level ``name``/``seed``) applied."""
        changes: dict[str, Any] = {}
        for key, value in overrides.items():
            sub = getattr(self, key, None) if key in _SECTIONS else None
            if key in ("name", "seed"):
                changes[key] = type(getattr(self, key))(value)
            elif sub is not None:
                if not isinstance(value, dict):
                    raise ConfigError(f"{source}: [{key}] must be a table, got {value!r}")
                changes[key] = _override(sub, value, f"{source}: [{key}]", key)
            else:
                raise ConfigError(f"{source}: unknown section or key {key!r}; expected one of "
                                  f"{['name', 'seed', *_SECTIONS]}")
        return dataclasses.replace(self, **changes)


_SECTIONS = ("subject", "motion", "cameras", "render", "bar")

#: Keys added after datasets were published, by section (see :meth:`StudioConfig.digest`).
LATER_KEYS: dict[str, tuple[str, ...]] = {
    "subject": ("cloth_texture", "skin_texture", "photo_texel_mm"),
    "render": ("photo_texel_mm", "panels"),
}

#: Allowed values of the enumerated keys, by (section, key).
CHOICES: dict[tuple[str, str], tuple[str, ...]] = {
    ("subject", "cloth_texture"): ("procedural", "photo"),
    ("subject", "skin_texture"): ("procedural", "photo"),
    ("render", "background"): ("plain", "textured", "photo"),
}
#: Closed ranges of the bounded numeric keys, by (section, key).
RANGES: dict[tuple[str, str], tuple[float, float]] = {
    ("motion", "frames"): (1, 1_000_000),
    ("subject", "photo_texel_mm"): (0.1, 100.0),
    ("render", "photo_texel_mm"): (0.1, 100.0),
    ("render", "panels"): (0, 16),
}


def check_config(cfg: StudioConfig, *, source: str = "config") -> StudioConfig:
    """``cfg`` itself when every enumerated and bounded key holds an allowed value.

    Raises
    ------
    ConfigError
        Naming the first offending key and what it allows.
    """
    for section in _SECTIONS:
        sub = getattr(cfg, section)
        for f in dataclasses.fields(sub):
            _check_value(section, f.name, getattr(sub, f.name), f"{source}: [{section}]")
    return cfg


def _check_value(section: str, key: str, value, where: str) -> None:
    allowed = CHOICES.get((section, key))
    if allowed is not None and value not in allowed:
        raise ConfigError(f"{where}.{key}: expected one of {list(allowed)}, got {value!r}")
    bounds = RANGES.get((section, key))
    if bounds is not None and (isinstance(value, bool) or not isinstance(value, int | float)
                               or not bounds[0] <= value <= bounds[1]):
        raise ConfigError(f"{where}.{key}: expected a value in [{bounds[0]}, {bounds[1]}], "
                          f"got {value!r}")


def _override(obj, values: dict, where: str, section: str):
    fields = {f.name: f for f in dataclasses.fields(obj)}
    changes = {}
    for k, v in values.items():
        if k not in fields:
            raise ConfigError(f"{where}: unknown key {k!r}; expected one of {sorted(fields)}")
        cur = getattr(obj, k)
        try:
            if isinstance(cur, bool):
                if not isinstance(v, bool):
                    raise TypeError
                new = v
            elif isinstance(cur, int | float):
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise TypeError
                new = type(cur)(v)
                if isinstance(cur, int) and new != v:
                    raise TypeError
            elif isinstance(cur, tuple):
                new = _as_tuple(v)
            elif isinstance(cur, dict):
                if not isinstance(v, dict):
                    raise TypeError
                new = dict(v)
            else:
                if not isinstance(v, type(cur)):
                    raise TypeError
                new = v
        except (TypeError, ValueError):
            raise ConfigError(f"{where}.{k}: expected a value like {cur!r}, got {v!r}") from None
        changes[k] = new
        _check_value(section, k, new, where)
    return dataclasses.replace(obj, **changes)


def _as_tuple(v):
    if not isinstance(v, list | tuple):
        raise TypeError
    return tuple(_as_tuple(x) if isinstance(x, list | tuple) else x for x in v)


PRESETS: dict[str, dict] = {
    # What the paper's lab recorded: 30 PAL frames of a walk, three cameras.
    "default": {"name": "walk-default"},
    # Seconds to synthesize, for tests: half-size images, a few frames.
    "small": {
        "name": "walk-small",
        "subject": {"texel_mm": 3.0, "mesh_edge_mm": 18.0},
        "motion": {"frames": 4},
        "cameras": {"width": 384, "image_height": 288, "focal": 450.0,
                    "principal_jitter_px": 3.0},
        "render": {"supersample": 2, "blur": 0.4},
        "bar": {"positions": 60},
    },
    # The default walk in front of a cluttered photographic backdrop, with clothing and
    # skin textured from real photographs instead of procedural noise.
    "photo": {
        "name": "walk-photo",
        "subject": {"cloth_texture": "photo", "skin_texture": "photo"},
        "render": {"background": "photo"},
    },
}


def preset(name: str, *, seed: int = 0) -> StudioConfig:
    """A named preset (``default``, ``small`` or ``photo``) with the given seed."""
    if name not in PRESETS:
        raise ConfigError(f"preset: expected one of {sorted(PRESETS)}, got {name!r}")
    return StudioConfig(seed=seed).with_overrides(PRESETS[name], source=f"preset {name!r}")


def load_config(path: str | Path, base: StudioConfig | None = None) -> StudioConfig:
    """Apply a TOML file of overrides (sections as in :class:`StudioConfig`) to ``base``."""
    path = Path(path)
    try:
        values = tomllib.loads(path.read_text())
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from None
    return (base or StudioConfig()).with_overrides(values, source=str(path))
