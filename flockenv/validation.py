"""Checks of settings values, each raising ``ValueError`` that names the field and says what it must be: the one
place the configs of :mod:`flockenv` and :mod:`policies` take their checks from."""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np


def real(name: str, value: Any, *, positive: bool = False, nonnegative: bool = False, finite: bool = True,
         low: float | None = None, high: float | None = None, open_low: bool = False,
         open_high: bool = False) -> float:
    """``value`` as a float; ``ValueError`` naming ``name`` unless it is a real number (not a bool, not a string)
    that is finite (unless ``finite=False``; NaN never passes), positive or nonnegative if asked, and within
    [``low``, ``high``] (open ends with ``open_low`` / ``open_high``)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number, got {value!r} ({type(value).__name__})")
    try:
        v = float(value)
    except OverflowError:  # an int beyond any float
        v = math.inf if value > 0 else -math.inf
    if math.isnan(v) or (finite and math.isinf(v)):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if positive and not v > 0:
        raise ValueError(f"{name} must be positive, got {value!r}")
    if nonnegative and not v >= 0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    if low is not None and not (v > low if open_low else v >= low):
        raise ValueError(f"{name} must be {'>' if open_low else '>='} {low}, got {value!r}")
    if high is not None and not (v < high if open_high else v <= high):
        raise ValueError(f"{name} must be {'<' if open_high else '<='} {high}, got {value!r}")
    return v


def check_real(name: str, value: object) -> float:
    """``value`` as a float; ``ValueError`` naming ``name`` unless it is a real number (not a bool); NaN and inf
    pass (the caller says what range it needs)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number, got {value!r} ({type(value).__name__})")
    return float(value)


def optional_real(name: str, value: Any, **bounds: Any) -> float | None:
    """None, or :func:`real` of ``value``."""
    return None if value is None else real(name, value, **bounds)


def integer(name: str, value: Any, minimum: int, maximum: int | None = None) -> int:
    """``value`` as an int >= ``minimum`` (and <= ``maximum`` if given); ``ValueError`` naming ``name`` for a
    fraction, a bool or a string (a whole float such as 5.0 passes and becomes 5: store the returned int)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or \
            not (isinstance(value, numbers.Integral) or (math.isfinite(value) and float(value).is_integer())):
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value!r}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be at most {maximum}, got {value!r}")
    return int(value)


def integers(name: str, value: Any, minimum: int, maximum: int | None = None) -> tuple[int, ...]:
    """``value`` as a non-empty tuple of ints (a tuple, list or 1-D array), each checked by :func:`integer`
    (``name[i]``)."""
    if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__len__") or not len(value) \
            or np.ndim(value) != 1:
        raise ValueError(f"{name} must be a sequence of integers >= {minimum}, got {value!r}")
    return tuple(integer(f"{name}[{i}]", v, minimum, maximum) for i, v in enumerate(value))


def mapping(name: str, value: Any) -> dict[str, Any]:
    """``value`` as a dict with string keys; ``ValueError`` naming ``name`` for anything else."""
    if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
        raise ValueError(f"{name} must be a dict of NAME: VALUE, got {value!r} ({type(value).__name__})")
    return dict(value)


def boolean(name: str, value: Any) -> bool:
    """``value`` if it is a bool (numpy's too); ``ValueError`` naming ``name`` for anything else (a string such as
    ``"no"`` is truthy)."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise ValueError(f"{name} must be True or False, got {value!r} ({type(value).__name__})")


def reals(name: str, value: Any, length: int, **bounds: Any) -> tuple[float, ...]:
    """``value`` as a tuple of ``length`` floats, each checked by :func:`real` (``name[i]``)."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != length:
        raise ValueError(f"{name} must be {length} real numbers, got {value!r}")
    return tuple(real(f"{name}[{i}]", v, **bounds) for i, v in enumerate(value))


def real_sequence(name: str, value: Any, **bounds: Any) -> tuple[float, ...]:
    """``value`` as a non-empty tuple of floats (a tuple, list or 1-D array), each checked by :func:`real`."""
    if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__len__") or not len(value) \
            or np.ndim(value) != 1:
        raise ValueError(f"{name} must be a sequence of real numbers, got {value!r}")
    return tuple(real(f"{name}[{i}]", v, **bounds) for i, v in enumerate(value))


def choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    """``value`` if it is one of ``choices``; ``ValueError`` naming ``name`` and the choices otherwise."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value
