"""Pseudo depth for the synthetic set: GT depth degraded like a monocular depth network's output.

The paper's Table V baseline (SC-DepthV3) adds a normal loss against the pseudo depth of a
pretrained monocular network (LeReS in the release, folder ``leres_depth/``). No such network
runs here, so :func:`pseudo_depth_from_gt` makes one from the synthetic GT with an explicit
error model of what those networks get wrong (they are affine-invariant in inverse depth, smooth,
and soft at object boundaries):

1. **Blurred depth edges.** Inverse depth is Gaussian-blurred (``edge_blur_px``, sigma in
   pixels), which spreads every depth discontinuity over a few pixels as a network's receptive
   field does.
2. **Smooth low-frequency distortion.** Inverse depth is multiplied by ``exp(g)``, where ``g``
   is a coarse random grid (``distortion_cells`` cells across the width, i.i.d. normal with std
   ``distortion``) upsampled bicubically: errors that vary over a fraction of the image and
   bend planes slightly (which is what a normal loss sees).
3. **Per-image scale and shift in inverse depth.** ``inv' = s * inv + b`` with ``log s ~
   U(log 0.5, log 2)`` and ``b = shift * median(inv) * U(-1, 1)`` (kept positive): the
   unknown affine ambiguity of affine-invariant networks.

The result is written as a 16-bit PNG per frame, ``<scene>/leres_depth/<stem>.png``, the layout
that ``FolderDataset(pseudo_depth="leres_depth")`` reads. Each PNG is normalised by its own
maximum (a per-image global scale, to which surface normals are invariant).
"""
from __future__ import annotations

import json
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

FOLDER = "leres_depth"
_META = "pseudo_depth.json"


@dataclass(frozen=True)
class PseudoDepthModel:
    """Parameters of the error model (see the module docstring)."""

    edge_blur_px: float = 1.5
    distortion: float = 0.1
    distortion_cells: int = 4
    scale_range: tuple[float, float] = (0.5, 2.0)
    shift: float = 0.2
    max_depth: float = 100.0  # GT beyond this (the 150 m sky) is clamped first

    def __post_init__(self) -> None:
        if self.edge_blur_px < 0 or self.distortion < 0 or self.shift < 0 or self.shift >= 1:
            raise ValueError(f"PseudoDepthModel: invalid parameters {self}")
        if self.distortion_cells < 1 or not (0 < self.scale_range[0] <= self.scale_range[1]):
            raise ValueError(f"PseudoDepthModel: invalid parameters {self}")


def pseudo_depth_from_gt(depth: np.ndarray, rng: np.random.Generator,
                         model: PseudoDepthModel = PseudoDepthModel()) -> np.ndarray:
    """(H,W) GT depth in metres -> (H,W) float32 pseudo depth (arbitrary scale, positive)."""
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2 or not np.isfinite(depth).all() or (depth <= 0).any():
        raise ValueError(f"pseudo_depth_from_gt: need a finite positive (H,W) depth map, got shape {depth.shape}")
    H, W = depth.shape
    inv = 1.0 / np.minimum(depth, model.max_depth)
    if model.edge_blur_px > 0:
        inv = cv2.GaussianBlur(inv, (0, 0), sigmaX=model.edge_blur_px, borderType=cv2.BORDER_REFLECT)
    if model.distortion > 0:
        cw = model.distortion_cells
        ch = max(1, round(cw * H / W))
        grid = rng.normal(0.0, model.distortion, size=(ch + 1, cw + 1))
        inv = inv * np.exp(cv2.resize(grid, (W, H), interpolation=cv2.INTER_CUBIC))
    lo, hi = np.log(model.scale_range[0]), np.log(model.scale_range[1])
    s = float(np.exp(rng.uniform(lo, hi)))
    b = model.shift * float(np.median(inv)) * float(rng.uniform(-1.0, 1.0))
    inv = np.maximum(s * inv + b, 1e-3 * s * inv.min())
    return (1.0 / inv).astype(np.float32)


def _to_png16(pseudo: np.ndarray) -> np.ndarray:
    return np.clip(np.round(pseudo / pseudo.max() * 65535.0), 1, 65535).astype(np.uint16)


def write_pseudo_depth(root: str | Path, seed: int = 0, model: PseudoDepthModel = PseudoDepthModel(),
                       folder: str = FOLDER) -> int:
    """Write ``<scene>/<folder>/<stem>.png`` for every ``<scene>/depth/<stem>.npy`` under
    ``root/training``. Idempotent: a scene whose ``<folder>/pseudo_depth.json`` records the same
    seed and model is skipped. Returns the number of frames written."""
    root = Path(root)
    scenes = sorted(p for p in (root / "training").iterdir() if (p / "depth").is_dir()) if (root / "training").is_dir() else []
    if not scenes:
        raise FileNotFoundError(f"write_pseudo_depth: no <scene>/depth/ folders under {root / 'training'}")
    params = {"seed": seed, "model": asdict(model)}
    written = 0
    for scene in scenes:
        out = scene / folder
        meta = out / _META
        if meta.exists() and json.loads(meta.read_text()) == json.loads(json.dumps(params)):
            continue
        out.mkdir(exist_ok=True)
        rng = np.random.default_rng([seed, zlib.crc32(scene.name.encode())])
        for f in sorted((scene / "depth").glob("*.npy")):
            pseudo = pseudo_depth_from_gt(np.load(f), rng, model)
            if not cv2.imwrite(str(out / f"{f.stem}.png"), _to_png16(pseudo)):
                raise OSError(f"could not write {out / (f.stem + '.png')}")
            written += 1
        meta.write_text(json.dumps(params))  # last: marks the scene complete
    return written


def affine_fit_residual(pseudo: np.ndarray, depth: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Median relative depth error left after the best least-squares affine map of the pseudo
    inverse depth onto the GT inverse depth (what an affine-invariant evaluation would see)."""
    m = np.ones_like(depth, dtype=bool) if mask is None else mask
    x, y = 1.0 / pseudo[m].astype(np.float64), 1.0 / depth[m].astype(np.float64)
    A = np.stack([x, np.ones_like(x)], 1)
    s, b = np.linalg.lstsq(A, y, rcond=None)[0]
    fitted = 1.0 / np.maximum(s * x + b, 1e-9)
    return float(np.median(np.abs(fitted - depth[m]) / depth[m]))
