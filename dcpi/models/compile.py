"""Opt-in ``torch.compile`` of the networks.

``compile_networks(model)`` compiles the DepthNet and the PoseNet of a ``DCPIDepth`` (or any
modules given) *in place* with ``nn.Module.compile``: the modules stay the same objects with the
same ``state_dict`` keys, so checkpoints, ``weights_path`` loading, ``export`` and the
optimizer's parameter groups are unaffected, and nothing outside those modules changes. The
FlowNet is left alone by default (OpenCV DIS is not a torch graph; RAFT compiles, ask for it with
``names``). ``DCPIDepth(compile=True)`` calls it when ``fit`` sets the module up.

``DCPIDepth(compile=True, cpu_channels_last=True)`` converts the networks to channels_last before
it compiles them (compile specialises on the strides); ``cpu_precision="bf16-mixed"``'s autocast is
entered around the compiled calls, which trace it (:mod:`dcpi.precision`).

The first step after compiling is slow (tens of seconds on a CPU, per input shape and for
train/eval); a C++ compiler must be installed for the CPU backend (inductor).
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping

from torch import nn

DEFAULT_NAMES = ("depth_net", "pose_net")


def compile_networks(model: nn.Module | Mapping[str, nn.Module] | Iterable[nn.Module],
                     names: Iterable[str] = DEFAULT_NAMES, mode: str | None = None,
                     dynamic: bool | None = False, backend: str = "inductor", **kwargs) -> list[nn.Module]:
    """Compile networks in place (``nn.Module.compile``) and return the compiled modules.

    Args:
        model: a module holding the networks as attributes (``DCPIDepth``: ``depth_net``,
            ``pose_net``), a ``{name: module}`` mapping, or modules (each compiled itself). A
            module without any of ``names`` as attribute is compiled itself.
        names: the attributes to compile (default: DepthNet and PoseNet).
        mode, dynamic, backend, kwargs: passed to ``torch.compile`` (``mode="max-autotune"``,
            ``"reduce-overhead"``; ``dynamic=False`` specialises on the input shape, which is fixed
            in training).
    """
    if isinstance(model, Mapping):
        nets = [m for m in model.values() if m is not None]
    elif isinstance(model, nn.Module):
        found = [getattr(model, n, None) for n in names]
        nets = [m for m in found if isinstance(m, nn.Module)] if any(isinstance(m, nn.Module) for m in found) else [model]
    else:
        nets = [m for m in model if m is not None]
    for net in nets:
        net.compile(mode=mode, dynamic=dynamic, backend=backend, **kwargs)
    return nets
