"""dcpi.data.gt_extras: the synthetic set's GT flow, depth and poses in training snippets, flipped with the frames."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from dcpi.data import DatasetError, FolderDataset
from dcpi.geometry import rigid_flow, warp
from tests.datatrees import SH, SW


def test_folder_gt_extras_flip_consistently(tiny_synthetic):
    """Flipping keeps GT flow = rigid flow(GT depth, K, GT pose) on static pixels."""
    for flip in (0.0, 1.0):
        ds = FolderDataset(str(tiny_synthetic), "train", SH, SW, load_gt_extras=True, flip_p=flip, jitter_p=0.0)
        s = ds[0]
        assert {"depth_gt", "flow_gt", "pose_gt", "dynamic_mask"} <= set(s) and bool(s["flipped"]) == bool(flip)
        fr, valid = rigid_flow(s["depth_gt"][None], s["K"][None], s["pose_gt"][None])
        ok = valid[0, 0] & ~s["dynamic_mask"][0]
        err = (fr[0] - s["flow_gt"]).norm(dim=0)[ok]
        assert ok.float().mean() > 0.5 and err.median() < 0.01 and err.max() < 0.51, (flip, err.median(), err.max())
    plain = FolderDataset(str(tiny_synthetic), "train", SH, SW, load_gt_extras=True, augment=False)[0]
    torch.testing.assert_close(s["flow_gt"][0], -plain["flow_gt"][0].flip(-1))
    assert torch.equal(s["depth_gt"], plain["depth_gt"].flip(-1))


def test_folder_snippet_poses_warp_each_source_onto_the_target(tiny_synthetic):
    """``poses_gt``: the identity for the target, ``pose_gt`` for +1, and for -1 the inverse of
    frame t-1's pose file: warping each source with the rigid flow of (GT depth, K, its pose)
    reproduces the target on static pixels, flipped or not; frame t-1's own file (not inverted)
    does not."""
    for flip in (0.0, 1.0):
        ds = FolderDataset(str(tiny_synthetic), "train", SH, SW, load_gt_extras=True, flip_p=flip, jitter_p=0.0)
        for i in (0, len(ds) - 1):
            s = ds[i]
            ids = s["frame_ids"].tolist()
            P = s["poses_gt"]
            assert P.shape == (len(ids), 4, 4) and bool(s["flipped"]) == bool(flip)
            torch.testing.assert_close(P[ids.index(0)], torch.eye(4))
            assert torch.equal(P[ids.index(1)], s["pose_gt"])
            errs = {}
            for name, T in (("-1", P[ids.index(-1)]), ("+1", P[ids.index(1)]),
                            ("-1 not inverted", torch.linalg.inv(P[ids.index(-1)]))):
                src = s["frames"][ids.index(-1) if name.startswith("-1") else ids.index(1)]
                fr, valid = rigid_flow(s["depth_gt"][None], s["K"][None], T[None])
                warped, inb = warp(src[None], fr)
                ok = valid[0, 0] & inb[0, 0] & ~s["dynamic_mask"][0]
                assert ok.float().mean() > 0.5
                # the median: occlusion edges and resampling of the sharp texture set a floor on the mean
                errs[name] = float((warped[0] - s["frames"][ids.index(0)]).abs().mean(0)[ok].median())
            assert errs["-1"] < 0.01 and errs["+1"] < 0.01, (flip, i, errs)
            assert errs["-1 not inverted"] > 2 * errs["-1"], (flip, i, errs)


def test_folder_snippet_poses_need_frame_t_minus_1s_file(tmp_path, tiny_synthetic):
    """A missing pose file of a source frame t-1 is named at index time, not at load time."""
    import shutil

    root = tmp_path / "syn"
    shutil.copytree(tiny_synthetic, root)
    scene = sorted(p for p in (root / "training").iterdir() if p.is_dir() and (p / "pose").is_dir())[0]
    first = sorted((scene / "pose").iterdir())[0]  # frame 0: a source at -1, never a target
    first.unlink()
    with pytest.raises(DatasetError, match="missing GT") as ei:
        FolderDataset(str(root), "train", SH, SW, load_gt_extras=True)
    assert str(first) in str(ei.value)
    full = FolderDataset(str(tiny_synthetic), "train", SH, SW, load_gt_extras=True)
    # the data check's lenient index leaves out exactly the sample that needs it (target frame 1)
    from dcpi.data.base import lenient_index

    with lenient_index() as problems:
        ds = FolderDataset(str(root), "train", SH, SW, load_gt_extras=True)
    assert [p for p, _ in problems] == [str(first)]
    targets = lambda d: [(sd.name, names[0]) for sd, names, _ in d.samples]
    assert targets(ds) == [t for t in targets(full) if t != (scene.name, "000001" + Path(t[1]).suffix)]
    assert len(ds) == len(full) - 1
