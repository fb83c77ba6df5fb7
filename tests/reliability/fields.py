"""The field kinds of the reliability battery: for each, a strategy of valid values, the contract a value must meet
(as the field's docstring states it), and the hostile values every field is tried with.

A :class:`Field` is a constructor argument: ``valid`` draws values its documentation allows, ``ok(value)`` says
whether the documentation allows ``value`` (an accepted value that is not ``ok`` is a silent wrong answer), and
``names`` are the spellings an error message may use for it (the field's name by default).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from hypothesis import strategies as st

HOSTILE = (-1, 0, -2.5, -1e-300, math.nan, -math.nan, math.inf, -math.inf, 1e300, -1e300, 10**30, 2**64, 1e-300,
           2.5, "1", "nan", "", "0.3", True, False, None, [1.0], (1.0, 2.0), (1.0, 2.0, 3.0), 1 + 2j, {}, {"a": 1},
           np.float64(math.nan), np.int64(-3), np.float32(2.0), np.bool_(True), object())
"""Values no field should take silently (some are valid for some fields: ``ok`` decides)."""
SIZE_CAP = 64
"""Hostile integers above this are left out for fields that allocate per unit (robots, swarms): those get a test
of their own in a subprocess with a memory limit."""


def hostile(cap: int | None = None) -> st.SearchStrategy:
    """The hostile values, plus arbitrary floats (NaN, inf, subnormal), integers, short strings and lists; integers
    above ``cap`` left out (a size field)."""
    ints = st.integers(-2**70, 2**70) if cap is None else st.integers(-2**70, cap)
    values = st.one_of(st.sampled_from(HOSTILE), st.floats(allow_nan=True, allow_infinity=True), ints,
                       st.text(max_size=3), st.lists(st.floats(allow_nan=True), max_size=3), st.complex_numbers())
    if cap is None:
        return values
    return values.filter(lambda v: not (is_real(v) and math.isfinite(float(v)) and float(v) > cap))


def is_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def is_int(v: Any) -> bool:
    """An integer as the configs take one: an int (numpy's too) or a whole finite float, not a bool."""
    return is_real(v) and (isinstance(v, numbers.Integral) or (math.isfinite(v) and float(v).is_integer()))


def is_strict_int(v: Any) -> bool:
    return is_real(v) and isinstance(v, numbers.Integral)


def finite(v: Any) -> bool:
    try:
        return is_real(v) and math.isfinite(float(v))
    except OverflowError:  # an int beyond any float
        return False


@dataclass
class Field:
    """One argument: ``valid`` values, the documented contract ``ok``, the names a message may use."""

    name: str
    valid: st.SearchStrategy
    ok: Callable[[Any], bool]
    names: tuple[str, ...] = ()
    cap: int | None = None
    """Hostile integers above this are not drawn (see :data:`SIZE_CAP`)."""
    use_error: bool = False
    """Whether a valid-looking value may still be refused when the object is used (it depends on the env: a
    weight vector's length, a swarm that does not fit its box), with a ValueError naming the field."""
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.names = self.names or (self.name,)

    def values(self) -> st.SearchStrategy:
        return st.one_of(self.valid, hostile(self.cap))

    def named_in(self, message: str) -> bool:
        text = message.lower()
        return any(n.lower() in text or n.lower().replace("_", "-") in text for n in self.names)


def positive(name: str, lo: float = 1e-3, hi: float = 1e3, top: float = math.inf, **kw: Any) -> Field:
    """A positive finite real (at most ``top``)."""
    return Field(name, st.floats(lo, hi) | st.integers(max(1, math.ceil(lo)), max(1, int(hi))),
                 lambda v: finite(v) and 0 < float(v) <= top, **kw)


def nonnegative(name: str, hi: float = 1e3, **kw: Any) -> Field:
    return Field(name, st.floats(0.0, hi) | st.just(0), lambda v: finite(v) and float(v) >= 0, **kw)


def unit(name: str, open_low: bool = False, open_high: bool = False, **kw: Any) -> Field:
    """A real in [0, 1] (ends open if asked)."""
    def ok(v: Any) -> bool:
        if not finite(v):
            return False
        x = float(v)
        return (x > 0 if open_low else x >= 0) and (x < 1 if open_high else x <= 1)
    lo, hi = (1e-6 if open_low else 0.0), (1 - 1e-6 if open_high else 1.0)
    return Field(name, st.floats(lo, hi), ok, **kw)


def real_any(name: str, lo: float = -10.0, hi: float = 10.0, **kw: Any) -> Field:
    return Field(name, st.floats(lo, hi), lambda v: finite(v) and lo <= float(v) <= hi, **kw)


def integer(name: str, minimum: int, hi: int, maximum: float = math.inf, strict: bool = False, **kw: Any) -> Field:
    """An integer >= ``minimum`` (<= ``maximum``); ``strict``: no whole floats."""
    test = is_strict_int if strict else is_int
    return Field(name, st.integers(minimum, hi), lambda v: test(v) and minimum <= v <= maximum, **kw)


def optional(f: Field) -> Field:
    return Field(f.name, st.none() | f.valid, lambda v: v is None or f.ok(v), f.names, f.cap, f.use_error, f.extra)


def boolean(name: str, **kw: Any) -> Field:
    return Field(name, st.booleans(), lambda v: isinstance(v, (bool, np.bool_)), **kw)


def choice(name: str, choices: Sequence[Any], valid: Sequence[Any] | None = None, **kw: Any) -> Field:
    """One of ``choices`` (strings); ``valid`` the ones drawn (default all)."""
    return Field(name, st.sampled_from(list(valid or choices)),
                 lambda v: isinstance(v, str) and v in choices, **kw)


def reals(name: str, length: int | None, lo: float = 0.1, hi: float = 10.0, positive_only: bool = True,
          **kw: Any) -> Field:
    """A tuple or list of finite reals (positive, or nonnegative), of ``length`` if given."""
    n = st.just(length) if length else st.integers(1, 5)

    def ok(v: Any) -> bool:
        if isinstance(v, (str, bytes, dict)) or not hasattr(v, "__len__") or np.ndim(v) != 1 or not len(v):
            return False
        if length is not None and len(v) != length:
            return False
        return all(finite(x) and (float(x) > 0 if positive_only else float(x) >= 0) for x in v)

    valid = n.flatmap(lambda k: st.lists(st.floats(lo, hi), min_size=k, max_size=k)).map(tuple)
    return Field(name, valid, ok, **kw)


def widths(name: str, hi: int = 16, **kw: Any) -> Field:
    """A non-empty sequence of layer widths >= 1."""
    def ok(v: Any) -> bool:
        return not isinstance(v, (str, bytes, dict)) and hasattr(v, "__len__") and np.ndim(v) == 1 and len(v) > 0 \
            and all(is_int(w) and w >= 1 for w in v)
    return Field(name, st.lists(st.integers(1, hi), min_size=1, max_size=3), ok, **kw)


def mapping(name: str, valid: Sequence[dict[str, Any]], **kw: Any) -> Field:
    """A dict of options; ``valid`` the ones drawn (a hostile dict is judged by the construction)."""
    return Field(name, st.sampled_from(list(valid)), lambda v: isinstance(v, dict), **kw)
