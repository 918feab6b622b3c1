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

What the datasets of the folder format do with the lines (the readers themselves return every
line as written):

* :func:`drop_duplicate_lines`: a line that names the same frame as an earlier line (the same
  folder after ``os.path.normpath``, the same frame number, zero padding aside, and the same
  side unless the format ignores it) is dropped, with one :class:`~dcpi.data.io.DataWarning`
  per file that names the file and both line numbers of each duplicate. Kept, it would count
  that frame (or that whole scene, in a scene list) twice per epoch. The first line is kept, so
  the order of the rest is unchanged.
* :func:`entry_outside`: every entry must name a folder inside the folder it is relative to
  (``training/`` or ``testing/``). The test is lexical (``os.path.normpath``, no symbolic link is
  followed), so ``../elsewhere/scene`` and absolute paths are refused while scene folders that
  are symbolic links to another disk still work.
"""
from __future__ import annotations

import itertools
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from .io import DatasetError, data_warning, listing, read_text_file

__all__ = ["SplitLine", "read_split_file", "read_scene_list", "read_scene_list_lines", "drop_duplicate_lines",
           "entry_outside", "numbering_problems", "SIDE_TO_CAM"]

#: Monodepth2's side map: left = image_02, right = image_03.
SIDE_TO_CAM = {"l": 2, "r": 3, "2": 2, "3": 3}


@dataclass(frozen=True)
class SplitLine:
    """One split-file line. ``frame``/``side`` are None when the file has fewer columns."""

    folder: str
    frame: int | None = None
    side: str | None = None
    frame_str: str | None = None
    lineno: int = 0

    @property
    def cam(self) -> int:
        """KITTI camera index (2 = left, 3 = right; 2 when the line has no side)."""
        return SIDE_TO_CAM[self.side] if self.side is not None else 2


def read_split_file(path: str | os.PathLike, columns: int | None = None) -> list[SplitLine]:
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
    ncols_seen: int | None = None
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


def read_scene_list_lines(path: str | os.PathLike) -> list[SplitLine]:
    """SC-Depth ``train.txt`` / ``val.txt`` as :class:`SplitLine` records (``folder`` and
    ``lineno``; blank lines skipped), for messages that name the line."""
    p = Path(path)
    text = read_text_file(p, "scene list")
    scenes = [SplitLine(ln.strip(), lineno=k) for k, ln in enumerate(text.splitlines(), 1) if ln.strip()]
    if not scenes:
        raise DatasetError(f"empty scene list {p}: no scenes")
    return scenes


def read_scene_list(path: str | os.PathLike) -> list[str]:
    """SC-Depth ``train.txt`` / ``val.txt``: one scene folder name per line (blank lines skipped)."""
    return [ln.folder for ln in read_scene_list_lines(path)]


def _line_text(ln: SplitLine) -> str:
    return " ".join(t for t in (ln.folder, ln.frame_str, ln.side) if t is not None)


def drop_duplicate_lines(lines: Sequence[SplitLine], path: str | os.PathLike, what: str = "split file",
                         ignore_side: bool = False) -> list[SplitLine]:
    """``lines`` without the lines that repeat an earlier one (see the module docstring), with a
    :class:`~dcpi.data.io.DataWarning` naming ``path`` and both line numbers of each duplicate.

    Two lines are the same when their folders are equal after ``os.path.normpath``, their frame
    numbers are equal as integers and their sides name one camera (``l`` = ``2``); with
    ``ignore_side`` (a format that reads the same frame for either side) the side is not compared.
    """
    first: dict = {}
    out: list[SplitLine] = []
    dups: list[str] = []
    for ln in lines:
        side = None if ignore_side or ln.side is None else SIDE_TO_CAM[ln.side]
        key = (os.path.normpath(ln.folder), ln.frame, side)
        if key in first:
            k = first[key]
            dups.append(f"line {ln.lineno} ({_line_text(ln)!r}) repeats line {k.lineno} ({_line_text(k)!r})")
            continue
        first[key] = ln
        out.append(ln)
    if dups:
        data_warning(listing(f"{what} {path}: {len(dups)} duplicate line(s) dropped (each frame is used once, "
                             "at its first line)", dups), path)
    return out


def entry_outside(base: str | os.PathLike, entry: str) -> str | None:
    """Why the split-file / scene-list ``entry`` (a folder relative to ``base``) does not name a
    folder inside ``base``, or None when it does. Lexical (``os.path.normpath``): symbolic links
    are not followed, so a scene folder that links elsewhere is inside."""
    b = os.path.normpath(os.path.abspath(base))
    if os.path.isabs(entry):
        return f"{entry!r} is an absolute path; entries must be folders relative to {b}"
    p = os.path.normpath(os.path.join(b, entry))
    if p == b:
        return f"{entry!r} names {b} itself, not a folder inside it"
    if os.path.commonpath([b, p]) != b:
        return f"{entry!r} resolves to {p}, outside {b}; entries must be folders inside it"
    return None


def numbering_problems(names: Sequence[str], where: Path) -> tuple[list[int] | None, list[str]]:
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
    diffs = [b - a for a, b in itertools.pairwise(nums)]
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
