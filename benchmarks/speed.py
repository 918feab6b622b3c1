"""Speed of the training step against its networks-only floor, and of inference, per backbone.

For each DepthNet and input size it times, interleaved in rounds (one call of each per round,
so that a drift of the machine's speed affects all alike and the ratios compare like with like):

* ``pcg``: a PCG-only training step (``DCPIDepth.compute_losses`` with the CPG losses off,
  backward, AdamW step);
* ``nets``: the networks-only step, the floor that no loss code can beat: the same DepthNet and
  PoseNet forward, a trivial loss (the mean of every disparity scale and of the poses), backward
  and the same AdamW step;
* ``full``: a full DCPI step (PCG + CGDC + DPC + BSCA, FlowNet = OpenCV DIS + refiner);
* ``noflow``: the same full step with the FlowNet's output precomputed (the flow net left out);
* ``nets_flow``: the networks-only step with the FlowNet (its refiner) in it too;
* ``pcg_ref`` (``--ref COMMIT``): the PCG step with the loss code of an earlier commit
  (``dcpi/geometry.py``, ``dcpi/losses/photometric.py`` and ``common.py`` read with ``git show``,
  the objective of this tree), for before/after ratios measured interleaved in one run.

It prints ``PCG / networks-only`` (issue 17's goal: <= 1.10 for ResNet18 at B=2, 96x320 and
192x640) and ``full / (networks + flow)``, then the inference ms/frame of each backbone, eager
(``torch.inference_mode``) and ONNX Runtime.

    python benchmarks/speed.py --backbones resnet18 --sizes 96x320 192x640 [--batch 2 --iters 15
                               --ref e85ce1e --no-inference --out benchmarks/results/speed_run.md]

A size may carry its own batch, ``HxW:B``. The networks' CPU settings of issue #40
(``DCPIDepth(cpu_precision=..., cpu_channels_last=...)``, ``compile``) are timed as a matrix: every
combination of ``--precision``, ``--channels-last`` (contiguous and channels_last) and
``--compile-networks`` (eager and compiled), each its own model with the same weights, times the
networks-only step and the full DCPI step, all interleaved in the same rounds, and is given as the
paired ratio (median of per-round ratios, 95% bootstrap interval) to float32 contiguous eager.
bf16 on a CPU without native bf16 is timed anyway (emulated: the header says so; ``fit`` refuses it):

    python benchmarks/speed.py --matrix-only --precision bf16-mixed --channels-last --compile-networks
                               --backbones resnet18 lite-mono --sizes 64x224:8 96x320:2 192x640:2

Times are medians over ``--iters`` rounds after 2 warm-up rounds; the order of the calls rotates
from round to round, so no step always runs first. The goal's ratios are also given as a paired
statistic: the median over rounds of each round's own ratio, with a 95% bootstrap interval over
the rounds, and a verdict against ``--goal`` (met: the interval lies below it; not met: above it;
undecided: it contains the goal, so more rounds or a quieter machine are needed).

``--malloc keep`` (the default) runs with glibc keeping the memory a step frees
(:func:`dcpi.runtime.keep_freed_memory`, which the ``dcpi`` command line applies at start);
``--malloc default`` with glibc's own thresholds. It is process-wide, so it applies to every
step of a run alike; compare the two settings in two runs. The minor page faults per step are
printed with the times.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from torch import nn

from dcpi import precision, settings
from dcpi.experiments import timing
from dcpi.experiments.steps import build_model, make_batch, networks_only_fn, step_fn
from dcpi.experiments.timing import paired_ratio, verdict
from dcpi.losses import _fused_cpu as fused
from dcpi.models import create_depth_net, list_depth_nets
from dcpi.runtime import keep_freed_memory


class _Cached(nn.Module):
    """Returns a fixed flow that still carries a gradient path (as BSCA needs)."""

    def __init__(self, flow: torch.Tensor) -> None:
        super().__init__()
        self.flow = nn.Parameter(flow.clone())

    def forward(self, a, b):
        return self.flow


CLOCK = time.perf_counter


def _interleaved(fns: dict, iters: int, **kw) -> dict:
    """:func:`dcpi.experiments.timing.interleaved` on this run's clock (``--clock``)."""
    return timing.interleaved(fns, iters, clock=CLOCK, **kw)


def _timeit(fn, iters: int, warmup: int = 2) -> float:
    """Median seconds per call of one function."""
    return _interleaved({"fn": fn}, iters, warmup=warmup)["fn"]


def reference_loss_code(commit: str):
    """A context-manager factory that runs ``dcpi_objective`` with the loss code of ``commit``:
    the PCG functions the objective calls (photometric, min-reprojection, smoothness, masked mean,
    the geometry it uses) taken from that commit's ``dcpi/geometry.py`` and
    ``dcpi/losses/{photometric,common}.py`` (``git show``), swapped in for the call only."""
    import contextlib
    import subprocess
    import sys
    import types

    from dcpi import geometry
    from dcpi.losses import objective

    root = Path(__file__).resolve().parent.parent
    mods = {}
    for name, rel in (("common", "dcpi/losses/common.py"), ("geometry", "dcpi/geometry.py"),
                      ("photometric", "dcpi/losses/photometric.py")):
        src = subprocess.run(["git", "-C", str(root), "show", f"{commit}:{rel}"], capture_output=True, text=True,
                             check=True).stdout
        mod = types.ModuleType(f"_speed_ref_{name}")
        sys.modules[mod.__name__] = mod
        exec(compile(src, f"{commit}:{rel}", "exec"), mod.__dict__)
        mods[name] = mod
    swaps = [(objective, n, getattr(mods["photometric"], n)) for n in
             ("edge_aware_smoothness", "min_identity_error", "min_reprojection_loss", "photometric_error", "target_stats")]
    swaps += [(objective, "masked_mean", mods["common"].masked_mean)]
    swaps += [(geometry, n, getattr(mods["geometry"], n)) for n in
              ("rigid_flow", "warp", "pixel_rays", "disp_to_depth", "project", "backproject", "transform_points")
              if hasattr(mods["geometry"], n)]

    @contextlib.contextmanager
    def active():
        saved = [(m, n, getattr(m, n)) for m, n, _ in swaps]
        for m, n, f in swaps:
            setattr(m, n, f)
        try:
            yield
        finally:
            for m, n, f in saved:
                setattr(m, n, f)

    return active


def time_training(backbone: str, B: int, H: int, W: int, iters: int, ref: str | None = None,
                  full: bool = True) -> dict:
    """Median seconds of each step kind over ``iters`` interleaved rounds, and every round's times
    (``rounds``). ``full=False`` times only the goal's steps (``pcg``, ``nets`` and the optional
    ``pcg_ref``): shorter rounds, so more of them in the same time; the full-step
    kinds are then NaN."""
    batch = make_batch(B, H, W)
    model = build_model(backbone)
    flow_net = model.flow_net
    fns = {"pcg": step_fn(model, batch, False, flow_net), "nets": networks_only_fn(model, batch)}
    if full:
        with torch.no_grad():
            cached = _Cached(flow_net(batch["frames"][:, 0], batch["frames"][:, 2]))
        fns.update({"full": step_fn(model, batch, True, flow_net), "noflow": step_fn(model, batch, True, cached),
                    "nets_flow": networks_only_fn(model, batch, with_flow=True)})
    if ref:
        active, pcg_ref = reference_loss_code(ref), step_fn(model, batch, False, flow_net)

        def run_ref():
            with active():
                pcg_ref()

        fns["pcg_ref"] = run_ref
    rounds: dict = {}
    faults: dict = {}
    t = _interleaved(fns, iters, rounds=rounds, faults=faults)
    for key in ("full", "noflow", "nets_flow"):
        t.setdefault(key, float("nan"))
    t["rounds"] = rounds
    t["faults"] = faults
    model.flow_net = flow_net
    return t


#: a combination of the networks' CPU settings: (cpu_precision, channels_last, compiled networks)
Combo = tuple[str, bool, bool]
BASELINE: Combo = ("32", False, False)


def combo_label(c: Combo) -> str:
    return "+".join([c[0]] + (["channels_last"] if c[1] else []) + (["compiled"] if c[2] else []))


def combinations(precisions: list[str], channels_last: bool, compiled: bool) -> list[Combo]:
    """Every combination of the given precisions, contiguous (and channels_last) and eager (and
    compiled networks), the baseline (float32, contiguous, eager) first."""
    out = [BASELINE]
    for p in dict.fromkeys(["32", *precisions]):
        for cl in (False, True) if channels_last else (False,):
            for comp in (False, True) if compiled else (False,):
                if (p, cl, comp) not in out:
                    out.append((p, cl, comp))
    return out


def time_combinations(backbone: str, B: int, H: int, W: int, iters: int, combos: list[Combo]) -> dict:
    """For each combination (its own model, the same weights) the networks-only step (DepthNet +
    PoseNet, ``networks_only_fn``) and the full DCPI step (PCG + CGDC + DPC + BSCA, DIS + refiner),
    all interleaved in the same rounds. Returns ``{"rounds": {(kind, combo): [s, ...]}, "median":
    {(kind, combo): s}}`` with kind ``nets`` or ``full``."""
    batch = make_batch(B, H, W)
    fns = {}
    for c in combos:
        model = build_model(backbone, cpu_precision=c[0], channels_last=c[1], compiled=c[2])
        fns[("nets", c)] = networks_only_fn(model, batch)
        fns[("full", c)] = step_fn(model, batch, True, model.flow_net)
    rounds: dict = {}
    med = _interleaved(fns, iters, rounds=rounds)
    return {"rounds": rounds, "median": med}


def combination_lines(rows: list, iters: int) -> list[str]:
    """The Markdown table of :func:`time_combinations`: ms per step and the paired ratio (median of
    per-round ratios, 95% bootstrap interval) of each combination to the baseline, per step kind."""
    lines = ["", f"Networks' CPU precision / memory format / compile (issue #40): each combination against float32 "
             f"contiguous eager, paired over the same {iters} interleaved rounds (median of per-round ratios, 95% "
             "bootstrap interval; < 1 is faster):", "",
             "| backbone | size | batch | combination | networks-only ms | full step ms | networks-only / baseline | "
             "95% interval | full / baseline | 95% interval |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, size, B, t in rows:
        r, m = t["rounds"], t["median"]
        for c in dict.fromkeys(k[1] for k in r):
            cells = [f"{m[('nets', c)]*1e3:.0f}", f"{m[('full', c)]*1e3:.0f}"]
            for kind in ("nets", "full"):
                med, lo, hi = paired_ratio(r[(kind, c)], r[(kind, BASELINE)])
                cells += [f"{med:.3f}", f"[{lo:.3f}, {hi:.3f}]"]
            lines.append(f"| {name} | {size} | {B} | {combo_label(c)} | " + " | ".join(cells) + " |")
    return lines


def time_inference(backbone: str, H: int, W: int, iters: int) -> tuple[float, float]:
    """ms/frame at batch 1: eager under inference_mode, and ONNX Runtime (nan if unavailable)."""
    torch.manual_seed(0)
    net = create_depth_net(backbone).eval()
    x = torch.rand(1, 3, H, W)
    with torch.inference_mode():
        t_inf = _timeit(lambda: net(x), iters)
    t_ort = float("nan")
    try:
        import onnxruntime as ort

        from dcpi.export import export_onnx

        with tempfile.TemporaryDirectory() as d:
            p = export_onnx(net, Path(d) / "m.onnx", H, W)
            sess = ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])
            xn = x.numpy()
            t_ort = _timeit(lambda: sess.run(None, {"image": xn}), iters)
    except Exception as e:  # report, do not hide
        print(f"[{backbone}] onnx: {type(e).__name__}: {e}")
    return t_inf, t_ort


def time_predict(folder: Path, backbone: str, H: int, W: int, batch_size: int = 8) -> dict:
    """Frames/s of predict on a folder of images, end to end as ``cli.py predict --input`` runs it
    (MediaDataModule: read + resize; the network; DepthWriter: resize back, .npy + .png), eager
    (Lightning's predict loop, under torch.inference_mode) and with ONNX Runtime in place of the
    network (same reader and writer)."""
    import lightning as L

    from dcpi.predict import DepthWriter, MediaDataModule

    out = {}
    model = build_model(backbone).eval()
    with tempfile.TemporaryDirectory() as d:
        dm = MediaDataModule(str(folder), H, W, batch_size=batch_size)
        writer = DepthWriter(str(Path(d) / "eager"))
        trainer = L.Trainer(accelerator="cpu", devices=1, logger=False, callbacks=[writer], enable_progress_bar=False,
                            enable_model_summary=False)
        t = time.perf_counter()
        trainer.predict(model, datamodule=dm, return_predictions=False)
        out["eager"] = writer.count / (time.perf_counter() - t)
        out["frames"] = writer.count
        try:
            import onnxruntime as ort

            from dcpi.export import export_onnx
            from dcpi.geometry import disp_to_depth

            p = export_onnx(model.depth_net, Path(d) / "m.onnx", H, W, dynamic_batch=True)
            sess = ort.InferenceSession(str(p), providers=["CPUExecutionProvider"])
            dm = MediaDataModule(str(folder), H, W, batch_size=batch_size)
            dm.setup("predict")
            writer = DepthWriter(str(Path(d) / "ort"))
            t = time.perf_counter()
            for i, batch in enumerate(dm.predict_dataloader()):
                disp = torch.from_numpy(sess.run(None, {"image": batch["image"].numpy()})[0])
                depth = disp_to_depth(disp, model.loss_cfg.min_depth, model.loss_cfg.max_depth)[1]
                writer.write_on_batch_end(None, None, depth, None, batch, i)
            out["onnx"] = writer.count / (time.perf_counter() - t)
        except Exception as e:  # report, do not hide
            print(f"[{backbone}] predict onnx: {type(e).__name__}: {e}")
            out["onnx"] = float("nan")
    return out


def _size(s: str) -> tuple[int, int]:
    h, w = s.lower().split(":")[0].split("x")
    return int(h), int(w)


def _size_batch(s: str, batch: int) -> tuple[int, int, int]:
    """``HxW`` (batch ``batch``) or ``HxW:B``."""
    return (*_size(s), int(s.split(":")[1]) if ":" in s else batch)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="*", default=None, help="HxW sizes, e.g. 96x320 192x640 (default: --height x --width)")
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--iters", type=int, default=15)
    ap.add_argument("--backbones", nargs="*", default=list_depth_nets())
    ap.add_argument("--no-inference", action="store_true", help="skip the inference timings")
    ap.add_argument("--out", type=Path, default=None, help="also write the tables to this Markdown file")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                    help="cpu: process CPU time, steadier than wall time on a busy machine; only with --threads 1 "
                         "(with more threads it counts their spinning)")
    ap.add_argument("--ref", default=None, metavar="COMMIT",
                    help="also time the PCG step with the loss code of COMMIT (before/after, interleaved)")
    ap.add_argument("--predict", type=Path, default=None, metavar="DIR",
                    help="also time predict on this folder of images (frames/s, eager and ONNX Runtime)")
    ap.add_argument("--predict-batch", type=int, default=8)
    ap.add_argument("--kernel", choices=list(settings.KERNELS), default=None,
                    help="the per-pair photometric kernel (dcpi.settings photometric_kernel; default: "
                         "DCPI_PHOTOMETRIC_KERNEL or auto)")
    ap.add_argument("--goal", type=float, default=1.10, help="the PCG / networks-only ratio to test (issue 17: 1.10)")
    ap.add_argument("--pcg-only", action="store_true",
                    help="time only the goal's steps (PCG and networks-only, with --ref): rounds of a "
                         "third of the time, for more --iters on a noisy machine; the full-step columns are n/a")
    ap.add_argument("--malloc", choices=["keep", "default"], default="keep",
                    help="keep: glibc keeps freed memory for the next step (dcpi.runtime.keep_freed_memory, what the "
                         "dcpi command line does); default: glibc's own trimming and mmap thresholds")
    ap.add_argument("--precision", nargs="+", choices=list(precision.CPU_PRECISIONS), default=None,
                    help="issue #40: also time the networks-only and full steps with the networks at these CPU "
                         "precisions (DCPIDepth cpu_precision), against float32, in a table of its own")
    ap.add_argument("--channels-last", action="store_true",
                    help="issue #40: every combination also with the networks in channels_last (cpu_channels_last)")
    ap.add_argument("--compile-networks", action="store_true",
                    help="issue #40: every combination also with the DepthNet and PoseNet compiled (compile: true; "
                         "the warm-up rounds compile)")
    ap.add_argument("--matrix-only", action="store_true",
                    help="time only the combinations of --precision / --channels-last / --compile-networks")
    args = ap.parse_args(argv)
    combos = combinations(args.precision or [], args.channels_last, args.compile_networks)
    matrix = len(combos) > 1
    if args.matrix_only and not matrix:
        ap.error("--matrix-only needs --precision bf16-mixed, --channels-last or --compile-networks")
    malloc = "glibc default"
    if args.malloc == "keep":
        malloc = "freed memory kept (keep_freed_memory)" if keep_freed_memory() else "glibc default (no mallopt here)"
    if args.kernel:
        settings.update(photometric_kernel=args.kernel)
    kernel = "fused C++" if fused.applies(torch.zeros(1, 3, 2, 2)) else "torch formulation"
    if args.threads:
        torch.set_num_threads(args.threads)
    global CLOCK
    CLOCK = time.process_time if args.clock == "cpu" else time.perf_counter
    sizes = ([_size_batch(s, args.batch) for s in args.sizes] if args.sizes
             else [(args.height, args.width, args.batch)])
    bf16 = ""
    if any(c[0] == "bf16-mixed" for c in combos):
        flags = precision.cpu_bf16_flags()
        bf16 = (f", bf16: native ({', '.join(sorted(flags))})" if flags else
                ", bf16: EMULATED (this CPU has no avx512_bf16 / amx_bf16 / bf16; fit would refuse it)")
    head = (f"device cpu, threads {torch.get_num_threads()}, sizes "
            f"{', '.join(f'{h}x{w} B={b}' for h, w, b in sizes)}, flow net opencv_dis+refiner, {args.iters} interleaved rounds, "
            f"medians of {args.clock} time, torch {torch.__version__}, photometric kernel: {kernel}"
            + f", malloc: {malloc}"
            + (", PCG and networks-only steps only" if args.pcg_only else "") + bf16)
    print(head, flush=True)
    rows, inf_rows, combo_rows = [], [], []
    for name in args.backbones:
        for H, W, B in sizes:
            if matrix:
                ct = time_combinations(name, B, H, W, args.iters, combos)
                combo_rows.append((name, f"{H}x{W}", B, ct))
                print(f"[{name} {H}x{W} B={B}] " + ", ".join(
                    f"{k} {combo_label(c)} {v*1e3:.0f} ms" for (k, c), v in ct["median"].items()), flush=True)
            if args.matrix_only:
                continue
            t = time_training(name, B, H, W, args.iters, ref=args.ref, full=not args.pcg_only)
            rows.append((name, f"{H}x{W}", t))
            print(f"[{name} {H}x{W}] pcg {t['pcg']*1e3:.0f} ms, networks-only {t['nets']*1e3:.0f} ms "
                  f"(PCG / networks {t['pcg']/t['nets']:.3f}); full {t['full']*1e3:.0f} ms, full w/o flow net "
                  f"{t['noflow']*1e3:.0f} ms, networks+flow {t['nets_flow']*1e3:.0f} ms "
                  f"(full / (networks+flow) {t['full']/t['nets_flow']:.3f})"
                  + (f"; PCG with the loss code of {args.ref} {t['pcg_ref']*1e3:.0f} ms (/ networks "
                     f"{t['pcg_ref']/t['nets']:.3f})" if "pcg_ref" in t else "")
                  + "; minor page faults per step (median): "
                  + ", ".join(f"{k} {v:.0f}" for k, v in t["faults"].items()), flush=True)
            if not args.no_inference:
                inf_rows.append((name, f"{H}x{W}", *time_inference(name, H, W, args.iters * 2)))
    lines = ["", "| backbone | size | PCG step ms | networks-only ms | PCG / networks-only | full step ms | "
             "full w/o flow net ms | networks+flow ms | full / (networks+flow) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, size, t in rows:
        lines.append(f"| {name} | {size} | {t['pcg']*1e3:.0f} | {t['nets']*1e3:.0f} | {t['pcg']/t['nets']:.3f} | "
                     f"{t['full']*1e3:.0f} | {t['noflow']*1e3:.0f} | {t['nets_flow']*1e3:.0f} | "
                     f"{t['full']/t['nets_flow']:.3f} |")
    lines += ["", f"Paired: the median over the {args.iters} rounds of each round's own ratio, its 95% bootstrap interval, "
              f"and the goal (<= {args.goal:.2f}):", "",
              "| backbone | size | step | PCG / networks-only, median of per-round ratios | 95% interval | goal |",
              "|---|---|---|---|---|---|"]
    for name, size, t in rows:
        for key, label in (("pcg", "PCG, eager loss"), ("pcg_ref", f"PCG, loss code of {args.ref}")):
            if key in t["rounds"]:
                med, lo, hi = paired_ratio(t["rounds"][key], t["rounds"]["nets"])
                lines.append(f"| {name} | {size} | {label} | {med:.3f} | [{lo:.3f}, {hi:.3f}] | "
                             f"{verdict(lo, hi, args.goal)} |")
    if rows:
        lines += ["", f"Minor page faults per step (median over the rounds; malloc: {malloc}):", "",
                  "| page faults | backbone | size | " + " | ".join(rows[0][2]["faults"]) + " |",
                  "|---|---|---|" + "---|" * len(rows[0][2]["faults"])]
    for name, size, t in rows:
        lines.append(f"| faults | {name} | {size} | " + " | ".join(f"{v:.0f}" for v in t["faults"].values()) + " |")
    if args.ref:
        lines += ["", f"PCG step with the loss code of {args.ref} (before) and of this tree (after), same interleaved "
                  "rounds:", "", f"| backbone | size | PCG step ms ({args.ref}) | PCG step ms (this tree) | "
                  f"networks-only ms | PCG / networks-only ({args.ref}) | PCG / networks-only (this tree) |",
                  "|---|---|---|---|---|---|---|"]
        for name, size, t in rows:
            lines.append(f"| {name} | {size} | {t['pcg_ref']*1e3:.0f} | {t['pcg']*1e3:.0f} | {t['nets']*1e3:.0f} | "
                         f"{t['pcg_ref']/t['nets']:.3f} | {t['pcg']/t['nets']:.3f} |")
    if args.matrix_only:
        lines = []
    if combo_rows:
        lines += combination_lines(combo_rows, args.iters)
    if inf_rows:
        lines += ["", "| inference (batch 1) | backbone | eager ms/frame | ONNX Runtime ms/frame | ORT / eager |",
                  "|---|---|---|---|---|"]
        for name, size, ti, to in inf_rows:
            lines.append(f"| {size} | {name} | {ti*1e3:.1f} | {to*1e3:.1f} | {to/ti:.2f} |")
    if args.predict:
        lines += ["", f"| predict {args.predict.name} (batch {args.predict_batch}, read + write) | backbone | frames | "
                  "eager frames/s | ONNX Runtime frames/s |", "|---|---|---|---|---|"]
        for name in args.backbones:
            for H, W, _ in sizes:
                r = time_predict(args.predict, name, H, W, args.predict_batch)
                lines.append(f"| {H}x{W} | {name} | {r['frames']} | {r['eager']:.1f} | {r['onnx']:.1f} |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(head + "\n" + text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
