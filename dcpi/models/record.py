"""What a network was built with, so that a checkpoint can rebuild it.

Every network of :mod:`dcpi.models` (each ``DepthNet``, ``PoseNet`` and ``FlowNet``, and their
subclasses elsewhere) derives from :class:`RecordsInit`, which keeps the arguments of the call that
built it. :func:`network_config` returns them in the form of a LightningCLI config,
``{"class_path": "dcpi.models.resnet.ResNet18DepthNet", "init_args": {...every argument of the
constructor, defaults included}}``. ``DCPIDepth`` stores that for its three networks in its
hyper-parameters, so a model built in Python (``DCPIDepth(depth_net=ResNet18DepthNet(), ...)``)
saves a checkpoint that ``DCPIDepth.load_from_checkpoint`` and ``dcpi test --ckpt_path`` rebuild
exactly as the CLI's own runs are rebuilt.

The arguments are recorded by ``__new__`` (Python passes it the constructor's arguments), not by
wrapping ``__init__``: the constructors' signatures, which LightningCLI reads, stay as written. Only
the outermost call is recorded (``ResNet18DepthNet()`` calls ``ResNetDepthNet.__init__`` with
``num_layers=18``; its record is the call ``ResNet18DepthNet()``). A network whose arguments are not
plain data (numbers, strings, None, lists and dicts of those, paths, or recorded networks) has no
config: :func:`network_config` raises :class:`NotRecordable` naming the class and the argument.
"""
from __future__ import annotations

import inspect
from enum import Enum
from pathlib import PurePath
from typing import Any

from torch import nn

__all__ = ["NotRecordable", "RecordsInit", "network_config"]


class NotRecordable(TypeError):
    """A network whose constructor arguments cannot be written as a config."""


class RecordsInit(nn.Module):
    """An ``nn.Module`` that remembers the arguments it was constructed with (see the module
    docstring); :func:`network_config` turns them into ``class_path`` / ``init_args``."""

    def __new__(cls, *args: Any, **kwargs: Any) -> RecordsInit:
        obj = super().__new__(cls)
        # copy.deepcopy and pickle call cls.__new__(cls) and then restore __dict__, record included
        obj.__dict__["_init_call"] = (args, dict(kwargs))
        return obj


def _plain(value: Any, where: str) -> Any:
    """``value`` as YAML/JSON data (what a checkpoint stores and jsonargparse parses back)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, Enum):
        return _plain(value.value, where)
    if isinstance(value, PurePath):
        return str(value)
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {k: _plain(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, RecordsInit):
        return network_config(value)
    raise NotRecordable(f"{where} is a {type(value).__name__}, which a config cannot hold")


def network_config(net: nn.Module) -> dict[str, Any]:
    """``{"class_path": ..., "init_args": {...}}`` of the call that built ``net`` (every argument of
    its constructor, defaults included). :class:`NotRecordable` when ``net`` does not derive from
    :class:`RecordsInit`, its class cannot be imported by name, or an argument is not plain data."""
    cls = type(net)
    name = f"{cls.__module__}.{cls.__qualname__}"
    call = net.__dict__.get("_init_call")
    if call is None:
        raise NotRecordable(f"{name} does not record its constructor arguments (derive it from "
                            "dcpi.models.record.RecordsInit, as every network of dcpi.models does)")
    if "<locals>" in cls.__qualname__:
        raise NotRecordable(f"{name} is defined inside a function: a config cannot name it")
    args, kwargs = call
    params = inspect.signature(cls.__init__).parameters
    if any(p.kind is p.VAR_POSITIONAL for p in params.values()):
        raise NotRecordable(f"{name}.__init__ takes *args, which a config cannot name")
    bound = inspect.signature(cls.__init__).bind(net, *args, **kwargs)
    bound.apply_defaults()
    init_args: dict[str, Any] = {}
    for key, value in list(bound.arguments.items())[1:]:  # without self
        if params[key].kind is params[key].VAR_KEYWORD:
            init_args.update({k: _plain(v, f"{name}({k}=...)") for k, v in value.items()})
        else:
            init_args[key] = _plain(value, f"{name}({key}=...)")
    return {"class_path": name, "init_args": init_args}
