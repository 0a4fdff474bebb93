"""The benchmarks' figure type, their goals, and the table the README is made from.

A goal is written ``"<= x"``, ``">= x"``, ``"< x"``, ``"> x"`` or ``"a-b"``
(both ends included); a figure with a goal says whether it met it.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from typing import NamedTuple

import numpy as np

from ..errors import ConfigError

__all__ = ["Figure", "Goal", "format_table", "goal_met", "parse_goal"]

_GOAL = re.compile(r"^\s*(<=|>=|<|>)\s*([-+0-9.eE]+)\s*$")
_RANGE = re.compile(r"^\s*([-+0-9.eE]+)\s*-\s*([-+0-9.eE]+)\s*$")


class Goal(NamedTuple):
    """A parsed goal: ``op`` is ``"<="``, ``">="``, ``"<"``, ``">"`` or ``"range"``.

    ``low`` and ``high`` are the bounds (``None`` on an open side); a range
    includes both.
    """

    op: str
    low: float | None
    high: float | None


def parse_goal(goal: str) -> Goal:
    """The goal written ``<= x``, ``>= x``, ``< x``, ``> x`` or ``a-b``.

    Examples
    --------
    >>> parse_goal("<= 1.5")
    Goal(op='<=', low=None, high=1.5)
    >>> parse_goal("0.8-1.2")
    Goal(op='range', low=0.8, high=1.2)
    """
    try:
        m = _GOAL.match(goal)
        if m:
            op, x = m.group(1), float(m.group(2))
            return Goal(op, x, None) if op[0] == ">" else Goal(op, None, x)
        m = _RANGE.match(goal)
        if m:
            return Goal("range", float(m.group(1)), float(m.group(2)))
    except (TypeError, ValueError):
        pass
    raise ConfigError(f"goal: expected '<= x', '>= x' or 'a-b', got {goal!r}")


def goal_met(value: float, goal: str) -> bool:
    """Whether ``value`` meets a goal written ``<= x``, ``>= x``, ``< x``, ``> x`` or ``a-b``.

    Examples
    --------
    >>> goal_met(1.2, "<= 1.5"), goal_met(0.7, "0.8-1.2")
    (True, False)
    """
    g = parse_goal(goal)
    if g.op == "<=":
        return value <= g.high
    if g.op == "<":
        return value < g.high
    if g.op == ">=":
        return value >= g.low
    if g.op == ">":
        return value > g.low
    return g.low <= value <= g.high


@dataclass(frozen=True)
class Figure:
    """One measured figure, with its goal (``"<= 1.5"``, ``">= 0.9"``, ``"0.8-1.2"``).

    Attributes
    ----------
    name : str
        snake_case, stable once published.
    value : float or None
        ``None`` when it could not be measured (a non-finite value becomes
        ``None`` and says so in ``note``).
    unit : str
    goal : str or None
    met : bool or None
        Whether ``value`` meets ``goal`` (set from them; ``False`` without a
        value), ``None`` without a goal.
    peer : dict or None
        ``{"name": ..., "value": ...}`` of the peer measured beside it.
    note : str or None

    Examples
    --------
    >>> Figure("rms_mm", 1.2, "mm", "<= 1.5").to_dict()
    {'name': 'rms_mm', 'value': 1.2, 'unit': 'mm', 'goal': '<= 1.5', 'met': True}
    >>> Figure("rms_mm", float("nan"), "mm", "<= 1.5").to_dict()["note"]
    'not finite (nan)'
    """

    name: str
    value: float | None
    unit: str = ""
    goal: str | None = None
    met: bool | None = None
    peer: dict | None = None
    note: str | None = None

    def __post_init__(self):
        if self.value is not None:
            value = float(self.value)
            object.__setattr__(self, "value", value)
            if not np.isfinite(value):
                object.__setattr__(self, "note", (self.note + "; " if self.note else "")
                                   + f"not finite ({value})")
                object.__setattr__(self, "value", None)
        if self.goal is not None:
            object.__setattr__(self, "met", False if self.value is None
                               else goal_met(self.value, self.goal))

    def to_dict(self) -> dict:
        """The JSON form: every field that is set, and ``value`` always."""
        return {k: v for k, v in asdict(self).items() if v is not None or k == "value"}


def _fmt(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        if v == 0 or 1e-3 <= abs(v) < 1e5:
            return f"{v:.4g}"
        return f"{v:.3e}"
    return str(v)


def format_table(results: list[dict]) -> str:
    """Markdown table of benchmark results (the README's table is made from this).

    Parameters
    ----------
    results : list of dict
        The JSON-ready objects of :func:`mocaplab.bench.run_bench`.

    Returns
    -------
    str

    Examples
    --------
    >>> print(format_table([{"bench": "x", "figures": [Figure("a", 2.0, "s", "<= 1").to_dict()]}]))
    | bench | figure | value | unit | goal | met | peer | note |
    |---|---|---|---|---|---|---|---|
    | x | a | 2 | s | <= 1 | **no** |  |  |
    """
    lines = ["| bench | figure | value | unit | goal | met | peer | note |",
             "|---|---|---|---|---|---|---|---|"]
    for r in results:
        for f in r["figures"]:
            peer = f.get("peer")
            peer_s = f"{peer['name']}: {_fmt(peer.get('value'))}" if peer else ""
            met = f.get("met")
            lines.append(f"| {r['bench']} | {f['name']} | {_fmt(f.get('value'))} | "
                         f"{f.get('unit', '')} | {f.get('goal') or ''} | "
                         f"{'' if met is None else ('yes' if met else '**no**')} | {peer_s} | "
                         f"{f.get('note') or ''} |")
    return "\n".join(lines)
