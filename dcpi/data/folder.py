"""The preprocessed folder format (SC-Depth / official DCPI layout).

Covers DDAD, nuScenes, Waymo, preprocessed KITTI, DIML and the synthetic set::

    <root>/train.txt, val.txt              scene lists (also accepted in <root>/training/)
    <root>/training/<scene>/*.jpg|png      frames, sorted by name
    <root>/training/<scene>/cam.txt        3x3 K in pixels of the stored images
    <root>/training/<scene>/frame_index.txt   optional: positions of the frames to keep (SC-Depth)
    <root>/training/<scene>/leres_depth/<stem>.png   optional pseudo depth (``pseudo_depth`` arg)
    <root>/training/<scene>/depth|flow|pose|dynamic/<stem>.*   optional GT extras (synthetic)
    <root>/testing/color/*.jpg|png         test images
    <root>/testing/depth/<stem>.npy|npz    test GT: dense .npy, sparse scipy .npz or (N,3) points
    <root>/testing/mask/<stem>.png         optional dynamic mask   -> ``dynamic_mask``
    <root>/testing/sky/<stem>.png          optional sky mask       -> ``eval_mask = ~sky``
    <root>/testing/cam/<stem>.txt          optional per-image K (else testing/cam.txt)

Snippets. Without a split file (SC-Depth), the frames of a scene are its sorted images
(restricted to ``frame_index.txt`` if present) and neighbours are *positions* in that list;
targets are the frames whose neighbours all exist (the ends of a sequence are skipped). With
a split file (official DCPI, ``<scene> <frame> <side>`` lines), frames are looked up by the
integer value of their file stem and neighbours are ``frame + offset``; a missing neighbour
is an error at index build time (``allow_missing_neighbors`` restores the official fallback to
the centre frame).

GT extras (``load_gt_extras``, used by the synthetic set) are read per target frame ``t``:
``depth/<t>.npy`` (H,W) -> ``depth_gt``; ``flow/<t>.npy`` (2,H,W) flow t -> t+1 in pixels ->
``flow_gt``; ``pose/<t>.txt`` 4x4 ``T`` (target -> frame t+1 camera) -> ``pose_gt``;
``dynamic/<t>.png`` -> ``dynamic_mask``. Flow and pose are loaded only when ``stride == 1`` and
``+1`` is among ``frame_ids`` (they describe the pair (t, t+1)). When every offset is -1, 0 or +1,
``poses_gt`` (F,4,4) holds ``T`` target -> each frame of the snippet in ``frame_ids`` order: the
identity for the target, ``pose/<t>.txt`` for +1 and the inverse of ``pose/<t-1>.txt`` (frame t-1
-> t) for -1. If the stored resolution differs
from the requested one, depth and masks are resized with centre-aligned nearest neighbour and
flow is resampled the same way with its vectors scaled by the resize factors.

Bad input that does not stop a run (each is a :class:`~dcpi.data.io.DataWarning` naming the
file; the data check, ``python cli.py check``, reports each as a warning):

* a line of a split file or scene list that repeats an earlier one is dropped, the first kept
  (:func:`~dcpi.data.splits.drop_duplicate_lines`; the side column is not compared, as this
  format reads the same frame for either side);
* a scene with fewer frames than a snippet spans (``(max(frame_ids) - min(frame_ids)) * stride
  + 1``) gives no snippet: the warning names the scene, its frame count and that length;
* a ``cam.txt`` that does not fit its scene's images (a scene resized without rescaling K, see
  :func:`~dcpi.data.base.intrinsics_problem`) is used as it is, with a warning naming the file
  and the image size.

An entry of a split file or scene list that does not name a folder inside ``training/`` (test
split: ``testing/``), such as ``../../elsewhere/scene`` or an absolute path, is an error naming
the file and the line (:func:`~dcpi.data.splits.entry_outside`: lexical, so scene folders that
are symbolic links elsewhere still work). A ``data_root`` that is not a folder is an error that
says what it is (missing, or a file).
"""
from __future__ import annotations

import itertools
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from .base import SequenceDataset, TestItem, TrainItem, check_missing, index_problems, read_pseudo_depth
from .gt_extras import GTExtras
from .io import (
    IMAGE_EXTS,
    DatasetError,
    check_dir,
    check_test_gt,
    data_warning,
    list_dir,
    listing,
    rasterize_points,
    read_dense_npy,
    read_image,
    read_intrinsics_txt,
    read_mask,
    read_points_npy,
    read_sparse_npz,
    read_text_file,
)
from .splits import (
    SplitLine,
    drop_duplicate_lines,
    entry_outside,
    numbering_problems,
    read_scene_list_lines,
    read_split_file,
)

log = logging.getLogger(__name__)

__all__ = ["FolderDataset", "GT_FORMATS", "find_scene_list"]

GT_FORMATS = ("npy", "sparse_npz", "points")
_GT_EXT = {"npy": ".npy", "sparse_npz": ".npz", "points": ".npy"}


def find_scene_list(root: Path, name: str) -> Path:
    """``<root>/<name>`` or, SC-Depth style, ``<root>/training/<name>``."""
    for p in (root / name, root / "training" / name):
        if p.is_file():
            return p
    raise DatasetError(f"missing scene list {root / name} (also looked for {root / 'training' / name})")


def images_in(d: Path) -> list[str]:
    """The image files of folder ``d`` (by extension, :data:`IMAGE_EXTS`), sorted by name."""
    return sorted(n for n in list_dir(d) if os.path.splitext(n)[1].lower() in IMAGE_EXTS)


def _inside(lines: Sequence[SplitLine], base: Path, source: Path, what: str) -> list[SplitLine]:
    """The ``lines`` whose folder is inside ``base`` (:func:`~dcpi.data.splits.entry_outside`).
    The others are one :class:`DatasetError` naming ``source`` and each line; inside a lenient
    index (the data check) they are recorded and left out."""
    keep, bad = [], []
    for ln in lines:
        why = entry_outside(base, ln.folder)
        if why is None:
            keep.append(ln)
        else:
            bad.append(f"{what} {source}, line {ln.lineno}: {why}")
    if bad and not index_problems([(str(source), m) for m in bad]):
        msg = bad[0] if len(bad) == 1 else listing(f"{len(bad)} entries of {what} {source} outside {base}", bad)
        raise DatasetError(msg, source, [(str(source), m) for m in bad])
    return keep


def _stem_index(names: Sequence[str], where: Path) -> dict[int, str]:
    out: dict[int, str] = {}
    for n in names:
        stem = os.path.splitext(n)[0]
        try:
            k = int(stem)
        except ValueError:
            raise DatasetError(f"frame file {where / n} has a non-numeric name; split files need numbered frames") from None
        if k in out:
            raise DatasetError(f"two frames with number {k} in {where}: {out[k]} and {n}")
        out[k] = n
    return out


class _FolderData(SequenceDataset):
    """What :class:`FolderDataset` (train/val snippets) and :class:`FolderTestDataset` (the test
    set) share: the arguments, their checks and the layout (see the module docstring).

    Args:
        data_root: dataset root (holding ``training/`` and/or ``testing/``).
        split: ``"train"``, ``"val"`` (snippets from ``training/``) or ``"test"`` (``testing/``);
            set by the subclass.
        height, width, frame_ids, stride, num_scales, augment, flip_p, jitter_p: see
            :class:`~dcpi.data.base.SequenceDataset`.
        split_file: optional split file. train/val: ``<scene> <frame> [side]`` lines relative to
            ``training/``; test: ``<folder> <frame> [side]`` lines relative to ``testing/``
            (e.g. ``color 000123 l``). Without it: the scene list (train.txt / val.txt) for
            train/val, all of ``testing/color`` for test.
        gt_format: test GT format: ``"npy"`` (dense (H,W)), ``"sparse_npz"`` (scipy sparse, DDAD)
            or ``"points"`` ((N,3) ``x, y, depth`` at ``gt_size``, nuScenes / Waymo).
        gt_size: (H, W) of the GT. Required for ``"points"`` (the rasterised map size); for dense
            formats, if given, every GT map must have exactly this size (else only its aspect
            ratio is checked against the image).
        pseudo_depth: name of the per-scene pseudo-depth folder (e.g. ``"leres_depth"``), or None.
        use_frame_index: honour ``frame_index.txt`` in scene-list mode.
        load_gt_extras: load ``depth_gt`` / ``flow_gt`` / ``pose_gt`` / ``dynamic_mask`` for train/val.
        load_test_masks: load ``testing/mask`` (dynamic) and ``testing/sky`` (-> eval_mask) if present.
        test_intrinsics: normalised ``[fx/W, fy/H, cx/W, cy/H]`` used for test images without a
            cam file (the official code's convention); None: a nominal K with a warning.
        allow_missing_neighbors: see the module docstring. In scene-list mode a frame missing
            from a numbered scene is an error naming the scene and the frame; with this flag the
            snippets that would bridge the gap are left out instead (with a warning).
    """

    def __init__(
        self,
        data_root: str,
        split: str = "train",
        height: int = 192,
        width: int = 640,
        frame_ids: Sequence[int] = (0, -1, 1),
        stride: int = 1,
        num_scales: int = 4,
        split_file: str | None = None,
        gt_format: str = "npy",
        gt_size: Sequence[int] | None = None,
        pseudo_depth: str | None = None,
        use_frame_index: bool = True,
        load_gt_extras: bool = False,
        load_test_masks: bool = True,
        test_intrinsics: Sequence[float] | None = None,
        augment: bool | None = None,
        flip_p: float = 0.5,
        jitter_p: float = 0.5,
        allow_missing_neighbors: bool = False,
    ):
        super().__init__(split, height, width, frame_ids, stride, num_scales, augment, flip_p, jitter_p)
        if gt_format not in GT_FORMATS:
            raise ValueError(f"gt_format must be one of {GT_FORMATS}, got {gt_format!r}")
        if gt_size is not None:
            gt_size = tuple(int(v) for v in gt_size)
            if len(gt_size) != 2 or min(gt_size) < 1:
                raise ValueError(f"gt_size must be (H, W), got {gt_size}")
        if gt_format == "points" and gt_size is None and split == "test":
            raise ValueError("gt_format='points' needs gt_size=(H, W) of the full-resolution image")
        if test_intrinsics is not None and len(test_intrinsics) != 4:
            raise ValueError(f"test_intrinsics must be [fx/W, fy/H, cx/W, cy/H], got {test_intrinsics}")
        self.root = check_dir(data_root, "dataset root (data_root)")
        self.split_file = Path(split_file) if split_file else None
        self.gt_format = gt_format
        self.gt_size = gt_size
        self.pseudo_depth = pseudo_depth
        self.use_frame_index = use_frame_index
        self.load_gt_extras = load_gt_extras
        self.load_test_masks = load_test_masks
        self.test_intrinsics = list(test_intrinsics) if test_intrinsics is not None else None
        self.allow_missing_neighbors = allow_missing_neighbors
        self._warned_nominal_K = False
        self._build_index()

    def __len__(self) -> int:
        return len(self.samples)

    def _build_index(self) -> None:  # pragma: no cover - each subclass builds its own
        raise NotImplementedError


class FolderDataset(GTExtras, _FolderData):
    """Training and validation snippets of the folder layout (``split`` ``"train"`` or ``"val"``):
    the train/val sample contract of ``docs/batch.md`` (``frames``, ``frames_aug``, ``K``,
    ``K_scales``, optional ``pseudo_depth`` and GT extras). The arguments are those of
    :class:`_FolderData` without the test-only ones; the test set is :class:`FolderTestDataset`.
    """

    def __init__(self, data_root: str, split: Literal["train", "val"] = "train", *args, **kwargs):
        if split not in ("train", "val"):
            raise ValueError(f"FolderDataset holds the train/val snippets (split 'train' or 'val', got {split!r}); "
                             "the test set is FolderTestDataset")
        super().__init__(data_root, split, *args, **kwargs)

    def _build_index(self) -> None:
        self._build_train_index()

    def sample_paths(self, index: int) -> list[str]:
        d, names, _ = self.samples[index]
        return [str(d / n) for n in names]

    def _scene(self, name: str, cache: dict) -> dict | None:
        if name in cache:
            return cache[name]
        d = self.root / "training" / name
        if not d.is_dir():
            raise DatasetError(f"missing scene folder {d}")
        names = images_in(d)
        K = read_intrinsics_txt(d / "cam.txt")
        info = {"dir": d, "names": names, "K": K}
        cache[name] = info
        return info

    def _build_train_index(self) -> None:
        cache: dict = {}
        samples: list = []  # (scene_dir, [names...], K)
        missing, missing_nb = [], []
        if self.split_file is None:
            list_path = find_scene_list(self.root, "train.txt" if self.split == "train" else "val.txt")
            self.scene_list = list_path
            problems: list[tuple[str, str]] = []  # (path, message), reported together
            bridged: list[str] = []
            entries = _inside(read_scene_list_lines(list_path), self.root / "training", list_path, "scene list")
            for name in [ln.folder for ln in drop_duplicate_lines(entries, list_path, "scene list")]:
                try:
                    samples += self._scene_snippets(name, cache, bridged)
                except DatasetError as e:
                    problems += e.problems or [(e.path or str(self.root / "training" / name), str(e))]
            if problems and not index_problems(problems):
                msgs = [m for _, m in problems]
                raise DatasetError(listing(f"{len(msgs)} problem(s) in the scenes of {list_path}", msgs),
                                   problems[0][0], problems)
            if bridged and self.allow_missing_neighbors:  # (otherwise the gap itself was reported)
                log.warning("%d snippet(s) of %s left out because they would bridge a missing frame, e.g. %s",
                            len(bridged), list_path, bridged[0])
            if not samples and not problems:
                raise DatasetError(f"no training snippets from scene list {list_path} (empty scenes or too few frames)",
                                   list_path)
        else:
            lines = _inside(read_split_file(self.split_file), self.root / "training", self.split_file, "split file")
            lines = drop_duplicate_lines(lines, self.split_file, ignore_side=True)
            stems: dict = {}
            for ln in lines:
                if ln.frame is None:
                    raise DatasetError(f"split file {self.split_file}, line {ln.lineno}: no frame number")
                try:
                    sc = self._scene(ln.folder, cache)
                except DatasetError as e:
                    if not index_problems([(e.path or str(self.root / "training" / ln.folder), str(e))]):
                        raise
                    cache[ln.folder] = None
                    continue
                if sc is None:
                    continue
                if ln.folder not in stems:
                    stems[ln.folder] = _stem_index(sc["names"], sc["dir"])
                idx = stems[ln.folder]
                # name missing files like the scene's existing ones (zero padding, extension)
                stem0, ext = os.path.splitext(sc["names"][0]) if sc["names"] else (ln.frame_str or "", ".jpg")
                width = len(stem0)
                picked = []
                for o in self.offsets:
                    nm = idx.get(ln.frame + o)
                    if nm is None:
                        want = sc["dir"] / f"{ln.frame + o:0{width}d}{ext}"
                        if o == 0:
                            missing.append(f"{want} (line {ln.lineno})")
                        else:
                            missing_nb.append(f"{want} (offset {o} of line {ln.lineno})")
                    picked.append(nm)
                if picked[0] is not None and None in picked and self.allow_missing_neighbors:
                    picked = [p if p is not None else picked[0] for p in picked]
                samples.append((sc["dir"], picked, sc["K"]))
            check_missing(f"split file {self.split_file}", missing, missing_nb, self.allow_missing_neighbors)
            samples = [smp for smp in samples if None not in smp[1]]  # lenient index only (check_missing)
        self.samples = samples
        self._want_pair_gt = self.stride == 1 and 1 in self.frame_ids
        self._want_snippet_poses = self._want_pair_gt and set(self.offsets) <= {-1, 0, 1}
        self._extra_kinds = self._check_extras() if self.load_gt_extras else set()

    def _scene_snippets(self, name: str, cache: dict, bridged: list) -> list:
        """Scene-list mode: the snippets of one scene (its sorted frames, or those of
        ``frame_index.txt``); a frame missing from its numbering is an error (see the class)."""
        sc = self._scene(name, cache)
        names = sc["names"]
        nums, problems = numbering_problems(names, sc["dir"])
        fi = sc["dir"] / "frame_index.txt"
        use_fi = self.use_frame_index and fi.is_file()
        gaps = [p for p in problems if " missing between " in p]
        if problems and (len(gaps) < len(problems) or not self.allow_missing_neighbors):
            hint = (f" (the positions in {fi} may no longer point at the frames they were written for; restore "
                    "the frame, or pass allow_missing_neighbors=True to use frame_index.txt as it is)" if use_fi else
                    " (a snippet would pair frames that are not neighbours; restore the frame, or pass "
                    "allow_missing_neighbors=True to leave those snippets out)")
            problems = [p + hint if p in gaps else p for p in problems]
            # a lenient index (the data check) goes on without the snippets that bridge a gap
            if not index_problems([(str(sc["dir"]), p) for p in problems]):
                raise DatasetError(problems[0], sc["dir"], [(str(sc["dir"]), p) for p in problems])
        if gaps and use_fi:
            log.warning("%s; using %s as it is (allow_missing_neighbors)", gaps[0], fi)
        if use_fi:
            try:
                keep = [int(float(t)) for t in read_text_file(fi, "frame index").split()]
            except ValueError:
                raise DatasetError(f"malformed frame index file {fi}: non-integer entry", fi) from None
            bad = [k for k in keep if not 0 <= k < len(names)]
            if bad:
                raise DatasetError(f"frame index file {fi} lists position(s) {bad[:5]} outside 0..{len(names) - 1}", fi)
            names = [names[k] for k in keep]
            nums = None  # positions in the kept list are the neighbours (SC-Depth)
        lo, hi = min(self.offsets), max(self.offsets)
        n = len(names)
        if n < hi - lo + 1:
            counted = f" listed in {fi}" if use_fi else ""
            data_warning(f"scene {sc['dir']} has {n} frame(s){counted}, fewer than the {hi - lo + 1} a snippet spans "
                         f"(frame_ids {self.frame_ids}, stride {self.stride}); the scene is left out", sc["dir"])
            return []
        out = []
        step = (min(b - a for a, b in itertools.pairwise(nums)) if nums is not None and len(nums) > 1 else None)
        for i in range(-lo, n - hi):
            if step is not None and any(nums[i + o] != nums[i] + o * step for o in self.offsets):
                bridged.append(str(sc["dir"] / names[i]))
                continue
            out.append((sc["dir"], [names[i + o] for o in self.offsets], sc["K"]))
        return out

    def _load_train(self, index: int) -> TrainItem:
        d, names, K = self.samples[index]
        paths = [d / n for n in names]
        item = TrainItem(images=[read_image(p) for p in paths], K=K, paths=[str(p) for p in paths],
                         K_path=str(d / "cam.txt"))
        stem = os.path.splitext(names[0])[0]
        if self.pseudo_depth:
            item.pseudo_depth = read_pseudo_depth(d / self.pseudo_depth / f"{stem}.png")
        if self.load_gt_extras:
            self._load_extras(item, d, stem)
        return item


class FolderTestDataset(_FolderData):
    """The test set of the folder layout (``testing/``): the test sample contract of
    ``docs/batch.md`` (``image``, ``depth_gt`` at the GT's resolution, optional ``eval_mask`` /
    ``dynamic_mask``, ``K``). Arguments as :class:`_FolderData` (without ``split``)."""

    def __init__(self, data_root: str, height: int = 192, width: int = 640, *args, **kwargs):
        super().__init__(data_root, "test", height, width, *args, **kwargs)

    def _build_index(self) -> None:
        self._build_test_index()

    def sample_paths(self, index: int) -> list[str]:
        rec = self.samples[index]
        return [str(rec["image"]), str(rec["depth"])]

    def _build_test_index(self) -> None:
        test = self.root / "testing"
        if self.split_file is None:
            color = test / "color"
            entries = [(color, n) for n in images_in(color)]
            if not entries:
                raise DatasetError(f"empty test set: no images in {color}")
        else:
            lines = _inside(read_split_file(self.split_file), test, self.split_file, "split file")
            lines = drop_duplicate_lines(lines, self.split_file, ignore_side=True)
            entries, missing, idx_cache = [], [], {}
            for ln in lines:
                d = test / ln.folder
                if ln.folder not in idx_cache:
                    idx_cache[ln.folder] = _stem_index(images_in(d), d)
                nm = idx_cache[ln.folder].get(ln.frame) if ln.frame is not None else None
                if nm is None:
                    missing.append(f"{d / (ln.frame_str or '?')}.* ({self.split_file}:{ln.lineno})")
                entries.append((d, nm))
            if missing and not index_problems([(m.split(" (")[0], f"missing test image {m}") for m in missing]):
                raise DatasetError(listing(f"{len(missing)} missing test image(s) for split file {self.split_file}", missing))
            entries = [(d, nm) for d, nm in entries if nm is not None]
        depth_dir = test / "depth"
        ext = _GT_EXT[self.gt_format]
        depth_names = set(list_dir(depth_dir))
        sub = {k: (set(list_dir(test / k)) if (test / k).is_dir() else None) for k in ("mask", "sky", "cam")}
        missing = []
        samples = []
        for d, nm in entries:
            stem = os.path.splitext(nm)[0]
            if stem + ext not in depth_names:
                missing.append(str(depth_dir / (stem + ext)))
            rec = {"image": d / nm, "depth": depth_dir / (stem + ext), "stem": stem}
            for k in ("mask", "sky"):
                if self.load_test_masks and sub[k] is not None and stem + ".png" in sub[k]:
                    rec[k] = test / k / (stem + ".png")
            if sub["cam"] is not None and stem + ".txt" in sub["cam"]:
                rec["cam"] = test / "cam" / (stem + ".txt")
            samples.append(rec)
        if missing:
            if not index_problems([(m, f"missing test GT file {m}") for m in missing]):
                raise DatasetError(listing(f"{len(missing)} missing test GT file(s) in {depth_dir}", missing))
            gone = set(missing)
            samples = [r for r in samples if str(r["depth"]) not in gone]
        self.samples = samples
        self._test_cam = test / "cam.txt" if (test / "cam.txt").is_file() else None

    def _test_K_path(self, rec: dict) -> Path | None:
        """The file the test image's K is read from (None: test_intrinsics or a nominal K)."""
        return rec.get("cam", self._test_cam)

    def _test_K(self, rec: dict, hw: tuple) -> np.ndarray:
        src = self._test_K_path(rec)
        if src is not None:
            return read_intrinsics_txt(src)
        h, w = hw
        if self.test_intrinsics is not None:
            fx, fy, cx, cy = self.test_intrinsics
            return np.array([[fx * w, 0, cx * w], [0, fy * h, cy * h], [0, 0, 1]], np.float32)
        if not self._warned_nominal_K:
            data_warning(
                f"no intrinsics for the test images of {self.root} (testing/cam/, testing/cam.txt or "
                "test_intrinsics); using a nominal K (f = image width, centred principal point)", self.root / "testing",
            )
            self._warned_nominal_K = True
        return np.array([[w, 0, (w - 1) / 2], [0, w, (h - 1) / 2], [0, 0, 1]], np.float32)

    def _load_test(self, index: int) -> TestItem:
        rec = self.samples[index]
        image = read_image(rec["image"])
        hw = image.shape[:2]
        if self.gt_format == "npy":
            depth = read_dense_npy(rec["depth"], self.gt_size, hw)
        elif self.gt_format == "sparse_npz":
            depth = read_sparse_npz(rec["depth"], self.gt_size, hw)
        else:
            depth = rasterize_points(read_points_npy(rec["depth"]), *self.gt_size)
        check_test_gt(depth, rec["depth"])
        src = self._test_K_path(rec)
        item = TestItem(image=image, K=self._test_K(rec, hw), depth_gt=depth, path=str(rec["image"]),
                        K_path=str(src) if src is not None else None)
        if "mask" in rec:
            item.dynamic_mask = read_mask(rec["mask"])
        if "sky" in rec:
            item.eval_mask = ~read_mask(rec["sky"])
        return item
