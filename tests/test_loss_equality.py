"""The loss code's values and gradients are pinned to those of commit c93a79c (before the speed
work of issue 17): every loss value and the gradient with respect to each input of
``dcpi_objective`` (disparities at 4 scales, poses, flow) on fixed, seeded batches must stay
equal within 1e-6 relative.

Inputs are regenerated from a seed (``make_inputs``); a reference holds only the outputs: each
loss term, mask sizes, and per gradient its norm, sum, max |g| and 256 entries at fixed random
positions. A checksum of the inputs guards against a change of the generator itself. A last
case runs the networks of the synthetic config (ResNet18, PoseNet, DIS + refiner) and compares
the gradient norm of every parameter tensor; it is skipped (not failed) when the networks'
outputs themselves changed, since that is not the loss code's doing.

The reference is computed live, on this CPU, by c93a79c's own ``dcpi`` (``tests/reference.py``:
unpacked from git, run in a subprocess), because float32 rounding differs between CPUs by more
than 1e-6. Without git history the test compares against ``tests/data/loss_reference.json``,
which stores one reference per CPU it was written on; the code must equal one of them. Add this
CPU's (from a tree that defines the maths, e.g. a worktree of the reference commit)::

    git worktree add /tmp/ref17 c93a79c
    PYTHONPATH=/tmp/ref17:. python tests/test_loss_equality.py --write --store
"""
from __future__ import annotations

import json
import math
import sys
import tempfile
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from tests.reference import cpu_fingerprint, dcpi_source, out_path, reference_tree, run_reference

REF = Path(__file__).resolve().parent / "data" / "loss_reference.json"
RTOL = 1e-6
B, H, W = 2, 96, 320
N_SAMPLES = 256

# cfg overrides per case (dcpi.losses.LossConfig fields) and objective keyword arguments
#: c93a79c's defaults, pinned: the paper's gradient routing and the photometric mean over valid
#: pixels. Today's defaults are the release's routing and Monodepth2's mean over all pixels (issue
#: #14), which the "full_variants" case covers
PAPER_ROUTING = dict(cgdc_grad=["depth", "pose"], dpc_grad=["depth", "pose"], bsca_grad=["depth", "pose", "flow"],
                     photometric_mean="valid")
CASES = {
    "pcg": dict(cfg=dict(photometric_mean="valid"), kw=dict(cpg_on=False, dpc_on=False)),
    "full": dict(cfg=dict(PAPER_ROUTING), kw=dict(cpg_on=True, dpc_on=True)),
    "full_variants": dict(
        cfg=dict(photometric_mean="all", mask_out_of_bounds=True, derotation="subtract", triangulation="paper",
                 normal_weight=0.1, cgdc_grad=["depth", "pose_tz"], dpc_grad=["depth", "pose", "flow"],
                 bsca_grad=["flow"]),
        kw=dict(cpg_on=True, dpc_on=True), pseudo_depth=True),
    "no_automask_cgdc_only": dict(cfg=dict(automask=False, dpc=False, bsca=False, **PAPER_ROUTING),
                                  kw=dict(cpg_on=True, dpc_on=False)),
}


def _smooth_noise(g: torch.Generator, shape, k: int) -> torch.Tensor:
    x = torch.rand(*shape, generator=g, dtype=torch.float64)
    return F.avg_pool2d(x, k, 1, k // 2, count_include_pad=False)


def make_inputs(seed: int = 17) -> dict:
    """A seeded batch: textured frames [0, -1, +1] with a moving camera, sigmoid disparities at
    4 scales near the scene's, poses T_{t->s} and a noisy flow F^O_{t->t+1}. Built in float64,
    returned as float32 leaves (those that the losses differentiate require grad)."""
    from dcpi import geometry as geo

    g = torch.Generator().manual_seed(seed)
    K = torch.zeros(B, 3, 3, dtype=torch.float64)
    K[:, 0, 0] = 0.58 * W * (1 + 0.05 * torch.rand(B, generator=g, dtype=torch.float64))
    K[:, 1, 1] = 1.92 * H * (1 + 0.05 * torch.rand(B, generator=g, dtype=torch.float64))
    K[:, 0, 2] = (W - 1) / 2 + torch.rand(B, generator=g, dtype=torch.float64)
    K[:, 1, 2] = (H - 1) / 2 - torch.rand(B, generator=g, dtype=torch.float64)
    K[:, 2, 2] = 1
    rows = torch.linspace(0, 1, H, dtype=torch.float64).reshape(1, 1, H, 1)
    depth = 4.0 + 40.0 * (1 - rows) ** 2 + 3.0 * _smooth_noise(g, (B, 1, H, W), 9) * 2
    texture = 0.25 * _smooth_noise(g, (B, 3, H, W), 3) + 0.75 * _smooth_noise(g, (B, 3, H, W), 7)
    texture = (texture - texture.amin((2, 3), keepdim=True)) / (texture.amax((2, 3), keepdim=True)
                                                               - texture.amin((2, 3), keepdim=True))
    vec = {-1: torch.tensor([0.002, -0.01, 0.001, -0.03, 0.01, -0.35], dtype=torch.float64),
           1: torch.tensor([-0.003, 0.012, -0.001, 0.02, -0.01, 0.4], dtype=torch.float64)}
    poses = {}
    frames = [texture]
    for fid in (-1, 1):
        v = vec[fid].expand(B, 6) * (1 + 0.1 * torch.rand(B, 1, generator=g, dtype=torch.float64))
        T = geo.pose_vec2mat(v.float()).double()
        poses[fid] = T
        flow, _ = geo.rigid_flow(depth.float(), K.float(), T.float())
        # approximate the source image: the texture moved by minus the flow, plus a brightness change
        src, _ = geo.warp(texture.float(), -flow)
        frames.append((src.double() * (0.97 + 0.06 * torch.rand(B, 1, 1, 1, generator=g, dtype=torch.float64))
                       + 0.02 * _smooth_noise(g, (B, 3, H, W), 3)).clamp(0, 1))
    frames = torch.stack(frames, 1).float()
    gt_flow, _ = geo.rigid_flow(depth.float(), K.float(), poses[1].float())
    flow = gt_flow.double() + 1.5 * (_smooth_noise(g, (B, 2, H, W), 5) - 0.5) + 0.3 * (
        torch.rand(B, 2, H, W, generator=g, dtype=torch.float64) - 0.5)
    disp_gt = ((1 / depth) - 0.01) / (10 - 0.01)
    logit = torch.log(disp_gt / (1 - disp_gt))
    disps = {}
    for s in range(4):
        lg = F.avg_pool2d(logit, 2**s) if s else logit
        lg = lg + 0.3 * (torch.rand(lg.shape, generator=g, dtype=torch.float64) - 0.5)
        disps[s] = torch.sigmoid(lg).float().requires_grad_(True)
    pseudo = (depth * 1.7).float()
    pseudo[:, :, :8] = 0  # no pseudo depth in the top rows
    return {"frames": frames, "frame_ids": [0, -1, 1], "disps": disps,
            "poses": {k: T.float().requires_grad_(True) for k, T in poses.items()}, "K": K.float(),
            "flow": flow.float().requires_grad_(True), "pseudo_depth": pseudo}


def _checksum(inp: dict) -> list[float]:
    parts = [inp["frames"], inp["K"], inp["flow"], inp["pseudo_depth"], *inp["disps"].values(), *inp["poses"].values()]
    return [float(p.detach().double().sum()) for p in parts] + [float(p.detach().double().abs().sum()) for p in parts]


def _grad_summary(g: torch.Tensor, n: int = N_SAMPLES) -> dict:
    g = g.detach().double().flatten()
    idx = torch.randperm(g.numel(), generator=torch.Generator().manual_seed(g.numel()))[:n]
    return {"norm": float(g.norm()), "sum": float(g.sum()), "absmax": float(g.abs().max()),
            "nonzero": int((g != 0).sum()), "samples": g[idx].tolist()}


def run_case(name: str) -> dict:
    from dcpi.losses import LossConfig, dcpi_objective

    case = CASES[name]
    inp = make_inputs()
    cfg = LossConfig(**case["cfg"])
    out = dcpi_objective(inp["frames"], inp["frame_ids"], inp["disps"], inp["poses"], inp["K"], cfg, flow=inp["flow"],
                         pseudo_depth=inp["pseudo_depth"] if case.get("pseudo_depth") else None, **case["kw"])
    out["loss"].backward()
    res = {"checksum": _checksum(inp), "loss": float(out["loss"].detach()),
           "terms": {k: float(v.detach()) for k, v in out["terms"].items()},
           "masks": {k: int(v.sum()) for k, v in out["masks"].items()},
           "maps": {k: float(v.detach().double().abs().sum()) for k, v in out["maps"].items()},
           "grads": {}}
    for s, d in inp["disps"].items():
        res["grads"][f"disp{s}"] = _grad_summary(d.grad)
    for fid, T in inp["poses"].items():
        res["grads"][f"pose{fid}"] = _grad_summary(T.grad)
    if inp["flow"].grad is not None:
        res["grads"]["flow"] = _grad_summary(inp["flow"].grad)
    return res


def run_networks() -> dict:
    """One full DCPI objective on the synthetic config's networks (ResNet18, PoseNet, DIS +
    refiner), from seeded initial weights; gradient norms of every parameter tensor."""
    from dcpi.losses import LossConfig, dcpi_objective
    from dcpi.models import PoseNet, create_depth_net, create_flow_net

    torch.manual_seed(0)
    nets = {"depth": create_depth_net("resnet18"), "pose": PoseNet(), "flow": create_flow_net("opencv_dis", refine=True)}
    for n in nets.values():
        n.train()
    inp = make_inputs()
    frames = inp["frames"]
    disps = nets["depth"](frames[:, 0])
    poses = {fid: nets["pose"].pose(frames[:, 0], frames[:, i], fid) for i, fid in ((1, -1), (2, 1))}
    flow = nets["flow"](frames[:, 0], frames[:, 2])
    net_sum = [float(d.detach().double().sum()) for d in disps.values()] + \
        [float(T.detach().double().sum()) for T in poses.values()] + [float(flow.detach().double().abs().sum())]
    out = dcpi_objective(frames, inp["frame_ids"], disps, poses, inp["K"], LossConfig(**PAPER_ROUTING), flow=flow, cpg_on=True,
                         dpc_on=True)
    out["loss"].backward()
    grads = {f"{k}.{p}": float(t.grad.double().norm()) for k, n in nets.items()
             for p, t in n.named_parameters() if t.grad is not None}
    return {"checksum": _checksum(inp), "net_outputs": net_sum, "loss": float(out["loss"].detach()),
            "terms": {k: float(v.detach()) for k, v in out["terms"].items()}, "param_grad_norms": grads}


# --------------------------------------------------------------------------- comparison
def _close(a: float, b: float, rtol: float = RTOL, scale: float | None = None) -> bool:
    ref = abs(b) if scale is None else scale
    return abs(a - b) <= rtol * ref + 1e-30


def _check_scalars(got: dict, ref: dict, where: str) -> list[str]:
    errs = []
    for k, v in ref.items():
        if not _close(got[k], v):
            errs.append(f"{where}.{k}: {got[k]!r} vs reference {v!r} (rel {abs(got[k] - v) / max(abs(v), 1e-30):.2e})")
    return errs


def compare_case(got: dict, ref: dict) -> list[str]:
    errs = []
    if not all(_close(a, b) for a, b in zip(got["checksum"], ref["checksum"], strict=True)):
        return ["inputs differ from the reference's (make_inputs or dcpi.geometry's pose/warp changed)"]
    errs += _check_scalars({"loss": got["loss"]}, {"loss": ref["loss"]}, "")
    errs += _check_scalars(got["terms"], ref["terms"], "terms")
    errs += _check_scalars(got["maps"], ref["maps"], "maps")
    if got["masks"] != ref["masks"]:
        errs.append(f"mask sizes {got['masks']} vs reference {ref['masks']}")
    if set(got["grads"]) != set(ref["grads"]):
        errs.append(f"gradients of {sorted(got['grads'])} vs reference {sorted(ref['grads'])}")
    for k, r in ref["grads"].items():
        if k not in got["grads"]:
            continue
        g = got["grads"][k]
        for q in ("norm", "absmax"):
            if not _close(g[q], r[q]):
                errs.append(f"grad {k} {q}: {g[q]!r} vs reference {r[q]!r}")
        # sum and entries: relative to the tensor's largest entry (a single small entry is a
        # float32 sum of many terms; its own relative error is not meaningful)
        if not _close(g["sum"], r["sum"], scale=r["absmax"] * math.sqrt(len(r["samples"]))):
            errs.append(f"grad {k} sum: {g['sum']!r} vs reference {r['sum']!r}")
        bad = [i for i, (a, b) in enumerate(zip(g["samples"], r["samples"], strict=True)) if not _close(a, b, scale=r["absmax"])]
        if bad:
            i = bad[0]
            errs.append(f"grad {k}: {len(bad)} of {len(r['samples'])} sampled entries differ, e.g. "
                        f"{g['samples'][i]!r} vs {r['samples'][i]!r} (absmax {r['absmax']!r})")
    return errs


def load_references(tmp: Path) -> list[tuple[str, dict]]:
    """``[(label, reference)]``: the live reference alone where git has the commit, else the
    stored ones. (The session fixture ``loss_references`` of ``tests/conftest.py`` calls this once.)"""
    if reference_tree() is not None:
        label = f"c93a79c computed live on this CPU ({cpu_fingerprint()['cpu']})"
        return [(label, run_reference(Path(__file__), tmp / "loss_reference.json"))]
    return [(f"stored reference written on {r['cpu']}", r) for r in json.loads(REF.read_text())["references"]]


def _equal_to_one(got: dict, references: list[tuple[str, dict]], key: str, compare) -> list[str]:
    """No errors if ``got`` equals one reference; else the errors against each."""
    report = []
    for label, ref in references:
        errs = compare(got, ref[key]) if key else compare(got, ref)
        if not errs:
            return []
        report.append(f"against the {label}:")
        report += ["  " + e for e in errs]
    return report


@pytest.mark.parametrize("name", list(CASES))
def test_losses_and_gradients_equal_reference(name, loss_references):
    errs = _equal_to_one(run_case(name), [(lbl, r["cases"]) for lbl, r in loss_references], name, compare_case)
    assert not errs, "\n".join(errs)


def compare_networks(got: dict, ref: dict) -> list[str] | None:
    """Errors of the networks case; None when the networks' outputs themselves differ."""
    if not all(_close(a, b) for a, b in zip(got["net_outputs"], ref["net_outputs"], strict=True)):
        return None
    errs = _check_scalars({"loss": got["loss"]}, {"loss": ref["loss"]}, "")
    errs += _check_scalars(got["terms"], ref["terms"], "terms")
    if set(got["param_grad_norms"]) != set(ref["param_grad_norms"]):
        return errs + ["the networks' parameter names differ"]
    # a parameter's gradient is a long float32 sum through the networks' backward: compared at 1e-6 of the
    # largest gradient norm of its network
    for k, v in ref["param_grad_norms"].items():
        net = k.split(".")[0]
        scale = max(x for kk, x in ref["param_grad_norms"].items() if kk.startswith(net + "."))
        if not (_close(got["param_grad_norms"][k], v) or _close(got["param_grad_norms"][k], v, scale=scale)):
            errs.append(f"grad norm {k}: {got['param_grad_norms'][k]!r} vs reference {v!r}")
    return errs


def test_networks_gradients_equal_reference(loss_references):
    got = run_networks()
    comparable = [(lbl, r) for lbl, r in loss_references if compare_networks(got, r["networks"]) is not None]
    if not comparable:
        pytest.skip("the networks' outputs differ from every reference's (not the loss code's doing)")
    errs = _equal_to_one(got, comparable, "networks", compare_networks)
    assert not errs, "\n".join(errs)


def test_the_comparison_can_fail():
    """A 2e-6 relative change of one loss term, or of one gradient entry, is caught; so is a
    change of the networks' loss."""
    stored = json.loads(REF.read_text())["references"][0]
    ref = stored["cases"]["full"]
    got = json.loads(json.dumps(ref))
    got["terms"]["dpc"] *= 1 + 2e-6
    assert any("terms.dpc" in e for e in compare_case(got, ref))
    got = json.loads(json.dumps(ref))
    got["grads"]["flow"]["samples"][3] += 2e-6 * ref["grads"]["flow"]["absmax"]
    assert any("grad flow" in e for e in compare_case(got, ref))
    assert not compare_case(json.loads(json.dumps(ref)), ref)
    net = json.loads(json.dumps(stored["networks"]))
    net["loss"] *= 1 + 2e-6
    assert compare_networks(net, stored["networks"])
    assert not compare_networks(stored["networks"], stored["networks"])
    # one of several references suffices, and a miss reports each
    refs = [("a", {"x": ref}), ("b", {"x": got})]
    assert not _equal_to_one(got, refs, "x", compare_case)
    bad = json.loads(json.dumps(got))
    bad["loss"] *= 1.1
    report = _equal_to_one(bad, refs, "x", compare_case)
    assert "against the a:" in report and "against the b:" in report


def test_without_git_history_the_stored_references_are_used(monkeypatch, tmp_path):
    import tests.reference as reference

    assert reference.reference_tree("0" * 40) is None  # a commit this checkout does not hold
    monkeypatch.setattr(sys.modules[__name__], "reference_tree", lambda: None)
    refs = load_references(tmp_path)
    assert len(refs) == len(json.loads(REF.read_text())["references"]) >= 2
    assert all(label.startswith("stored reference written on") for label, _ in refs)
    assert not list(tmp_path.iterdir())  # nothing was run


def test_stored_references_hold_for_the_cpu_they_were_written_on():
    """The stored fallback is only as good as its match to a CPU: where this CPU has one, the
    code equals it (the full cases)."""
    here = cpu_fingerprint()
    mine = [r for r in json.loads(REF.read_text())["references"] if r["cpu"] == here]
    if not mine:
        pytest.skip(f"no stored reference for this CPU {here}")
    for name in CASES:
        errs = compare_case(run_case(name), mine[0]["cases"][name])
        assert not errs, "\n".join(errs)


def write_reference(path: Path) -> dict:
    data = {"source": dcpi_source(), "cpu": cpu_fingerprint(), "cases": {name: run_case(name) for name in CASES},
            "networks": run_networks()}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=None, separators=(",", ":")) + "\n")
    return data


if __name__ == "__main__":
    if "--write" in sys.argv:  # --write [--out PATH] [--store]
        out = out_path(sys.argv, Path(tempfile.mkdtemp()) / "loss_reference.json")
        data = write_reference(out)
        print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB) from {data['source']}")
        if "--store" in sys.argv:  # add to the stored references, replacing one of the same CPU
            refs = [r for r in json.loads(REF.read_text())["references"] if r["cpu"] != data["cpu"]]
            REF.write_text(json.dumps({"references": refs + [data]}, indent=None, separators=(",", ":")) + "\n")
            print(f"stored in {REF}: {len(refs) + 1} references")
    else:
        ref = json.loads(REF.read_text())["references"]
        for name in CASES:
            print(name, [compare_case(run_case(name), r["cases"][name]) or "equal" for r in ref])
