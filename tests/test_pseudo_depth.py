"""Pseudo depth made from the synthetic GT by the documented error model (dcpi/data/pseudo_depth.py)."""
import numpy as np
import pytest

from dcpi.data.pseudo_depth import PseudoDepthModel, affine_fit_residual, pseudo_depth_from_gt, write_pseudo_depth


def _step_depth(H=48, W=96):
    """A slanted ground-like ramp with a box in front: one sharp depth edge at column 48."""
    v = np.arange(H, dtype=np.float64)[:, None]
    depth = np.broadcast_to(60.0 / (1.0 + v / 4.0), (H, W)).copy()
    depth[10:40, 48:80] = 4.0
    return depth


def test_without_blur_and_distortion_it_is_exactly_affine_in_inverse_depth():
    depth = _step_depth()
    model = PseudoDepthModel(edge_blur_px=0.0, distortion=0.0)
    pseudo = pseudo_depth_from_gt(depth, np.random.default_rng(0), model)
    assert affine_fit_residual(pseudo, depth) < 1e-6
    # but it is not the GT up to one global scale: the shift in inverse depth bends the ratio
    ratio = pseudo / depth
    assert ratio.max() / ratio.min() > 1.05


def test_error_model_blurs_edges_distorts_smoothly_and_varies_scale_per_image():
    depth = _step_depth()
    rng = np.random.default_rng(1)
    a = pseudo_depth_from_gt(depth, rng)
    b = pseudo_depth_from_gt(depth, rng)
    # a residual error that an affine fit cannot remove, but a usable depth (few % to ~30 %)
    res = affine_fit_residual(a, depth)
    assert 0.005 < res < 0.3
    # the sharp GT edge at column 48 is spread over a few pixels
    row = 1.0 / a[25].astype(np.float64)
    gt_row = 1.0 / depth[25]
    jump = abs(gt_row[48] - gt_row[47])
    steps = np.abs(np.diff(row[40:56]))
    assert steps.max() < 0.7 * jump * (row[50] - row[45]) / (gt_row[50] - gt_row[45])
    assert (steps > 0.05 * steps.max()).sum() >= 3
    # per-image scale: two draws of the same depth differ by more than a few percent
    assert abs(np.log(np.median(a) / np.median(b))) > 0.01
    # order is kept almost everywhere (a monotone-ish degradation)
    near, far = depth < 10, depth > 20
    assert np.median(a[near]) < np.median(a[far])


def test_invalid_depth_is_an_error():
    d = _step_depth()
    d[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite positive"):
        pseudo_depth_from_gt(d, np.random.default_rng(0))
    with pytest.raises(ValueError, match="invalid"):
        PseudoDepthModel(shift=1.5)


def test_written_pngs_load_through_the_folder_dataset(tiny_synthetic, tmp_path):
    import shutil

    from dcpi.data import SyntheticDataModule

    root = tmp_path / "syn"
    shutil.copytree(tiny_synthetic, root)  # the session's set (5 frames a scene), copied: PNGs are written into it
    n = write_pseudo_depth(root, seed=3)
    assert n == 5 + 5  # the train and val scenes
    assert write_pseudo_depth(root, seed=3) == 0  # idempotent
    dm = SyntheticDataModule(str(root), batch_size=2, num_workers=0, pseudo_depth="leres_depth")
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    pd, gt = batch["pseudo_depth"], batch["depth_gt"]
    assert pd.shape == gt.shape and (pd > 0).all()
    # per image, the pseudo depth follows the GT's order (rank correlation on non-sky pixels)
    for i in range(pd.shape[0]):
        m = (gt[i] < 100).numpy()
        x, y = pd[i].numpy()[m], gt[i].numpy()[m]
        rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
        assert np.corrcoef(rx, ry)[0, 1] > 0.8
    assert write_pseudo_depth(root, seed=4) == 10  # other parameters: rewritten
