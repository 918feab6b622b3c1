"""Evaluation protocols: depth caps, crops, scaling, reported metrics, per test set.

An :class:`EvalProtocol` fully describes how a prediction is scored against GT; the registry
(:func:`get_protocol`) holds the defaults of the DCPI-Depth paper's test sets.

Pipeline applied per image (see :func:`dcpi.eval.evaluate.evaluate_sample`):

1. If ``pred_covers_crop`` (Make3D): crop the GT (and masks) first; the prediction covers only
   the crop.
2. Resize the prediction to the GT resolution with ``cv2.resize`` (``resize_interp``, default
   bilinear) **in disparity space** (``resize_space="disp"``, Monodepth2's way: resize disparity,
   then invert). Depth inputs are inverted to disparity, resized and inverted back, so a depth
   array and its reciprocal score identically.
3. Valid mask = ``min_depth < gt < max_depth`` and ``eval_mask`` (if given) and the crop
   (``garg``: the Garg/Eigen crop, Monodepth2 coordinates).
4. ``pred_cap`` (if set): clamp the *unscaled* prediction from above (DCPI caps DIML at 10 m).
5. Scaling: ``median`` (per image, ratio = median(gt) / median(pred) on the valid pixels),
   ``fixed`` (multiply by ``fixed_scale``) or ``none`` (metric depth).
6. Clamp the scaled prediction to ``[min_depth, max_depth]`` (Monodepth2; ``clamp_pred``).
7. Metrics per image (``dcpi.eval.metrics``), averaged over images.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from dcpi.data.crops import garg_crop_box, make3d_crop_box

from .metrics import METRIC_NAMES

DEFAULT_METRICS: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
#: Make3D columns as printed in Monodepth2 / Lite-Mono / DCPI Table VII (the 4th column, labelled
#: "log10" or "RMSE log" there, is the RMS of log10 differences; see dcpi.eval.metrics).
MAKE3D_METRICS: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log10")

CROPS = (None, "garg", "make3d_center")
SCALINGS = ("median", "none", "fixed")

#: Make3D test images are 1704 (W) x 2272 (H); the laser GT grid (55 x 305) spans the full image.
MAKE3D_IMAGE_HW = (2272, 1704)


@dataclass(frozen=True)
class EvalProtocol:
    """How predictions are scored on one test set.

    Attributes:
        name: registry key.
        min_depth, max_depth: GT validity range (open interval) and clamp range of scaled preds.
        crop: ``None``, ``"garg"`` or ``"make3d_center"``.
        pred_cap: optional upper cap on the unscaled prediction (DIML: 10 m).
        scaling: ``"median"`` | ``"none"`` | ``"fixed"``.
        fixed_scale: factor for ``scaling == "fixed"`` (e.g. 5.4 for stereo-trained Monodepth2).
        metrics: metric keys reported (in column order).
        gt_resolution: (H, W) of point-list GT (nuScenes, Waymo) used to rasterise it.
        clamp_pred: clamp scaled predictions to [min_depth, max_depth] (Monodepth2 does).
        resize_space: ``"disp"`` (Monodepth2) or ``"depth"``: quantity interpolated when resizing.
        resize_interp: ``"bilinear"`` or ``"nearest"``.
        pred_covers_crop: the network input is the crop (Make3D), so the GT is cropped before
            the prediction is resized onto it.
        crop_image_hw: (H, W) of the physical image the GT grid spans (Make3D: 2272 x 1704); used
            by the 2:1 centre crop when GT pixels are not square. ``None`` = square GT pixels.
        pred_aspect_tol: scoring saved predictions (``dcpi.eval.score``): the largest relative
            difference between the aspect ratios (W/H) of a prediction and of its GT (DDAD's
            640x384 input for 1936x1216 GT is 4.7%); ``None``: only a transposed prediction is
            an error (zero-shot sets fed at another dataset's input size: Make3D, DIML).
        description: free text for reports.
    """

    name: str
    min_depth: float = 1e-3
    max_depth: float = 80.0
    crop: str | None = None
    pred_cap: float | None = None
    scaling: str = "median"
    fixed_scale: float = 1.0
    metrics: tuple[str, ...] = DEFAULT_METRICS
    gt_resolution: tuple[int, int] | None = None
    clamp_pred: bool = True
    resize_space: str = "disp"
    resize_interp: str = "bilinear"
    pred_covers_crop: bool = False
    crop_image_hw: tuple[int, int] | None = None
    pred_aspect_tol: float | None = 0.15
    description: str = ""

    def __post_init__(self) -> None:
        if self.crop not in CROPS:
            raise ValueError(f"EvalProtocol.crop must be one of {CROPS}, got {self.crop!r}")
        if self.scaling not in SCALINGS:
            raise ValueError(f"EvalProtocol.scaling must be one of {SCALINGS}, got {self.scaling!r}")
        if not (0 <= self.min_depth < self.max_depth):
            raise ValueError(f"need 0 <= min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        if self.resize_space not in ("disp", "depth"):
            raise ValueError(f"resize_space must be 'disp' or 'depth', got {self.resize_space!r}")
        if self.resize_interp not in ("bilinear", "nearest"):
            raise ValueError(f"resize_interp must be 'bilinear' or 'nearest', got {self.resize_interp!r}")
        if self.scaling == "fixed" and not self.fixed_scale > 0:
            raise ValueError(f"fixed_scale must be > 0, got {self.fixed_scale}")
        if self.pred_aspect_tol is not None and not self.pred_aspect_tol >= 0:
            raise ValueError(f"pred_aspect_tol must be >= 0 or None, got {self.pred_aspect_tol}")
        if self.pred_cap is not None and not self.pred_cap > 0:
            raise ValueError(f"pred_cap must be > 0, got {self.pred_cap}")
        metrics = tuple(self.metrics)
        unknown = [m for m in metrics if m not in METRIC_NAMES]
        if unknown or not metrics:
            raise ValueError(f"unknown metrics {unknown}; known: {METRIC_NAMES}")
        object.__setattr__(self, "metrics", metrics)
        for key in ("gt_resolution", "crop_image_hw"):
            val = getattr(self, key)
            if val is not None:
                val = tuple(int(v) for v in val)
                if len(val) != 2 or min(val) <= 0:
                    raise ValueError(f"{key} must be (H, W) with positive entries, got {val}")
                object.__setattr__(self, key, val)

    def replace(self, **changes: Any) -> EvalProtocol:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["metrics"] = list(self.metrics)
        for key in ("gt_resolution", "crop_image_hw"):
            if d[key] is not None:
                d[key] = list(d[key])
        return d


# --------------------------------------------------------------------------------------------
# Crops
# --------------------------------------------------------------------------------------------
def crop_box(protocol: EvalProtocol, height: int, width: int) -> tuple[int, int, int, int] | None:
    """The protocol's crop on a ``height x width`` GT map, or ``None`` for no crop."""
    if protocol.crop is None:
        return None
    if protocol.crop == "garg":
        return garg_crop_box(height, width)
    return make3d_crop_box(height, width, protocol.crop_image_hw)


def crop_mask(protocol: EvalProtocol, height: int, width: int) -> np.ndarray:
    """Boolean (height, width) mask of the protocol's crop (all True without a crop)."""
    mask = np.zeros((height, width), dtype=bool)
    box = crop_box(protocol, height, width)
    if box is None:
        mask[:] = True
    else:
        t, b, l, r = box
        mask[t:b, l:r] = True
    return mask


# --------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------
_REGISTRY: dict[str, EvalProtocol] = {}


def register_protocol(protocol: EvalProtocol, overwrite: bool = False) -> EvalProtocol:
    if protocol.name in _REGISTRY and not overwrite:
        raise KeyError(f"protocol {protocol.name!r} is already registered")
    _REGISTRY[protocol.name] = protocol
    return protocol


def list_protocols() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))


def get_protocol(name: str | EvalProtocol, **overrides: Any) -> EvalProtocol:
    """Registered protocol by name (an :class:`EvalProtocol` passes through), with overrides.

    >>> get_protocol("kitti_eigen", scaling="none").scaling
    'none'
    """
    if isinstance(name, EvalProtocol):
        proto = name
    else:
        try:
            proto = _REGISTRY[name]
        except KeyError:
            raise KeyError(f"unknown evaluation protocol {name!r}; known: {', '.join(list_protocols())}") from None
    return proto.replace(**overrides) if overrides else proto


register_protocol(EvalProtocol(
    name="kitti_eigen", min_depth=1e-3, max_depth=80.0, crop="garg",
    description="KITTI Eigen test split (697 images, raw LiDAR GT); Garg crop; depth in (1e-3, 80)",
))
register_protocol(EvalProtocol(
    name="kitti_eigen_benchmark", min_depth=1e-3, max_depth=80.0, crop="garg",
    description="KITTI Eigen split with improved (benchmark) GT (652 images); Garg crop; (1e-3, 80)",
))
register_protocol(EvalProtocol(
    name="ddad", min_depth=1e-3, max_depth=200.0,
    description="DDAD validation (sparse LiDAR GT); depth in (1e-3, 200)",
))
register_protocol(EvalProtocol(
    name="nuscenes", min_depth=1e-3, max_depth=75.0, gt_resolution=(900, 1600),
    description="nuScenes (point-list LiDAR GT at 1600x900); depth in (1e-3, 75)",
))
register_protocol(EvalProtocol(
    name="waymo", min_depth=1e-3, max_depth=75.0, gt_resolution=(1280, 1920),
    description="Waymo (point-list LiDAR GT at 1920x1280); depth in (1e-3, 75)",
))
register_protocol(EvalProtocol(
    name="make3d", min_depth=1e-3, max_depth=70.0, crop="make3d_center", metrics=MAKE3D_METRICS,
    pred_covers_crop=True, crop_image_hw=MAKE3D_IMAGE_HW, pred_aspect_tol=None,
    description="Make3D Test134 (zero-shot); 2:1 centre crop of image and GT; GT < 70 m",
))
register_protocol(EvalProtocol(
    name="diml", min_depth=1e-3, max_depth=10.0, pred_cap=10.0, pred_aspect_tol=None,
    description="DIML indoor; unscaled predictions capped at 10 m; depth in (1e-3, 10)",
))
register_protocol(EvalProtocol(
    name="synthetic", min_depth=1e-3, max_depth=80.0,
    description="synthetic test set; sky (150 m) left out via eval_mask; depth in (1e-3, 80)",
))
