"""The synthetic set's GT extras of the folder format, per training sample (``load_gt_extras``):
which kinds every scene has and that each frame has its file (at index time), and their
loading (``depth_gt``, ``dynamic_mask``, ``flow_gt``, ``pose_gt``, ``poses_gt``). The layout and
the conventions are in :mod:`dcpi.data.folder`'s docstring."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .base import TrainItem, index_problems
from .io import DatasetError, list_dir, listing, read_dense_npy, read_mask, read_pose_txt


def read_flow_npy(path) -> np.ndarray:
    """A GT flow file of the folder format (``flow/<frame>.npy``): float32 (2,H,W), finite; any
    other content is a :class:`DatasetError` naming the file."""
    p = Path(path)
    try:
        f = np.load(p, allow_pickle=False)
    except FileNotFoundError:
        raise DatasetError(f"missing flow file {p}", p) from None
    except (ValueError, OSError, EOFError) as e:
        raise DatasetError(f"cannot read flow file {p}: {e}", p) from None
    if f.ndim != 3 or f.shape[0] != 2:
        raise DatasetError(f"flow file {p} must have shape (2,H,W), got {f.shape}", p)
    if not np.all(np.isfinite(f)):
        raise DatasetError(f"flow file {p}: {int(np.count_nonzero(~np.isfinite(f)))} NaN/inf value(s)", p)
    return f.astype(np.float32)

class GTExtras:
    """Mixed into :class:`dcpi.data.folder.FolderDataset`: it uses the dataset's ``samples``,
    ``offsets``, ``root``, ``_want_pair_gt``, ``_want_snippet_poses`` and ``_extra_kinds``."""

    def _check_extras(self) -> set:
        """GT extras (depth, dynamic, flow, pose): which kinds every scene has, each for every
        target frame that needs it (and, for ``poses_gt``, frame t-1's pose file); a scene without a
        kind the others have, or a frame without its file, is an error listing every such file."""
        kinds = {"depth": ".npy", "dynamic": ".png"}
        if self._want_pair_gt:
            kinds.update(flow=".npy", pose=".txt")
        scenes: dict = {}
        prev = self.offsets.index(-1) if self._want_snippet_poses and -1 in self.offsets else None
        pose_stems: dict = {}  # poses_gt also reads frame t-1's pose file
        for d, names, _ in self.samples:
            scenes.setdefault(d, set()).add(os.path.splitext(names[0])[0])
            if prev is not None:
                pose_stems.setdefault(d, set()).add(os.path.splitext(names[prev])[0])
        present = {d: {k for k in kinds if (d / k).is_dir()} for d in scenes}
        common = set.intersection(*present.values()) if present else set()
        every = set.union(*present.values()) if present else set()
        problems = []
        for d, have in present.items():
            for k in sorted(every - have):
                problems.append((str(d / k), f"missing GT folder {d / k} (other scenes have {k}/)"))
            for k in sorted(have & common):
                listed = set(list_dir(d / k))
                for stem in sorted(scenes[d] | (pose_stems.get(d, set()) if k == "pose" else set())):
                    if stem + kinds[k] not in listed:
                        f = d / k / (stem + kinds[k])
                        problems.append((str(f), f"missing GT file {f}"))
        if problems:
            if not index_problems(problems):
                msgs = [m for _, m in problems]
                raise DatasetError(listing(f"{len(msgs)} missing GT extra(s) for {self.root}", msgs), problems[0][0],
                                   problems)
            # "<scene>/<frame stem>" of a problem file "<scene>/<kind>/<frame stem>.<ext>"
            frame = lambda p: f"{os.path.dirname(os.path.dirname(p))}/{os.path.splitext(os.path.basename(p))[0]}"
            broken = {frame(p) for p, _ in problems}
            # a sample needs its target's files, and with poses_gt frame t-1's pose file too
            broken_pose = {frame(p) for p, _ in problems if os.path.basename(os.path.dirname(p)) == "pose"}
            stem = lambda smp, j: f"{smp[0]}/{os.path.splitext(smp[1][j])[0]}"
            self.samples = [smp for smp in self.samples if stem(smp, 0) not in broken
                            and (prev is None or stem(smp, prev) not in broken_pose)]
        return common

    def _load_extras(self, item: TrainItem, d: Path, stem: str) -> None:
        src_hw = item.images[0].shape[:2]
        kinds = self._extra_kinds
        if "depth" in kinds:
            item.depth_gt = read_dense_npy(d / "depth" / f"{stem}.npy", ref_hw=src_hw)
        if "dynamic" in kinds:
            item.dynamic_mask = read_mask(d / "dynamic" / f"{stem}.png")
        if "flow" in kinds:
            item.flow_gt = read_flow_npy(d / "flow" / f"{stem}.npy")
        if "pose" in kinds:
            item.pose_gt = read_pose_txt(d / "pose" / f"{stem}.txt")
            if self._want_snippet_poses:
                item.poses_gt = np.stack([self._snippet_pose(d, item, o) for o in self.offsets])

    def _snippet_pose(self, d: Path, item: TrainItem, offset: int) -> np.ndarray:
        """``T`` target -> the frame at ``offset`` (-1, 0 or +1) of the snippet."""
        if offset == 0:
            return np.eye(4)
        if offset == 1:
            return item.pose_gt
        prev = os.path.splitext(os.path.basename(item.paths[self.offsets.index(-1)]))[0]
        path = d / "pose" / f"{prev}.txt"
        T = read_pose_txt(path)  # frame t-1 -> t
        try:
            return np.linalg.inv(T)
        except np.linalg.LinAlgError:
            raise DatasetError(f"pose file {path} is not invertible", path) from None
