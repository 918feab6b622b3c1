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


def _alternatives(tp) -> tuple:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return typing.get_args(tp)
    return (tp,)


def check_field_types(obj) -> None:
    """Raise ``ValueError`` naming the field when a ``bool``, ``int`` or ``float`` field of the
    dataclass ``obj`` holds a value of another type (an ``int`` is a valid ``float``; a ``bool`` is
    not a number here; ``None`` only where the annotation admits it). Other fields are left alone."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        alts = _alternatives(hints[f.name])
        value = getattr(obj, f.name)
        if value is None and type(None) in alts:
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
