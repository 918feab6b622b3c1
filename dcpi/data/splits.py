"""Split-file parsing (Monodepth2 / official DCPI formats) and scene lists (SC-Depth format).

Formats found in the public split files (``shared/data/splits``):

* 3 columns ``<folder> <frame> <side>`` -- eigen, eigen_zhou, eigen_benchmark, eigen_zhou_pp, ddad,
  nuscenes (train/val/test), waymo (val/test), diml. ``side`` is ``l`` or ``r`` (``2``/``3`` are
  accepted too, as Monodepth2 does). The frame number is zero-padded in some files
  (``0000000069``, ``000123``, ``0001``) and not in others (``69``); it is parsed as an int and
  the original text is kept in ``frame_str``.
* 2 columns ``<folder> <frame>`` -- nuscenes/test_mask_files, nuscenes_dayclear, waymo/test_mask_files.
* 1 column ``<name>`` -- make3d/test_files (image/depth base names).

Windows line endings, trailing blanks, blank lines and a byte-order mark (UTF-8 or UTF-16) are
tolerated; anything else is a :class:`~dcpi.data.io.DatasetError` naming the file and line.

:func:`numbering_problems` checks the frame numbering of a scene's sorted image names (gaps,
duplicates, names that do not sort numerically).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence, Union

from .io import DatasetError, read_text_file

__all__ = ["SplitLine", "read_split_file", "read_scene_list", "numbering_problems", "SIDE_TO_CAM"]

#: Monodepth2's side map: left = image_02, right = image_03.
SIDE_TO_CAM = {"l": 2, "r": 3, "2": 2, "3": 3}


@dataclass(frozen=True)
class SplitLine:
    """One split-file line. ``frame``/``side`` are None when the file has fewer columns."""

    folder: str
    frame: Optional[int] = None
    side: Optional[str] = None
    frame_str: Optional[str] = None
    lineno: int = 0

    @property
    def cam(self) -> int:
        """KITTI camera index (2 = left, 3 = right; 2 when the line has no side)."""
        return SIDE_TO_CAM[self.side] if self.side is not None else 2


def read_split_file(path: Union[str, os.PathLike], columns: Optional[int] = None) -> list[SplitLine]:
    """Parse a split file into :class:`SplitLine` records (in file order).

    Args:
        path: the split file.
        columns: if given, every line must have exactly this many columns.

    Raises :class:`DatasetError` (naming the file) for a missing or empty file, a line with more
    than 3 columns, a non-integer frame, an unknown side or mixed column counts.
    """
    p = Path(path)
    text = read_text_file(p, "split")
    out: list[SplitLine] = []
    ncols_seen: Optional[int] = None
    for lineno, raw in enumerate(text.splitlines(), 1):
        toks = raw.split()
        if not toks:
            continue
        n = len(toks)
        if n > 3 or (columns is not None and n != columns):
            want = f"{columns}" if columns is not None else "1 to 3"
            raise DatasetError(f"malformed split file {p}, line {lineno}: expected {want} columns, got {raw!r}")
        if ncols_seen is None:
            ncols_seen = n
        elif n != ncols_seen:
            raise DatasetError(
                f"malformed split file {p}, line {lineno}: {n} columns where earlier lines have {ncols_seen}"
            )
        frame = side = frame_str = None
        if n >= 2:
            frame_str = toks[1]
            try:
                frame = int(frame_str)
            except ValueError:
                raise DatasetError(f"malformed split file {p}, line {lineno}: frame {frame_str!r} is not an integer") from None
        if n == 3:
            side = toks[2]
            if side not in SIDE_TO_CAM:
                raise DatasetError(f"malformed split file {p}, line {lineno}: side {side!r} is not one of l, r, 2, 3")
        out.append(SplitLine(toks[0], frame, side, frame_str, lineno))
    if not out:
        raise DatasetError(f"empty split file {p}: no lines")
    return out


def read_scene_list(path: Union[str, os.PathLike]) -> list[str]:
    """SC-Depth ``train.txt`` / ``val.txt``: one scene folder name per line (blank lines skipped)."""
    p = Path(path)
    text = read_text_file(p, "scene list")
    scenes = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not scenes:
        raise DatasetError(f"empty scene list {p}: no scenes")
    return scenes


def numbering_problems(names: Sequence[str], where: Path) -> tuple[Optional[list[int]], list[str]]:
    """The frame numbers of a scene's sorted image names and what is wrong with them.

    Returns ``(numbers, problems)``. ``numbers`` is None when the stems are not all integers or
    are not regularly numbered (e.g. timestamps): then nothing can be checked. Otherwise the
    step is the smallest difference, and ``problems`` names every missing frame (a difference
    that is a multiple of the step), two files with one number, and names that do not sort in
    numeric order (not zero-padded).
    """
    nums: list[int] = []
    for n in names:
        try:
            nums.append(int(os.path.splitext(n)[0]))
        except ValueError:
            return None, []
    problems: list[str] = []
    order = sorted(range(len(nums)), key=lambda k: nums[k])
    if order != list(range(len(nums))):
        k = next(k for k in range(1, len(nums)) if nums[k] < nums[k - 1])
        problems.append(f"frame names in {where} do not sort in numeric order ({names[k - 1]} sorts before "
                        f"{names[k]}): zero-pad the file names")
        return None, problems
    diffs = [b - a for a, b in zip(nums, nums[1:])]
    for k, d in enumerate(diffs):
        if d == 0:
            problems.append(f"two frames with number {nums[k]} in {where}: {names[k]} and {names[k + 1]}")
    pos = [d for d in diffs if d > 0]
    if not pos:
        return nums, problems
    step = min(pos)
    if any(d % step for d in pos) or sum(d == step for d in pos) < 0.5 * len(pos):
        return None, problems  # not a regular numbering (timestamps?): no gap check
    stem0, ext = os.path.splitext(names[0])
    width = len(stem0)
    for k, d in enumerate(diffs):
        if d > step:
            gone = list(range(nums[k] + step, nums[k + 1], step))
            shown = ", ".join(f"{g:0{width}d}{ext}" for g in gone[:3]) + (f", ... ({len(gone)} frames)" if len(gone) > 3 else "")
            problems.append(f"scene {where}: frame(s) {shown} missing between {names[k]} and {names[k + 1]}")
    return nums, problems
