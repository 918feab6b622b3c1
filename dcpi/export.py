"""Export of trained networks: ONNX (the DepthNet's scale-0 disparity) or plain state dicts.

``export_onnx`` needs the optional ``onnx`` package; :func:`require` checks it first and
raises :class:`MissingDependency` with the exact ``pip install`` line. ``export_state_dicts``
writes each network's ``state_dict()`` to its own ``.pt`` file, which the networks load back
through their ``weights_path`` argument.
"""
from __future__ import annotations

import importlib.util
import warnings
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor, nn

#: optional packages: import name -> (pip requirement, what needs it)
OPTIONAL = {
    "onnx": ("onnx>=1.15", "ONNX export (cli.py export --format onnx)"),
    "onnxruntime": ("onnxruntime>=1.17", "running ONNX models (predict --backend onnx, benchmarks/speed.py)"),
}


class MissingDependency(ImportError):
    """An optional package is not installed; the message holds the pip command."""


def require(module: str) -> None:
    """Raise :class:`MissingDependency` (one line, with the pip command) if ``module`` is absent."""
    if importlib.util.find_spec(module) is not None:
        return
    req, purpose = OPTIONAL.get(module, (module, module))
    raise MissingDependency(f"{purpose} needs the optional package {module!r}, which is not installed: "
                            f"pip install \"{req}\"  (or pip install -e \".[dev]\")")


class Scale0Disparity(nn.Module):
    """Wraps a DepthNet so that it returns only the (B,1,H,W) scale-0 sigmoid disparity."""

    def __init__(self, depth_net: nn.Module) -> None:
        super().__init__()
        self.depth_net = depth_net

    def forward(self, image: Tensor) -> Tensor:
        return self.depth_net(image)[0]


def export_onnx(depth_net: nn.Module, path: str | Path, height: int, width: int, batch_size: int = 1,
                dynamic_batch: bool = False, opset: int = 17) -> Path:
    """Write ``depth_net``'s scale-0 disparity to ONNX (input ``image`` (B,3,H,W) in [0,1],
    output ``disparity`` (B,1,H,W)). ``dynamic_batch`` makes B symbolic."""
    require("onnx")
    if height % 32 or width % 32:
        raise ValueError(f"export size must be divisible by 32, got height={height}, width={width}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = Scale0Disparity(depth_net).eval()
    dummy = torch.rand(batch_size, 3, height, width)
    kwargs = {}
    if dynamic_batch:
        kwargs["dynamic_axes"] = {"image": {0: "batch"}, "disparity": {0: "batch"}}
    with torch.no_grad(), warnings.catch_warnings():
        # the tracer's notes on Python-side shape arithmetic, constant folding and the legacy
        # exporter are about torch.onnx internals, not about this model (the parity test checks it)
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message=r".*legacy TorchScript-based ONNX export.*")
        warnings.filterwarnings("ignore", message=r".*[Cc]onstant[ -][Ff]olding.*")
        warnings.filterwarnings("ignore", message=r"The feature will be removed", category=DeprecationWarning)
        torch.onnx.export(model, (dummy,), str(path), input_names=["image"], output_names=["disparity"],
                          opset_version=opset, dynamo=False, **kwargs)
    return path


def export_state_dicts(networks: Mapping[str, nn.Module | None], out_dir: str | Path) -> dict[str, Path]:
    """Write ``<out_dir>/<name>.pt`` (a plain ``state_dict()``, CPU tensors) for every network
    that has parameters or buffers; returns ``{name: path}``. Each file loads back through the
    network's ``weights_path``."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"export output {out} is a file; --format pt writes one .pt per network into a folder")
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, net in networks.items():
        if net is None:
            continue
        state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
        if not state:
            continue
        paths[name] = out / f"{name}.pt"
        torch.save(state, paths[name])
    return paths
