"""Type checks of the configuration dataclasses (``LossConfig``, ``OptimConfig``, ``CPGSchedule``).

LightningCLI type-checks what a YAML file gives, but a dataclass built from Python, or from a
``key=value`` string parsed by PyYAML, is not: YAML 1.1 reads ``1e-4`` (no dot) as the *string*
``'1e-4'``, which would only fail deep inside the first training step (``'1e-4' / 2``). This
check turns that into an error at construction that names the field.
"""
from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping


def _alternatives(tp) -> tuple:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return typing.get_args(tp)
    return (tp,)


def check_field_types(obj) -> None:
    """Raise ``ValueError`` naming the field when a ``bool``, ``int`` or ``float`` field of the
    dataclass ``obj`` holds a value of another type (an ``int`` is a valid ``float``; a ``bool`` is
    not a number here; ``None`` only where the annotation admits it), or a ``Literal[...]`` field a
    value it does not list. Other fields are left alone."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        alts = _alternatives(hints[f.name])
        value = getattr(obj, f.name)
        if value is None and type(None) in alts:
            continue
        literals = [v for a in alts if typing.get_origin(a) is typing.Literal for v in typing.get_args(a)]
        if literals:
            if value not in literals:
                raise ValueError(f"{type(obj).__name__}.{f.name}: expected one of {literals}, got {value!r}")
            continue
        if bool in alts:
            ok = isinstance(value, bool)
        elif float in alts:
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        elif int in alts:
            ok = isinstance(value, int) and not isinstance(value, bool)
        else:
            continue
        if not ok:
            want = " or ".join("None" if a is type(None) else a.__name__ for a in alts)
            raise ValueError(f"{type(obj).__name__}.{f.name}: expected {want}, got {value!r} "
                             f"({type(value).__name__})")


#: A field's allowed range: ``(low, high, low_inclusive, high_inclusive)``; ``None`` = unbounded.
Range = tuple[float | None, float | None, bool, bool]

#: weights and ``>= 0`` quantities; thresholds and strictly positive quantities; fractions in [0, 1]
NON_NEGATIVE: Range = (0.0, None, True, False)
POSITIVE: Range = (0.0, None, False, False)
UNIT: Range = (0.0, 1.0, True, True)


def check_ranges(obj, ranges: dict[str, Range]) -> None:
    """Raise ``ValueError`` naming the field when a numeric field of ``obj`` lies outside its range
    (``None`` values and NaN are checked too: NaN is outside every range; ``None`` is skipped where
    the field admits it, which :func:`check_field_types` has already checked)."""
    name = type(obj).__name__
    for field, (low, high, low_in, high_in) in ranges.items():
        value = getattr(obj, field)
        if value is None:
            continue
        v = float(value)
        ok = v == v  # NaN fails
        if ok and low is not None:
            ok = v >= low if low_in else v > low
        if ok and high is not None:
            ok = v <= high if high_in else v < high
        if not ok:
            lo = "-inf" if low is None else f"{low:g}"
            hi = "inf" if high is None else f"{high:g}"
            interval = f"{'[' if low_in else '('}{lo}, {hi}{']' if high_in else ')'}"
            raise ValueError(f"{name}.{field} must be in {interval}, got {value!r}")


_C = typing.TypeVar("_C")


def config_copy(cls: type[_C], value: typing.Any) -> _C:
    """A private copy of the config dataclass ``cls``, given as an instance or a mapping of its
    fields (what a checkpoint's hyper-parameters hold); anything else is a TypeError."""
    if isinstance(value, Mapping):
        return cls(**value)
    if not isinstance(value, cls):
        raise TypeError(f"expected a {cls.__name__} (or a dict of its fields), got {type(value).__name__}")
    return cls(**dataclasses.asdict(value))
