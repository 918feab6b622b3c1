"""Speed of the training step and of inference, per backbone, in one process.

For each DepthNet at one CPU-friendly resolution it times

* a PCG-only training step (forward, backward, AdamW step; CPG losses off),
* a full DCPI step (PCG + CGDC + DPC + BSCA),
* the same full step with the FlowNet's output precomputed (the flow net left out),
* the FlowNet's own forward and backward,

and prints the CPG+BSCA overhead ratio ``full step without the flow net / PCG step`` (goal
<= 1.10), the inference ms/frame of each backbone, and the ONNX Runtime / eager PyTorch ratio.

    python benchmarks/speed.py [--height 96 --width 320 --batch 2 --iters 15 --backbones resnet18 lite-mono]

Times are medians over ``--iters`` rounds; the four training-side timings of a backbone are
interleaved (one of each per round), so the ratios compare like with like.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from torch import nn

from dcpi.export import export_onnx
from dcpi.models import PoseNet, create_depth_net, create_flow_net, list_depth_nets
from dcpi.module import DCPIDepth


class _Cached(nn.Module):
    """Returns a fixed flow that still carries a gradient path (as BSCA needs)."""

    def __init__(self, flow: torch.Tensor) -> None:
        super().__init__()
        self.flow = nn.Parameter(flow.clone())

    def forward(self, a, b):
        return self.flow


def _interleaved(fns: dict, iters: int, warmup: int = 2) -> dict:
    """Median seconds per call of each function, timed in rounds (one call of each per round), so
    that a drift of the machine's speed affects every function alike and the ratios stay fair."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    ts = {k: [] for k in fns}
    for _ in range(iters):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in ts.items()}


def _timeit(fn, iters: int, warmup: int = 2) -> float:
    """Median seconds per call of one function."""
    return _interleaved({"fn": fn}, iters, warmup)["fn"]


def make_batch(B: int, H: int, W: int) -> dict:
    g = torch.Generator().manual_seed(0)
    frames = torch.rand(B, 3, 3, H, W, generator=g)
    frames = torch.nn.functional.avg_pool2d(frames.flatten(0, 1), 5, 1, 2).reshape(B, 3, 3, H, W)
    K = torch.tensor([[0.58 * W, 0, W / 2], [0, 1.92 * H, H / 2], [0, 0, 1.0]]).expand(B, 3, 3).clone()
    return {"frames": frames, "frames_aug": frames.clone(), "K": K, "frame_ids": torch.tensor([[0, -1, 1]] * B)}


def step_fn(model: DCPIDepth, batch: dict, cpg: bool, flow_net: nn.Module):
    model.flow_net = flow_net
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    def run():
        model.flow_net = flow_net
        out = model.compute_losses(batch, cpg_on=cpg, dpc_on=cpg)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        opt.step()

    return run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--iters", type=int, default=15)
    ap.add_argument("--backbones", nargs="*", default=list_depth_nets())
    args = ap.parse_args(argv)
    B, H, W = args.batch, args.height, args.width
    batch = make_batch(B, H, W)
    print(f"device cpu, threads {torch.get_num_threads()}, batch {B}, {H}x{W}, flow net opencv_dis+refiner")
    rows = []
    for name in args.backbones:
        torch.manual_seed(0)
        model = DCPIDepth(create_depth_net(name), PoseNet(), create_flow_net("opencv_dis", refine=True),
                          log_images_every_n_steps=0)
        model.train()
        flow_net = model.flow_net
        ti, si = 0, 2

        def flow_fb():
            f = flow_net(batch["frames"][:, ti], batch["frames"][:, si])
            f.abs().mean().backward()

        with torch.no_grad():
            cached = _Cached(flow_net(batch["frames"][:, ti], batch["frames"][:, si]))
        t = _interleaved({"pcg": step_fn(model, batch, False, flow_net), "full": step_fn(model, batch, True, flow_net),
                          "noflow": step_fn(model, batch, True, cached), "flow": flow_fb}, args.iters)
        model.flow_net = flow_net
        t_pcg, t_full, t_noflow, t_flow = t["pcg"], t["full"], t["noflow"], t["flow"]
        net = model.depth_net.eval()
        x = torch.rand(1, 3, H, W)
        with torch.no_grad():
            t_inf = _timeit(lambda: net(x), args.iters * 2)
        t_ort = float("nan")
        try:
            import onnxruntime as ort

            with tempfile.TemporaryDirectory() as d:
                p = export_onnx(net, Path(d) / "m.onnx", H, W)
                sess = ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])
                xn = x.numpy()
                t_ort = _timeit(lambda: sess.run(None, {"image": xn}), args.iters * 2)
        except Exception as e:  # report, do not hide
            print(f"[{name}] onnx: {type(e).__name__}: {e}")
        rows.append((name, t_pcg, t_full, t_noflow, t_flow, t_inf, t_ort))
        print(f"[{name}] pcg {t_pcg*1e3:.0f} ms, full {t_full*1e3:.0f} ms, full w/o flow net {t_noflow*1e3:.0f} ms, "
              f"flow fwd+bwd {t_flow*1e3:.0f} ms", flush=True)
    print("\n| backbone | PCG step ms | full step ms | full w/o flow net ms | flow fwd+bwd ms | CPG+BSCA overhead (w/o flow) | "
          "inference ms/frame | ONNX Runtime ms/frame | ORT / eager |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, tp, tf, tn, tfl, ti_, to in rows:
        print(f"| {name} | {tp*1e3:.0f} | {tf*1e3:.0f} | {tn*1e3:.0f} | {tfl*1e3:.0f} | {tn/tp:.3f} | "
              f"{ti_*1e3:.1f} | {to*1e3:.1f} | {to/ti_:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
