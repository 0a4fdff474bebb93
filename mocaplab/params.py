"""Named parameters over a flat vector: which vary, their bounds, shared values, covariance by name.

Every adjustment of the method solves for a flat vector of unknowns while its
model speaks of named quantities: the self-calibrating bundle adjustment of
section 2.1 (a camera's focal length, principal point, distortion terms) and
the least squares fitting of the body model of section 4 (eq. 9-13: joint
angles, radii, lengths, shape parameters).  This module keeps the two apart,
in the manner of lmfit on top of ``scipy.optimize.least_squares``:

- a :class:`Parameter` is one named scalar, free or fixed, optionally bounded,
  or *shared*: it follows another parameter by name (``value = factor *
  value of the one it follows``), so one unknown drives several quantities
  (one focal length for ``fx`` and ``fy``, one length for a left and a
  right limb);
- a :class:`ParameterSet` orders them; its free (varying, not shared)
  parameters form the flat vector, and it packs named values into that
  vector, unpacks a vector into every named value, gives the bounds arrays
  for scipy and the Jacobian of named values with respect to the vector
  (to chain a model's derivatives by name into the solver's);
- a :class:`Covariance` is the covariance of an adjustment read by name:
  the standard deviation of one parameter, the correlation of two.

Nothing here knows what the names mean.

Examples
--------
>>> from mocaplab.params import Parameter, ParameterSet
>>> ps = ParameterSet([
...     Parameter("thigh", 0.42, lower=0.3, upper=0.6),
...     Parameter("knee", 0.1, vary=False),
...     Parameter("other_thigh", follows="thigh"),
... ])
>>> ps.free
('thigh',)
>>> ps.unpack([0.45])
{'thigh': 0.45, 'knee': 0.1, 'other_thigh': 0.45}
>>> ps.bounds()
(array([0.3]), array([0.6]))
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from .errors import ConfigError, check_array

__all__ = ["Covariance", "Parameter", "ParameterSet"]


@dataclass(frozen=True)
class Parameter:
    """One named scalar of a model.

    Parameters
    ----------
    name : str
        Unique within its :class:`ParameterSet`.
    value : float
        The current (initial, or adjusted) value.  Ignored for a shared
        parameter, whose value its set computes.
    vary : bool
        Solved for (True) or held at ``value`` (False).
    lower, upper : float
        Bounds of a free parameter (``-inf`` and ``inf``: unbounded);
        ``lower <= value <= upper``.
    follows : str, optional
        The name of the parameter this one shares: its value is always
        ``factor`` times that one's, and it is not an unknown of its own.
        The parameter followed must not follow another.
    factor : float
        See ``follows``.

    Examples
    --------
    >>> Parameter("radius", 0.05, lower=0.0)
    Parameter(name='radius', value=0.05, vary=True, lower=0.0, upper=inf, follows=None, factor=1.0)
    >>> Parameter("radius", 0.05, lower=0.1)
    Traceback (most recent call last):
    ...
    mocaplab.errors.ConfigError: parameter 'radius': value 0.05 is outside its bounds [0.1, inf]
    """

    name: str
    value: float = math.nan
    vary: bool = True
    lower: float = -math.inf
    upper: float = math.inf
    follows: str | None = None
    factor: float = 1.0

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"parameter name: expected a non-empty string, got {self.name!r}")
        where = f"parameter {self.name!r}"
        for field in ("value", "lower", "upper", "factor"):
            try:
                object.__setattr__(self, field, float(getattr(self, field)))
            except (TypeError, ValueError):
                raise ConfigError(f"{where}: {field} must be a number, got "
                                  f"{getattr(self, field)!r}") from None
        if math.isnan(self.lower) or math.isnan(self.upper):
            raise ConfigError(f"{where}: bounds must be numbers or +-inf, got "
                              f"[{self.lower}, {self.upper}]")
        if self.lower > self.upper:
            raise ConfigError(f"{where}: lower bound {self.lower} is above the upper bound "
                              f"{self.upper}")
        if self.follows is None:
            if not math.isfinite(self.value):
                raise ConfigError(f"{where}: value must be finite, got {self.value}")
            if not self.lower <= self.value <= self.upper:
                raise ConfigError(f"{where}: value {self.value} is outside its bounds "
                                  f"[{self.lower}, {self.upper}]")
            return
        if not isinstance(self.follows, str) or self.follows == self.name:
            raise ConfigError(f"{where}: follows must name another parameter, got "
                              f"{self.follows!r}")
        if not math.isfinite(self.factor):
            raise ConfigError(f"{where}: factor must be finite, got {self.factor}")
        if not self.vary:
            raise ConfigError(f"{where}: a shared parameter varies with {self.follows!r}; "
                              f"fix {self.follows!r} instead")
        if math.isfinite(self.lower) or math.isfinite(self.upper):
            raise ConfigError(f"{where}: a shared parameter takes the bounds of {self.follows!r}; "
                              "bound that one instead")

    @property
    def shared(self) -> bool:
        """True when the value follows another parameter."""
        return self.follows is not None


@dataclass(frozen=True, eq=False)
class Covariance:
    """The covariance of adjusted parameters, read by name.

    Parameters
    ----------
    names : tuple of str, length n
    matrix : ndarray, shape (n, n)
        Covariance in the order of ``names`` (the squares of the standard
        deviations on the diagonal, in the parameters' units).

    Examples
    --------
    >>> import numpy as np
    >>> cov = Covariance(("a", "b"), np.array([[4.0, 1.0], [1.0, 1.0]]))
    >>> cov.std("a"), cov.corr("a", "b")
    (2.0, 0.5)
    """

    names: tuple[str, ...]
    matrix: np.ndarray

    def __post_init__(self):
        names = tuple(self.names)
        if len(set(names)) != len(names):
            raise ConfigError(f"names: expected unique names, got {list(names)}")
        n = len(names)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "matrix", check_array("matrix", self.matrix, (n, n)))

    @cached_property
    def _index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.names)}

    def index(self, name: str) -> int:
        """Row and column of ``name`` in ``matrix``."""
        try:
            return self._index[name]
        except KeyError:
            raise ConfigError(f"covariance: unknown parameter {name!r} (known: "
                              f"{', '.join(self.names) or 'none'})") from None

    @property
    def stds(self) -> np.ndarray:
        """Standard deviations, shape (n,), in the order of ``names``."""
        return np.sqrt(np.maximum(np.diag(self.matrix), 0))

    @property
    def correlation(self) -> np.ndarray:
        """Correlation matrix, shape (n, n); NaN where a standard deviation is zero."""
        s = self.stds
        outer = np.outer(s, s)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(outer > 0, self.matrix / outer, np.nan)

    def std(self, name: str) -> float:
        """The standard deviation of one parameter."""
        i = self.index(name)
        return float(np.sqrt(max(self.matrix[i, i], 0.0)))

    def corr(self, a: str, b: str) -> float:
        """The correlation of two parameters (NaN when either has zero variance)."""
        i, j = self.index(a), self.index(b)
        d = self.std(a) * self.std(b)
        return float(self.matrix[i, j] / d) if d > 0 else math.nan


@dataclass(frozen=True)
class ParameterSet:
    """Ordered named parameters and the flat vector of the free ones.

    The free parameters are those with ``vary=True`` that share no other
    one's value; the flat vector ``x`` holds them in the set's order.  A
    shared parameter's value is recomputed from the one it follows, so the
    set is always consistent.

    Parameters
    ----------
    parameters : iterable of Parameter
        Unique names; a shared parameter names one of the set that is not
        itself shared.

    Examples
    --------
    One focal length for two image axes, a fixed principal point:

    >>> ps = ParameterSet([Parameter("f", 900.0), Parameter("fx", follows="f"),
    ...                    Parameter("fy", follows="f", factor=0.5),
    ...                    Parameter("cx", 383.5, vary=False)])
    >>> ps.free, ps.pack()
    (('f',), array([900.]))
    >>> ps.updated([910.0])["fy"].value
    455.0
    >>> ps.jacobian(["fx", "fy", "cx"]).toarray()
    array([[1. ],
           [0.5],
           [0. ]])
    >>> ps.set("cx", vary=True).free
    ('f', 'cx')
    """

    parameters: tuple[Parameter, ...]

    def __post_init__(self):
        params = tuple(self.parameters)
        for p in params:
            if not isinstance(p, Parameter):
                raise ConfigError(f"parameters: expected Parameter objects, got {type(p).__name__}")
        names = [p.name for p in params]
        dup = sorted(n for n, k in Counter(names).items() if k > 1)
        if dup:
            raise ConfigError(f"parameters: names must be unique, repeated: {', '.join(dup)}")
        by_name = {p.name: p for p in params}
        out = []
        for p in params:
            if p.shared:
                lead = by_name.get(p.follows)
                if lead is None:
                    raise ConfigError(f"parameter {p.name!r} follows {p.follows!r}, which is not "
                                      "in the set")
                if lead.shared:
                    raise ConfigError(f"parameter {p.name!r} follows {p.follows!r}, which itself "
                                      f"follows {lead.follows!r}: follow {lead.follows!r}")
                p = replace(p, value=p.factor * lead.value)
            out.append(p)
        object.__setattr__(self, "parameters", tuple(out))

    # -- lookup -------------------------------------------------------------------------
    @cached_property
    def _by_name(self) -> dict[str, Parameter]:
        return {p.name: p for p in self.parameters}

    @cached_property
    def _free_index(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.free)}

    def __len__(self) -> int:
        return len(self.parameters)

    def __iter__(self) -> Iterator[Parameter]:
        return iter(self.parameters)

    def __contains__(self, name) -> bool:
        return name in self._by_name

    def __getitem__(self, name: str) -> Parameter:
        try:
            return self._by_name[name]
        except (KeyError, TypeError):
            raise ConfigError(f"unknown parameter {name!r}{self._hint()}") from None

    def _hint(self) -> str:
        names = self.names
        shown = ", ".join(names[:8]) + (", ..." if len(names) > 8 else "")
        return f" (the set has {len(names)}: {shown})" if names else " (the set is empty)"

    @property
    def names(self) -> tuple[str, ...]:
        """Every name, in order."""
        return tuple(p.name for p in self.parameters)

    @cached_property
    def free(self) -> tuple[str, ...]:
        """The names of the free parameters: the entries of the flat vector, in order."""
        return tuple(p.name for p in self.parameters if p.vary and not p.shared)

    @property
    def size(self) -> int:
        """Length of the flat vector."""
        return len(self.free)

    @property
    def values(self) -> dict[str, float]:
        """Every parameter's current value by name."""
        return {p.name: p.value for p in self.parameters}

    # -- the flat vector -----------------------------------------------------------------
    def pack(self, values: Mapping[str, float] | None = None) -> np.ndarray:
        """The flat vector, shape (n_free,), of the free parameters.

        Parameters
        ----------
        values : mapping of str to float, optional
            Values by name; free parameters not named take their current
            value.  Values of fixed and shared parameters are accepted (so
            that ``pack(unpack(x))`` is ``x``) and not packed: they are not
            unknowns.  A name not in the set is an error.
        """
        vals = {}
        if values is not None:
            for name, v in values.items():
                self[name]
                vals[name] = v
        x = np.array([float(vals.get(n, self._by_name[n].value)) for n in self.free])
        if not np.all(np.isfinite(x)):
            bad = [n for n, v in zip(self.free, x, strict=True) if not np.isfinite(v)]
            raise ConfigError(f"pack: values must be finite, got {', '.join(bad)}")
        return x

    def _vector(self, x) -> np.ndarray:
        return check_array("x", x, (self.size,), finite=True)

    def unpack(self, x) -> dict[str, float]:
        """Every parameter's value by name for the flat vector ``x`` (n_free,).

        Fixed parameters keep their value, shared ones follow theirs.
        """
        return self.updated(x).values

    def values_at(self, x) -> dict[str, float]:
        """``updated(x).values`` without building the new set (a solver's inner loop): every
        value by name, the free ones from ``x`` (n_free,), the shared ones following them."""
        x = self._vector(x)
        v = {p.name: p.value for p in self.parameters}
        for name, i in self._free_index.items():
            v[name] = float(x[i])
        for p in self.parameters:
            if p.shared:
                v[p.name] = p.factor * v[p.follows]
        return v

    def updated(self, x) -> ParameterSet:
        """A new set whose free parameters take the values of ``x`` (n_free,).

        Bounds are not enforced here (the solver does that with
        :meth:`bounds`); a value outside them is an error.
        """
        x = self._vector(x)
        new = [replace(p, value=float(x[self._free_index[p.name]]))
               if p.name in self._free_index else p for p in self.parameters]
        return ParameterSet(tuple(new))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lower, upper)``, each shape (n_free,): the ``bounds`` of ``scipy.optimize.least_squares``."""
        free = [self._by_name[n] for n in self.free]
        return (np.array([p.lower for p in free], dtype=np.float64),
                np.array([p.upper for p in free], dtype=np.float64))

    def jacobian(self, names: Iterable[str] | None = None) -> sp.csr_matrix:
        """Derivatives of named values with respect to the flat vector.

        Parameters
        ----------
        names : iterable of str, optional
            The rows (default: every parameter, in order).

        Returns
        -------
        scipy.sparse.csr_matrix, shape (len(names), n_free)
            1 where a name is a free parameter, its ``factor`` where it
            shares a free one, zero rows for fixed parameters.  A model's
            Jacobian by name ``J_named`` (m, len(names)) gives the solver's as
            ``J_named @ jacobian(names)``; since the map is linear,
            ``jacobian(names) @ dx`` is also the change of the named values for
            a step ``dx``.
        """
        names = self.names if names is None else tuple(names)
        rows, cols, vals = [], [], []
        for i, n in enumerate(names):
            p = self[n]
            lead = p.follows if p.shared else n
            j = self._free_index.get(lead)
            if j is not None:
                rows.append(i)
                cols.append(j)
                vals.append(p.factor if p.shared else 1.0)
        return sp.csr_matrix((np.array(vals, dtype=np.float64), (rows, cols)),
                             shape=(len(names), self.size))

    # -- configuration -------------------------------------------------------------------
    def set(self, *names: str, **changes) -> ParameterSet:
        """A new set with fields of the named parameters changed (``vary``, bounds, ``value``...).

        Examples
        --------
        >>> ps = ParameterSet([Parameter("a", 1.0), Parameter("b", 2.0)])
        >>> ps.set("a", "b", vary=False).free
        ()
        >>> ps.set("c", vary=False)
        Traceback (most recent call last):
        ...
        mocaplab.errors.ConfigError: unknown parameter 'c' (the set has 2: a, b)
        """
        for n in names:
            self[n]
        allowed = {"value", "vary", "lower", "upper", "follows", "factor"}
        bad = sorted(set(changes) - allowed)
        if bad:
            raise ConfigError(f"set: unknown field(s) {', '.join(bad)} (expected some of "
                              f"{', '.join(sorted(allowed))})")
        chosen = set(names)
        return ParameterSet(tuple(replace(p, **changes) if p.name in chosen else p
                                  for p in self.parameters))

    # -- precision -----------------------------------------------------------------------
    def covariance(self, matrix, names: Iterable[str] | None = None) -> Covariance:
        """The covariance of the flat vector, read by name.

        Parameters
        ----------
        matrix : ndarray, shape (n_free, n_free)
            Covariance of the free parameters, in the order of :attr:`free`.
        names : iterable of str, optional
            Parameters to report (default: the free ones, the matrix as it
            is); a shared parameter's covariance is propagated through its
            factor, a fixed one has zero variance.

        Returns
        -------
        Covariance
        """
        m = check_array("matrix", matrix, (self.size, self.size))
        if names is None:
            return Covariance(self.free, m)
        names = tuple(names)
        J = self.jacobian(names).toarray()
        return Covariance(names, J @ m @ J.T)
