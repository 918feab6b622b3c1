"""DCPIDepth under mixed precision (issue 10): ``compute_losses`` under autocast (bf16 on the CPU) and a
Lightning fit with ``precision="bf16-mixed"``."""
from __future__ import annotations

import math

import torch

from dcpi.losses import CPGSchedule, LossConfig
from tests.analytic import make_scene
from tests.conftest import bf16_autocast, float32_term_mismatches


def _make_module(**kw):
    from dcpi.models import PoseNet, create_depth_net, create_flow_net
    from dcpi.module import DCPIDepth

    torch.manual_seed(0)
    return DCPIDepth(depth_net=create_depth_net("resnet18"), pose_net=PoseNet(),
                     flow_net=create_flow_net("opencv_dis", refine=True), log_images_every_n_steps=0, **kw)


def _batch(scene):
    Bn = scene["frames"].shape[0]
    return {"frames": scene["frames"], "frames_aug": scene["frames"].clone(), "K": scene["K"],
            "frame_ids": torch.tensor([scene["frame_ids"]] * Bn)}


def test_module_compute_losses_under_bf16_autocast(autocast_scene):
    """DCPIDepth.compute_losses under autocast(bf16): every term is float32 and finite and agrees
    with the float32 run to 5e-2 (the bf16 networks change disparities and poses slightly)."""
    # Wide outlier masks: with a random DepthNet every pixel would be an L_d / L_b outlier at the
    # default thresholds (terms exactly 0). L_d is not unmasked completely: |C^D| ~ 0 on the nearly
    # flat random depth makes its unmasked mean ill-conditioned (bf16 network noise alone moves it
    # by ~50%); below 50 it is stable to ~1%.
    m = _make_module(loss=LossConfig(cgdc_outlier=None, dpc_outlier=50.0, bsca_outlier=None, normal_weight=0.1))
    m.train()
    batch = _batch(autocast_scene)
    batch["pseudo_depth"] = 2.0 * autocast_scene["depth"]
    with torch.no_grad():
        ref = m.compute_losses(batch, cpg_on=True, dpc_on=True)
        with bf16_autocast():
            out = m.compute_losses(batch, cpg_on=True, dpc_on=True)
    bad = float32_term_mismatches(ref, out, rel=5e-2, abs_=1e-6, digits=5)
    assert not bad, bad
    assert all(ref["terms"][k] > 0 for k in ("photometric", "cgdc", "dpc", "bsca", "normal"))
    # and the backward pass under autocast is finite
    with bf16_autocast():
        out = m.compute_losses(batch, cpg_on=True, dpc_on=True)
    out["loss"].backward()
    grads = [p.grad for p in m.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


class _SceneDataset(torch.utils.data.Dataset):
    def __init__(self, n: int = 4, H: int = 64, W: int = 96) -> None:
        s = make_scene(B=n, H=H, W=W)
        self.s = s

    def __len__(self) -> int:
        return self.s["frames"].shape[0]

    def __getitem__(self, i: int) -> dict:
        return {"frames": self.s["frames"][i], "frames_aug": self.s["frames"][i].clone(), "K": self.s["K"][i],
                "frame_ids": torch.tensor(self.s["frame_ids"])}


def test_trainer_bf16_mixed_fit_is_finite():
    """A 2-step Lightning fit with precision="bf16-mixed" on the CPU, CPG stream on from step 0."""
    import lightning as L

    m = _make_module(schedule=CPGSchedule(cpg_warmup_epochs=0))  # CPG on at once; DPC too (step-based run: max_epochs=-1)
    seen = []

    class Record(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            loss = outputs["loss"] if isinstance(outputs, dict) else outputs
            seen.append((loss.dtype, loss.item()))

    orig = m.compute_losses
    terms = []

    def spy(batch, cpg_on, dpc_on):
        out = orig(batch, cpg_on, dpc_on)
        terms.append({k: (v.dtype, v.item()) for k, v in out["terms"].items()}
                     | {"_cpg_on": cpg_on, "_autocast": torch.is_autocast_enabled("cpu")})
        return out

    m.compute_losses = spy
    dl = torch.utils.data.DataLoader(_SceneDataset(), batch_size=2, num_workers=0)
    trainer = L.Trainer(precision="bf16-mixed", accelerator="cpu", devices=1, max_steps=2, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        num_sanity_val_steps=0, callbacks=[Record()])
    trainer.fit(m, dl)
    assert len(seen) == 2
    assert all(math.isfinite(v) for _, v in seen), seen
    assert all(tm["_cpg_on"] and tm["_autocast"] for tm in terms), terms
    for tm in terms:
        for k, dv in tm.items():
            if not k.startswith("_"):
                assert dv[0] == torch.float32 and math.isfinite(dv[1]), (k, dv)
    for p in m.parameters():
        assert torch.isfinite(p).all()
