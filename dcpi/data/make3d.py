"""Make3D Test134, for zero-shot evaluation.

Layout (``data_root``)::

    Test134/img-<name>.jpg                     1704 (W) x 2272 (H) images
    Gridlaserdata/depth_sph_corr-<name>.mat    ``Position3DGrid`` (55,305,4); channel 3 = depth (m)

The split file (``splits/make3d/test_files.txt``, 134 lines) lists the ``<name>`` parts, e.g.
``060705-17.10.14-p-049t000``; without it every ``Test134/img-*.jpg`` is used, sorted.

As in Monodepth2 (issue #392) and the official DCPI ``Make3DDataset``, the network sees the
2:1 (W:H) centre crop of the image (rows 710:1562 of 2272, all 1704 columns), resized to
(height, width). ``depth_gt`` is the full 55x305 laser grid; the evaluation protocol
(``dcpi.eval.protocols``, ``make3d``: ``pred_covers_crop``) crops it the same way (rows 17:38).
Make3D has no calibration: ``K`` is nominal (focal length = crop width, centred principal
point) and must not be used for metric geometry.
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .base import SequenceDataset, TestItem, index_problems
from .io import DatasetError, check_test_gt, list_dir, listing, read_image, warn_nonfinite
from .splits import read_split_file

__all__ = ["Make3DDataset", "read_make3d_depth", "MAKE3D_GT_SIZE"]

#: (rows, cols) of ``Position3DGrid[:, :, 3]``.
MAKE3D_GT_SIZE = (55, 305)


def read_make3d_depth(path: os.PathLike | str, gt_size: Sequence[int] | None = MAKE3D_GT_SIZE) -> np.ndarray:
    """``Position3DGrid[:, :, 3]`` of a Make3D ``.mat`` file as (55,305) float32."""
    from scipy.io import loadmat

    try:
        mat = loadmat(os.fspath(path))
    except FileNotFoundError:
        raise DatasetError(f"missing Make3D depth file {path}") from None
    except (ValueError, OSError, TypeError) as e:
        raise DatasetError(f"cannot read Make3D depth file {path}: {e}") from None
    if "Position3DGrid" not in mat:
        raise DatasetError(f"Make3D depth file {path} has no 'Position3DGrid' variable")
    g = np.asarray(mat["Position3DGrid"])
    if g.ndim != 3 or g.shape[2] < 4:
        raise DatasetError(f"Make3D depth file {path}: Position3DGrid must be (H,W,4), got {g.shape}")
    d = g[:, :, 3].astype(np.float32)
    if gt_size is not None and d.shape != tuple(gt_size):
        raise DatasetError(f"Make3D depth file {path} has size {d.shape[0]}x{d.shape[1]}, expected {gt_size[0]}x{gt_size[1]}")
    return d


def _centre_crop_2to1(h: int, w: int) -> tuple[int, int, int, int]:
    from .crops import make3d_crop_box

    return make3d_crop_box(h, w)


class Make3DDataset(SequenceDataset):
    """Make3D Test134 test samples (``image``, ``depth_gt`` (1,55,305), ``K``, ``index``).

    Args:
        data_root: folder holding ``Test134/`` and ``Gridlaserdata/``.
        split_file: optional list of names (``splits/make3d/test_files.txt``).
        height, width: network input size.
        crop: feed the 2:1 centre crop (the standard protocol); False feeds the whole image.
        gt_size: expected GT grid size (None: no check).
    """

    def __init__(
        self,
        data_root: str,
        split_file: str | None = None,
        height: int = 192,
        width: int = 640,
        crop: bool = True,
        gt_size: Sequence[int] | None = MAKE3D_GT_SIZE,
    ):
        super().__init__("test", height, width)
        self.root = Path(data_root)
        self.crop = crop
        self.gt_size = tuple(gt_size) if gt_size is not None else None
        img_dir, gt_dir = self.root / "Test134", self.root / "Gridlaserdata"
        img_names = set(list_dir(img_dir))
        gt_names = set(list_dir(gt_dir))
        if split_file is not None:
            names = [ln.folder for ln in read_split_file(split_file, columns=1)]
        else:
            names = sorted(n[4:-4] for n in img_names if n.startswith("img-") and n.lower().endswith(".jpg"))
            if not names:
                raise DatasetError(f"empty Make3D test set: no img-*.jpg in {img_dir}")
        missing = []
        for n in names:
            if f"img-{n}.jpg" not in img_names:
                missing.append(str(img_dir / f"img-{n}.jpg"))
            if f"depth_sph_corr-{n}.mat" not in gt_names:
                missing.append(str(gt_dir / f"depth_sph_corr-{n}.mat"))
        if missing:
            if not index_problems([(m, f"missing Make3D file {m}") for m in missing]):
                raise DatasetError(listing(f"{len(missing)} missing Make3D file(s)", missing))
            gone = set(missing)
            names = [n for n in names if str(img_dir / f"img-{n}.jpg") not in gone
                     and str(gt_dir / f"depth_sph_corr-{n}.mat") not in gone]
        self.names = names
        self.samples = [(img_dir / f"img-{n}.jpg", gt_dir / f"depth_sph_corr-{n}.mat") for n in names]

    def __len__(self) -> int:
        return len(self.samples)

    def _load_test(self, index: int) -> TestItem:
        img_path, gt_path = self.samples[index]
        image = read_image(img_path)
        if self.crop:
            t, b, l, r = _centre_crop_2to1(*image.shape[:2])
            image = np.ascontiguousarray(image[t:b, l:r])
        h, w = image.shape[:2]
        K = np.array([[w, 0, (w - 1) / 2], [0, w, (h - 1) / 2], [0, 0, 1]], np.float32)
        depth = check_test_gt(warn_nonfinite(read_make3d_depth(gt_path, self.gt_size), gt_path), gt_path)
        return TestItem(image=image, K=K, depth_gt=depth, path=str(img_path))

    def sample_paths(self, index: int) -> list[str]:
        return [str(p) for p in self.samples[index]]
