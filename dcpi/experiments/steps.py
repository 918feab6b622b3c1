"""One training step of DCPIDepth on the CPU, for the speed benchmarks (issue #40).

A synthetic batch (:func:`make_batch`), the synthetic config's networks with a chosen DepthNet
(:func:`build_model`), a training step as Lightning runs it (:func:`step_fn`) and its floor, the
same networks with a trivial loss (:func:`networks_only_fn`). ``benchmarks/speed.py`` times them;
``benchmarks/profile_steps.py`` profiles them.
"""
from __future__ import annotations

import torch
from torch import nn

from dcpi import precision
from dcpi.models import PoseNet, create_depth_net, create_flow_net
from dcpi.models.compile import compile_networks
from dcpi.module import DCPIDepth


def make_batch(B: int, H: int, W: int) -> dict:
    g = torch.Generator().manual_seed(0)
    frames = torch.rand(B, 3, 3, H, W, generator=g)
    frames = torch.nn.functional.avg_pool2d(frames.flatten(0, 1), 5, 1, 2).reshape(B, 3, 3, H, W)
    K = torch.tensor([[0.58 * W, 0, W / 2], [0, 1.92 * H, H / 2], [0, 0, 1.0]]).expand(B, 3, 3).clone()
    return {"frames": frames, "frames_aug": frames.clone(), "K": K, "frame_ids": torch.tensor([[0, -1, 1]] * B)}


def build_model(backbone: str, seed: int = 0, cpu_precision: str = "32", channels_last: bool = False,
                compiled: bool = False) -> DCPIDepth:
    """The synthetic config's model with ``backbone`` as DepthNet (PoseNet, DIS + refiner), with the
    networks' CPU precision and memory format (issue #40) and, ``compiled``, its networks compiled as
    ``fit`` does (``compile: true``: channels_last first); the same weights for every setting."""
    torch.manual_seed(seed)
    model = DCPIDepth(create_depth_net(backbone), PoseNet(), create_flow_net("opencv_dis", refine=True),
                      log_images_every_n_steps=0, cpu_precision=cpu_precision, cpu_channels_last=channels_last)
    if channels_last:
        precision.set_memory_format(model.networks(), True)
    if compiled:
        compile_networks(model)
    return model.train()


def step_fn(model: DCPIDepth, batch: dict, cpg: bool, flow_net: nn.Module):
    """A training step as Lightning runs it: compute_losses, backward, AdamW (the FlowNet
    ``flow_net`` put back into the model first: another step of the round may have swapped it)."""
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    def run():
        model.flow_net = flow_net
        out = model.compute_losses(batch, cpg_on=cpg, dpc_on=cpg)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        opt.step()

    return run


def networks_only_fn(model: DCPIDepth, batch: dict, with_flow: bool = False):
    """The floor: the same networks' forward (``DCPIDepth.run_networks``: the same inputs, precision
    and memory format as ``compute_losses``), a trivial loss on the disparities and poses (and the
    flow), backward and the same AdamW step."""
    flow_net = model.flow_net  # a step_fn of the same round may have left another one in the model
    nets = [model.depth_net, model.pose_net] + ([flow_net] if with_flow else [])
    opt = torch.optim.AdamW([p for n in nets for p in n.parameters() if p.requires_grad], lr=1e-4)

    def run():
        model.flow_net = flow_net
        disps, poses, flow = model.run_networks(batch, with_flow)
        loss = sum(d.mean() for d in disps.values()) + sum(T.mean() for T in poses.values())
        if with_flow:
            loss = loss + flow.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return run
