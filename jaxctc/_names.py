"""Names and units: static, hashable metadata of a `Model` (coordinates, inputs, constraints) and
of a `ServoConstraint` (its rows) for plots, tables and messages.  Never pytree leaves: they are
part of the tree structure (aux data), so they cost nothing under jit and vmap."""

from __future__ import annotations

from typing import Any, Optional

__all__ = ["_Names", "labels", "mapping", "check_labels", "MODEL_KINDS", "with_unit", "fitting"]

#: the kinds of `Model.names` / `Model.units` whose lengths are known (q: n, u: l, phi: m)
MODEL_KINDS = {"q": "n", "u": "l", "phi": "m"}


class _Names:
    """Hashable, static container {kind: tuple of strings} (names or units)."""

    def __init__(self, mapping):
        self.mapping = {k: tuple(v) for k, v in dict(mapping).items()}
        self._key = tuple(sorted(self.mapping.items()))

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, _Names) and self._key == other._key

    def __getitem__(self, k):
        return self.mapping[k]

    def __contains__(self, k):
        return k in self.mapping

    def __repr__(self):
        return f"names({self.mapping})"


def labels(value: Any, where: str, argument: str) -> Optional[tuple[str, ...]]:
    """`value` (None or a sequence of strings) as a tuple of strings; TypeError naming
    `argument` otherwise (a single string is refused: it is not one label per row)."""
    if value is None:
        return None
    if isinstance(value, str) or not hasattr(value, "__iter__"):
        raise TypeError(f"{where}: argument '{argument}' must be a sequence of strings (one per row), e.g. "
                        f"('x_tip', 'z_tip'), got {value!r}")
    out = tuple(value)
    bad = [v for v in out if not isinstance(v, str)]
    if bad:
        raise TypeError(f"{where}: argument '{argument}' must hold strings only, got {bad[0]!r} "
                        f"({type(bad[0]).__name__}) in {out!r}")
    return out


def mapping(value: Any, where: str, argument: str, kinds: Optional[tuple[str, ...]] = None) -> Optional[_Names]:
    """`Model(names=...)` / `Model(units=...)`: a dict {kind: sequence of strings} as `_Names`;
    with `kinds`, keys outside them are refused."""
    if value is None or isinstance(value, _Names):
        return value
    if not hasattr(value, "items"):
        raise TypeError(f"{where}: argument '{argument}' must be a dict {{kind: tuple of strings}} (kinds "
                        f"'q', 'u', 'phi'), got {type(value).__name__}")
    if kinds is not None:
        bad = [k for k in value if k not in kinds]
        if bad:
            raise ValueError(f"{where}: argument '{argument}' has key(s) {bad}; expected keys among {list(kinds)}")
    return _Names({k: labels(v, where, f"{argument}[{k!r}]") for k, v in value.items()})


def check_labels(value: Optional[tuple], count: int, where: str, argument: str, what: str) -> None:
    """ValueError naming `argument` unless `value` (None or a tuple) has `count` entries; `what`
    says what they are ("l = 2, one per servo-constraint")."""
    if value is not None and len(value) != count:
        raise ValueError(f"{where}: argument '{argument}' must have {count} entries ({what}), got {len(value)}: "
                         f"{value!r}")


def fitting(value: Optional[tuple], count: int, prefix: Optional[str] = None, start: int = 0) -> tuple[str, ...]:
    """`value` when it has `count` entries, else defaults: prefix0, prefix1, ... (with `prefix`)
    or "" each (units)."""
    if value is not None and len(value) == count:
        return tuple(value)
    return tuple(f"{prefix}{i + start}" for i in range(count)) if prefix is not None else ("",) * count


def with_unit(name: str, unit: str) -> str:
    """"x_tip [m]", or the name alone when the unit is empty."""
    return f"{name} [{unit}]" if unit else name
