"""The named unknowns of the body model and their flat vector (the paper's eq. 1 over frames).

The state of one frame is ``S_body = [S_skel, S_motion]`` (eq. 1) with the
primitives' radii; a fit over several frames shares the body (lengths,
shape, radii) and has one motion per frame.  Names:

- ``<dof>@<k>``: DoF ``<dof>`` (``Skeleton.dof_names``) of the problem's frame
  ``k`` (0-based within the problem);
- ``length:<part>``: the length coefficient ``s`` of a part (``S_skel``);
- ``shape:<name>``: a higher-level shape parameter (section 3.3: "upper arm
  width" scales all the radii of a region);
- ``radius:<i>:<x|y|z>``: a factor on one radius of primitive ``i``.

:func:`body_parameters` builds the :class:`~mocaplab.params.ParameterSet` of a
problem from a :class:`BodyState` and the groups to solve for, with the
configuration's fixed names, bounds and left/right sharing; :class:`BodyState`
is read back from the solved set.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from ..body.model import BodyModel
from ..errors import ConfigError, ShapeError
from ..params import Parameter, ParameterSet

__all__ = ["GROUPS", "BodyState", "body_parameters", "mirror_name"]

#: The groups of unknowns a solve may free: the skeleton's (motion, lengths) and the
#: primitives' (shape parameters, radii), which the paper alternates (section 4.3).
GROUPS = ("motion", "lengths", "shape", "radii")

_AXES = "xyz"


@dataclass(frozen=True)
class BodyState:
    """The body's shape and its motion over F frames.

    Attributes
    ----------
    theta : ndarray, shape (F, D)
        ``S_motion`` of every frame (radians, metres for the root's translations).
    scales : ndarray, shape (P,)
        ``S_skel``: one length coefficient per part.
    shape : ndarray, shape (S,)
        The model's shape parameters (1: the default adult).
    radii : ndarray, shape (M, 3)
        Factors on every primitive's three radii (1: as the shape gives them).
    """

    theta: np.ndarray
    scales: np.ndarray
    shape: np.ndarray
    radii: np.ndarray

    def __post_init__(self):
        for name in ("theta", "scales", "shape", "radii"):
            a = np.array(getattr(self, name), dtype=np.float64)
            if not np.all(np.isfinite(a)):
                raise ConfigError(f"BodyState.{name}: expected finite values")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        if self.theta.ndim != 2:
            raise ShapeError(f"BodyState.theta: expected shape (F, D), got {self.theta.shape}")

    @classmethod
    def initial(cls, model: BodyModel, theta, scales=None, shape=None) -> BodyState:
        """A state from poses (F, D) or (D,), with the default body where not given."""
        th = np.atleast_2d(np.asarray(theta, dtype=np.float64))
        s = model.skeleton.unit_scales() if scales is None else scales
        g = model.unit_shape() if shape is None else shape
        return cls(th, s, g, np.ones((len(model), 3)))

    @property
    def n_frames(self) -> int:
        return len(self.theta)

    def frame(self, k: int) -> BodyState:
        """The state of frame ``k`` alone (the same body)."""
        return replace(self, theta=self.theta[k:k + 1])

    def with_theta(self, theta) -> BodyState:
        return replace(self, theta=np.atleast_2d(np.asarray(theta, dtype=np.float64)))

    def model_radii(self, model: BodyModel) -> np.ndarray:
        """The primitives' radii (M, 3) in metres: shaped, scaled by length, times the factors."""
        return model.shaped_radii(self.scales, self.shape) * self.radii

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"theta": self.theta, "scales": self.scales, "shape": self.shape,
                "radii": self.radii}

    @classmethod
    def from_arrays(cls, d: Mapping) -> BodyState:
        return cls(d["theta"], d["scales"], d["shape"], d["radii"])


def mirror_name(name: str) -> str | None:
    """The other side's name of a left or right part (``thigh_l`` <-> ``thigh_r``), else None."""
    for a, b in (("_l", "_r"), ("_r", "_l")):
        if name.endswith(a):
            return name[: -len(a)] + b
        if f"{a}_" in name:
            return name.replace(f"{a}_", f"{b}_", 1)
    return None


def _names(model: BodyModel, n_frames: int) -> tuple[list[list[str]], list[str], list[str],
                                                     list[str]]:
    sk = model.skeleton
    motion = [[f"{d}@{k}" for d in sk.dof_names] for k in range(n_frames)]
    lengths = [f"length:{p}" for p in sk.part_names]
    shape = [f"shape:{s}" for s in model.shape_names]
    radii = [f"radius:{i}:{a}" for i in range(len(model)) for a in _AXES]
    return motion, lengths, shape, radii


def body_parameters(model: BodyModel, state: BodyState, free: Sequence[str], *,
                    fixed: Sequence[str] = (), bounds: Mapping[str, tuple[float, float]] | None = None,
                    symmetric: bool = True, hard_limits: bool = False) -> ParameterSet:
    """The parameters of a fit of ``state`` with the groups ``free`` solved for.

    Parameters
    ----------
    model : BodyModel
    state : BodyState
        Initial values (its frames are the problem's frames).
    free : sequence of str
        Groups of :data:`GROUPS` to solve for; the others are held.
    fixed : sequence of str
        Names held at their values even in a free group: a DoF's name (every
        frame, e.g. ``"wrist_l_flex"``) or ``<dof>@<k>``, ``length:<part>``,
        ``shape:<name>``, ``radius:<i>:<axis>``.
    bounds : mapping of str to (lower, upper), optional
        Bounds by the same names (a DoF's name bounds it in every frame).
    symmetric : bool
        Left and right parts share one length coefficient (``length:thigh_r``
        follows ``length:thigh_l``): a person's limbs are as long on both sides
        to well within what one frame can measure.
    hard_limits : bool
        Bound every DoF by the skeleton's joint limits (otherwise the limits
        are a soft prior of the fit, see ``FitConfig.limit_sigma``).
    """
    bad = sorted(set(free) - set(GROUPS))
    if bad:
        raise ConfigError(f"free: unknown group(s) {bad}; expected some of {list(GROUPS)}")
    sk = model.skeleton
    motion, lengths, shape, radii = _names(model, state.n_frames)
    if state.theta.shape[1] != sk.n_dofs:
        raise ShapeError(f"state.theta: expected {sk.n_dofs} DoFs, got {state.theta.shape[1]}")
    fixed = set(fixed)
    bounds = dict(bounds or {})
    known = set(sk.dof_names) | {n for row in motion for n in row} | set(lengths) | set(shape) \
        | set(radii)
    for n in list(fixed) + list(bounds):
        if n not in known:
            raise ConfigError(f"fitting: unknown parameter {n!r} (expected a DoF name, "
                              "<dof>@<frame>, length:<part>, shape:<name> or radius:<i>:<axis>)")
    params = []

    def add(name, value, group, base=None, limits=None):
        vary = group in free and name not in fixed and (base is None or base not in fixed)
        lo, hi = bounds.get(name, bounds.get(base, limits if limits is not None else
                                             (-np.inf, np.inf)))
        if vary:
            value = float(np.clip(value, lo, hi))
        else:
            lo, hi = -np.inf, np.inf
        params.append(Parameter(name, float(value), vary=vary, lower=lo, upper=hi))

    lim = sk.limits
    for k, row in enumerate(motion):
        for j, name in enumerate(row):
            add(name, state.theta[k, j], "motion", sk.dof_names[j],
                tuple(lim[j]) if hard_limits else None)
    part_names = sk.part_names
    for j, name in enumerate(lengths):
        add(name, state.scales[j], "lengths", limits=(0.5, 2.0))
    for j, name in enumerate(shape):
        add(name, state.shape[j], "shape", limits=(0.3, 3.0))
    for i, name in enumerate(radii):
        add(name, state.radii.ravel()[i], "radii", limits=(0.3, 3.0))
    if symmetric:
        seen = set()
        for p in part_names:
            other = mirror_name(p)
            if other in part_names and other not in seen:
                seen.add(p)
                lead = next(q for q in params if q.name == f"length:{p}")
                k = next(i for i, q in enumerate(params) if q.name == f"length:{other}")
                if lead.vary:
                    params[k] = Parameter(f"length:{other}", follows=f"length:{p}")
    return ParameterSet(params)


def state_from_parameters(model: BodyModel, ps: ParameterSet, n_frames: int,
                          x=None) -> BodyState:
    """The :class:`BodyState` of a parameter set made by :func:`body_parameters` (at the
    flat vector ``x`` of its free parameters, if given: ``ps.updated(x)``'s state)."""
    v = ps.values if x is None else ps.values_at(x)
    motion, lengths, shape, radii = _names(model, n_frames)
    return BodyState(np.array([[v[n] for n in row] for row in motion]),
                     np.array([v[n] for n in lengths]), np.array([v[n] for n in shape]),
                     np.array([v[n] for n in radii]).reshape(len(model), 3))


@dataclass(frozen=True)
class Columns:
    """Where each named quantity of frame k sits in a problem's named Jacobian."""

    motion: np.ndarray
    lengths: np.ndarray
    shape: np.ndarray
    radii: np.ndarray
    names: tuple[str, ...] = field(default=())


def frame_columns(model: BodyModel, k: int) -> Columns:
    """The names of frame ``k``'s quantities in the order :mod:`observations` fills them."""
    motion, lengths, shape, radii = _names(model, k + 1)
    names = tuple(motion[k] + lengths + shape + radii)
    D, P, S = len(motion[k]), len(lengths), len(shape)
    idx = np.arange(len(names))
    return Columns(idx[:D], idx[D:D + P], idx[D + P:D + P + S], idx[D + P + S:], names)
