"""`python -m dcpi.selfcheck`: triangulate depth from exact rigid flow and report the error."""
from __future__ import annotations

import torch

from dcpi import geometry as g


def main() -> None:
    gen = torch.Generator().manual_seed(0)
    B, H, W = 2, 96, 320
    K = torch.tensor([[0.58 * W, 0, (W - 1) / 2], [0, 1.92 * H, (H - 1) / 2], [0, 0, 1]]).expand(B, 3, 3)
    D = 1 + 79 * torch.rand(B, 1, H, W, generator=gen)
    T = g.pose_vec2mat(torch.tensor([[0.01, 0.03, 0.0, 0.05, 0.0, -1.0]] * B))
    flow, fvalid = g.rigid_flow(D, K, T)
    for method in ("lsq", "paper"):
        Dg, valid = g.triangulate_depth(flow, K, T, method=method)
        v = valid & fvalid
        rel = ((Dg - D).abs() / D)[v]
        print(f"triangulate_depth[{method}]: valid {v.float().mean():.4f}, "
              f"median rel err {rel.median():.2e}, max {rel.max():.2e}")


if __name__ == "__main__":
    main()
