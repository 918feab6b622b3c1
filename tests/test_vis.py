"""Diagnostics (dcpi.vis): the panels of every loss for fixed validation samples, logged at every
validation and every K training steps, as TensorBoard images or PNG files (issue #16)."""
import lightning as L
import numpy as np
import pytest
import torch

from dcpi.data import SyntheticDataModule
from dcpi.losses import CPGSchedule
from dcpi.models import DISFlowNet, PoseNet, ResNet18DepthNet
from dcpi.module import DCPIDepth
from dcpi.vis import Diagnostics, diagnostic_panels

PANELS = {"target", "warped_source", "disparity", "disparity_geo", "error_photometric", "error_cgdc", "error_bsca",
          "flow_optical", "flow_rigid", "mask_automask", "mask_triangulation", "mask_cgdc", "mask_dpc", "mask_bsca"}


def _model(**kw):
    torch.manual_seed(0)
    return DCPIDepth(ResNet18DepthNet(), PoseNet(), DISFlowNet(refine=True), schedule=CPGSchedule(cpg_warmup_epochs=0),
                     **kw)


@pytest.fixture(scope="module")
def dm(tiny_synthetic):
    dm = SyntheticDataModule(str(tiny_synthetic), batch_size=2, num_workers=0)
    dm.setup("fit")
    return dm


def test_one_colour_map_for_the_package():
    import dcpi.eval.report as report
    import dcpi.vis as vis

    assert vis.colorize is report.colorize


def test_panels_of_every_loss_and_mask(dm, monkeypatch):
    import dcpi.vis as vis

    batch = torch.utils.data.default_collate([dm.val_set[0], dm.val_set[1]])
    scales = []
    real = vis.colorize_rgb
    monkeypatch.setattr(vis, "colorize_rgb", lambda v, m, lo, hi: scales.append((lo, hi)) or real(v, m, lo, hi))
    model = _model()
    model.train()
    panels = diagnostic_panels(model, batch)
    assert model.training  # restored
    assert len(panels) == 2
    H, W = batch["frames"].shape[-2:]
    for p in panels:
        assert PANELS <= set(p), PANELS - set(p)
        for name, img in p.items():
            assert img.shape == (H, W, 3) and img.dtype == np.uint8, name
        assert not np.array_equal(p["flow_optical"], p["flow_rigid"])
    # disparity and D^G share one colour scale (the first two colorize calls of each sample)
    assert scales[0] == scales[1] and scales[0][1] > scales[0][0]
    # the warped frame is the source resampled, not the target
    assert not np.array_equal(panels[0]["warped_source"], panels[0]["target"])


def _fit(dm, logger, tmp_path, **trainer_kw):
    model = _model(log_images_every_n_steps=1, diagnostics_samples=2)
    trainer = L.Trainer(accelerator="cpu", devices=1, max_steps=2, limit_train_batches=2, limit_val_batches=1,
                        num_sanity_val_steps=0, logger=logger, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=str(tmp_path), **trainer_kw)
    trainer.fit(model, dm)
    return next(cb for cb in trainer.callbacks if isinstance(cb, Diagnostics)), trainer


def test_csv_logger_gets_png_files(dm, tmp_path):
    from lightning.pytorch.loggers import CSVLogger

    cb, trainer = _fit(dm, CSVLogger(str(tmp_path), name="run"), tmp_path)
    pngs = sorted((tmp_path / "run" / "version_0" / "diagnostics").rglob("*.png"))
    folders = sorted({p.parent.name for p in pngs})
    # training steps 1 and 2 (K = 1) and the validation of each of the two 1-step epochs
    assert folders == ["train-step0000001", "train-step0000002", "val-step0000001", "val-step0000002"], folders
    names = {p.stem.split("_", 1)[1] for p in pngs if p.parent.name.startswith("val")}
    assert PANELS <= names and {p.stem.split("_", 1)[0] for p in pngs} == {"0", "1"}
    import cv2

    assert cv2.imread(str(pngs[0])).shape[:2] == tuple(dm.val_set[0]["frames"].shape[-2:])


def test_tensorboard_gets_images(dm, tmp_path):
    from lightning.pytorch.loggers import TensorBoardLogger

    cb, _ = _fit(dm, TensorBoardLogger(str(tmp_path), name="tb"), tmp_path)
    assert "diag_val/0/disparity" in cb.written and "diag_train/1/flow_rigid" in cb.written
    assert not list(tmp_path.rglob("*.png"))


def test_fast_dev_run_writes_no_images(dm, tmp_path):
    model = _model(log_images_every_n_steps=1)
    L.Trainer(accelerator="cpu", fast_dev_run=1, default_root_dir=str(tmp_path), enable_progress_bar=False,
              enable_model_summary=False).fit(model, dm)
    assert not list(tmp_path.rglob("*.png"))


def test_panels_use_the_objectives_maps_which_match_a_recomputation(dm):
    """The diagnostics draw the objective's own maps (nothing recomputed in dcpi.vis); those maps
    equal an independent recomputation from the objective's depth, D^G and flow (1e-6), and
    asking for them changes no loss value (bit for bit)."""
    from dcpi import geometry as geo
    from dcpi.losses.cpg import bsca_loss, cgdc_loss
    from dcpi.losses.photometric import photometric_error

    batch = torch.utils.data.default_collate([dm.val_set[0], dm.val_set[1]])
    model = _model().eval()
    with torch.no_grad():
        plain = model.compute_losses(batch, cpg_on=True, dpc_on=True)
        out = model.compute_losses(batch, cpg_on=True, dpc_on=True, return_maps=True)
        ids, cfg = model.frame_ids, model.loss_cfg
        aug = batch["frames_aug"]
        T = model.pose_net.pose(aug[:, ids.index(0)], aug[:, ids.index(1)], 1)
    assert "pcg_warped" not in plain["maps"] and "error_cgdc" not in plain["maps"]  # off by default
    assert torch.equal(out["loss"], plain["loss"])
    for k in plain["terms"]:
        assert torch.equal(out["terms"][k], plain["terms"][k]), k
    for k in plain["masks"]:
        assert torch.equal(out["masks"][k], plain["masks"][k]), k
    maps, masks = out["maps"], out["masks"]
    target, source, K = batch["frames"][:, ids.index(0)], batch["frames"][:, ids.index(1)], batch["K"]
    depth = maps["depth"]
    rflow, rvalid = geo.rigid_flow(depth, K, T)
    warped, _ = geo.warp(source, rflow)
    close = dict(atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(maps["pcg_flow_rigid"][1], rflow, **close)
    torch.testing.assert_close(maps["pcg_warped"][1], warped, **close)
    torch.testing.assert_close(maps["pcg_error"][1], photometric_error(warped, target, cfg.ssim_alpha), **close)
    c = cgdc_loss(maps["depth_geo"], depth, masks["triangulation"], cfg.cgdc_outlier)
    torch.testing.assert_close(maps["error_cgdc"], c.error, **close)
    assert torch.equal(masks["cgdc"], c.mask)
    bs = bsca_loss(maps["flow_rigid"], maps["flow_opt"], rvalid, cfg.bsca_outlier)
    torch.testing.assert_close(maps["flow_rigid"], rflow, **close)
    torch.testing.assert_close(maps["error_bsca"], bs.error, **close)
    assert maps["error_dpc"].shape == depth.shape
    # the panels are drawn from exactly these maps: a changed map changes its panel
    import dcpi.vis as vis

    seen = {}
    real = model.compute_losses

    def spy(*a, **kw):
        r = real(*a, **kw)
        r["maps"]["pcg_error"][1] = r["maps"]["pcg_error"][1] * 0 + torch.linspace(0, 1, depth.shape[-1])
        seen["out"] = r
        return r

    model.compute_losses = spy
    panels = vis.diagnostic_panels(model, batch)
    assert "out" in seen
    ramp = panels[0]["error_photometric"]
    assert (ramp[:, 0] != ramp[:, -1]).any() and (ramp[0] == ramp[-1]).all()  # the ramp, not the real error
    assert "error_dpc" in panels[0]
