"""Diagnostics you can look at: for N fixed validation samples, at every validation and every K
training steps, the pictures of what each loss sees (issue #16).

Per sample (``diagnostic_panels``):

* ``target`` and ``warped_source`` (frame +1 warped into the target view by the rigid flow of the
  predicted depth and pose, eq. 1);
* ``disparity`` (of the DepthNet) and ``disparity_geo`` (of D^G, triangulated from the FlowNet's
  flow, eqs. 3-6) on **one** colour scale, so that where they disagree is visible;
* ``error_photometric`` (eq. 2 between the target and the warped frame +1),
  ``error_cgdc`` (eq. 7), ``error_dpc`` (eq. 15) and ``error_bsca`` (eq. 16), each on its own
  scale [0, 95th percentile], black where the loss's mask excludes the pixel;
* ``flow_optical`` (F^O) and ``flow_rigid`` (F^R) through ``torchvision.utils.flow_to_image``
  with one normalisation for both;
* ``mask_<name>`` for every valid mask the objective returns (automask, triangulation, cgdc,
  dpc, bsca, normal).

Nothing is recomputed here: every map is the one ``dcpi_objective`` computed its losses from
(``DCPIDepth.compute_losses(..., return_maps=True)``). The CPG maps are computed with the
CPG stream and DPC on, whatever the schedule says, so that the prior can be inspected during the
warm-up too. One colour map serves the whole package:
:func:`dcpi.eval.report.colorize` (magma).

:class:`Diagnostics` logs them to the Lightning logger: TensorBoard images (``diag/<i>/<panel>``),
or PNG files under ``<log_dir>/diagnostics/step<step>/`` for a logger that takes no images
(CSV). Nothing is written under ``fast_dev_run`` or without a logger.

:func:`write_curve` writes a learning curve as CSV and as a PNG plot (the staged protocol's depth
curves, the flow job's EPE curve).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import lightning as L
import numpy as np
import torch
from torch import Tensor

from dcpi.eval.report import colorize

__all__ = ["colorize", "colorize_rgb", "diagnostic_panels", "Diagnostics", "ABS_REL_SERIES", "write_curve"]


def colorize_rgb(values: np.ndarray, valid: np.ndarray | None, vmin: float, vmax: float) -> np.ndarray:
    """:func:`dcpi.eval.report.colorize` as RGB (H,W,3) uint8 (loggers take RGB)."""
    return np.ascontiguousarray(colorize(values, valid, vmin, vmax)[..., ::-1])


def _np(x: Tensor) -> np.ndarray:
    return x.detach().float().cpu().numpy()


def _image(x: Tensor) -> np.ndarray:
    """(3,H,W) in [0,1] -> (H,W,3) uint8."""
    return (np.clip(_np(x).transpose(1, 2, 0), 0, 1) * 255).round().astype(np.uint8)


def _mask(m: Tensor) -> np.ndarray:
    g = (_np(m.reshape(m.shape[-2:])) > 0.5).astype(np.uint8) * 255
    return np.repeat(g[..., None], 3, axis=2)


def _error(err: Tensor, valid: Tensor | None) -> np.ndarray:
    e = _np(err.reshape(err.shape[-2:]))
    v = None if valid is None else _np(valid.reshape(valid.shape[-2:])) > 0.5
    sel = e[v] if v is not None and v.any() else e.reshape(-1)
    hi = float(np.percentile(sel, 95)) if sel.size else 1.0
    return colorize_rgb(e, v, 0.0, hi if hi > 0 else 1.0)


@torch.no_grad()
def diagnostic_panels(model, batch: dict[str, Any]) -> list[dict[str, np.ndarray]]:
    """The panels (name -> RGB uint8 (H,W,3)) of every sample of ``batch`` (a training/validation
    batch, docs/batch.md) under ``model`` (a :class:`dcpi.module.DCPIDepth`), in eval mode.

    Every map is the objective's own (``dcpi_objective``'s maps, asked for with ``return_maps``): the
    warped frame, the rigid flow and the error maps are those the losses were computed from."""
    from torchvision.utils import flow_to_image

    was_training = model.training
    model.eval()
    try:
        out = model.compute_losses(batch, cpg_on=True, dpc_on=True, return_maps=True)
    finally:
        model.train(was_training)
    ids = model.frame_ids
    fid = 1 if 1 in ids else next(f for f in ids if f != 0)  # the source frame shown (the CPG pair's)
    target = batch["frames"][:, ids.index(0)].float()
    maps, masks = out["maps"], out["masks"]
    depth, warped = maps["depth"].float(), maps["pcg_warped"][fid]
    flow_rigid = maps.get("flow_rigid", maps["pcg_flow_rigid"][fid])  # BSCA's F^R; the PCG's when BSCA is off
    disp = 1.0 / depth.clamp_min(1e-6)
    panels = []
    for b in range(target.shape[0]):
        d = _np(disp[b, 0])
        lo, hi = float(d.min()), float(np.percentile(d, 95))
        hi = hi if hi > lo else lo + 1e-6
        p = {"target": _image(target[b]), "warped_source": _image(warped[b]),
             "disparity": colorize_rgb(d, None, lo, hi)}
        if "depth_geo" in maps:
            tri = _np(masks["triangulation"][b, 0]) > 0.5
            p["disparity_geo"] = colorize_rgb(1.0 / np.maximum(_np(maps["depth_geo"][b, 0]), 1e-6), tri, lo, hi)
        p["error_photometric"] = _error(maps["pcg_error"][fid][b], None)
        for name in ("cgdc", "dpc", "bsca"):
            if f"error_{name}" in maps:
                p[f"error_{name}"] = _error(maps[f"error_{name}"][b], masks[name][b])
        if "flow_opt" in maps:
            imgs = flow_to_image(torch.stack([maps["flow_opt"][b], flow_rigid[b]]).float().cpu())  # one normalisation
            p["flow_optical"], p["flow_rigid"] = (i.permute(1, 2, 0).numpy() for i in imgs)
        for name, m in masks.items():
            p[f"mask_{name}"] = _mask(m[b])
        panels.append(p)
    return panels


class Diagnostics(L.Callback):
    """Logs :func:`diagnostic_panels` of ``num_samples`` fixed validation samples (evenly spaced
    over the validation set; the training set when there is none) at the end of every validation
    and every ``every_n_steps`` training steps (0: at validation only). Rank 0 only.

    Args:
        num_samples: N, the fixed samples (0 disables the callback).
        every_n_steps: K, the training-step interval (0: validation only).
    """

    def __init__(self, num_samples: int = 4, every_n_steps: int = 500) -> None:
        super().__init__()
        self.num_samples, self.every_n_steps = int(num_samples), int(every_n_steps)
        self._batch: dict[str, Any] | None = None
        self.written: list[str] = []  # what was logged (tags or PNG paths), for tests

    # ------------------------------------------------------------------ samples
    def _samples(self, trainer, pl_module) -> dict[str, Any] | None:
        if self._batch is not None:
            return self._batch
        dm = trainer.datamodule
        ds = getattr(dm, "val_set", None) or getattr(dm, "train_set", None)
        if ds is None or len(ds) == 0:
            return None
        n = min(self.num_samples, len(ds))
        idx = sorted({int(round(i)) for i in np.linspace(0, len(ds) - 1, n)})
        batch = torch.utils.data.default_collate([ds[i] for i in idx])
        self._batch = {k: v.to(pl_module.device) if torch.is_tensor(v) else v for k, v in batch.items()}
        return self._batch

    def _active(self, trainer) -> bool:
        return (self.num_samples > 0 and trainer.is_global_zero and not trainer.fast_dev_run
                and trainer.logger is not None and not trainer.sanity_checking)

    # ------------------------------------------------------------------ hooks
    def on_validation_end(self, trainer, pl_module) -> None:
        if self._active(trainer) and trainer.state.fn == "fit":
            self.log_panels(trainer, pl_module, "val")

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        k = self.every_n_steps
        if k and self._active(trainer) and trainer.global_step % k == 0:
            self.log_panels(trainer, pl_module, "train")

    def log_panels(self, trainer, pl_module, stage: str) -> None:
        batch = self._samples(trainer, pl_module)
        if batch is None:
            return
        panels = diagnostic_panels(pl_module, batch)
        step = trainer.global_step
        exp = getattr(trainer.logger, "experiment", None)
        if hasattr(exp, "add_image"):  # TensorBoard
            for i, p in enumerate(panels):
                for name, img in p.items():
                    tag = f"diag_{stage}/{i}/{name}"
                    exp.add_image(tag, img, step, dataformats="HWC")
                    self.written.append(tag)
            return
        # the logger's own folder: Trainer.log_dir is a broadcast under DDP, and only rank 0 is here
        root = getattr(trainer.logger, "log_dir", None) or trainer.default_root_dir
        out = Path(root) / "diagnostics" / f"{stage}-step{step:07d}"
        out.mkdir(parents=True, exist_ok=True)
        for i, p in enumerate(panels):
            for name, img in p.items():
                path = out / f"{i}_{name}.png"
                cv2.imwrite(str(path), np.ascontiguousarray(img[..., ::-1]))
                self.written.append(str(path))


#: the depth curves' plotted series: (key, label, BGR colour)
ABS_REL_SERIES = (("abs_rel_static", "static", (200, 60, 0)), ("abs_rel_all", "full image", (0, 120, 220)))


def write_curve(curve: list[dict], path: Path, series: tuple = ABS_REL_SERIES, y_max: float = 1.0,
                what: str = "Abs Rel") -> None:
    """The learning curve as CSV (``step``, the series, then every other key) and as a PNG plot of
    ``series`` ((key, label, BGR colour), values clipped to [0, ``y_max``]) against the step (OpenCV:
    no plotting dependency)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = ["step", *(k for k, _, _ in series)]
    keys += sorted({k for r in curve for k in r} - set(keys))
    path.with_suffix(".csv").write_text(",".join(keys) + "\n" + "".join(
        ",".join(f"{r.get(k, '')}" for k in keys) + "\n" for r in curve))
    W, H, m = 640, 360, 50
    img = np.full((H, W, 3), 255, np.uint8)
    smax = max(max([r["step"] for r in curve] or [0]), 1)
    cv2.rectangle(img, (m, m // 2), (W - m // 2, H - m), (0, 0, 0), 1)
    for y in (0.2, 0.4, 0.6, 0.8):
        py = int(H - m - y * (H - 1.5 * m))
        cv2.line(img, (m, py), (W - m // 2, py), (220, 220, 220), 1)
        cv2.putText(img, f"{y * y_max:.3g}", (8, py + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    for key, _, colour in series:
        pts = np.array([[int(m + r["step"] / smax * (W - 1.5 * m)),
                         int(H - m - min(max(float(r[key]), 0.0), y_max) / y_max * (H - 1.5 * m))]
                        for r in curve if np.isfinite(float(r.get(key, np.nan)))], np.int32)
        if len(pts):
            cv2.polylines(img, [pts], False, colour, 2)
    names = {(200, 60, 0): "blue", (0, 120, 220): "orange", (0, 160, 0): "green", (0, 0, 200): "red"}
    legend = ", ".join(f"{names.get(tuple(c), str(c))}: {label}" for _, label, c in series)
    cv2.putText(img, f"{what} vs step (0..{smax}); {legend}", (m, H - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    if not cv2.imwrite(str(path.with_suffix(".png")), img):
        raise OSError(f"could not write {path.with_suffix('.png')}")
