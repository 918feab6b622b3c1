"""dcpi.eval.external (``dcpi score``): saved predictions and GT that cannot be scored are errors naming the
sample or the GT item, before any clamping or median scaling could hide them."""
from __future__ import annotations

import numpy as np
import pytest

from dcpi.eval import DepthEvaluator, EvalInputError, evaluate_saved_predictions


def test_score_rejects_unusable_gt_and_explains_out_of_range(tmp_path):
    pred = np.full((2, 8, 24), 0.1, np.float32)
    ok = np.full((8, 24), 10.0, np.float32)
    png = (ok * 256).astype(np.uint16)
    np.savez(tmp_path / "gt.npz", data=np.stack([ok, png]))
    with pytest.raises(EvalInputError, match=r"GT item 1 from .*gt.npz is unusable: implausible depths"):
        evaluate_saved_predictions(pred, str(tmp_path / "gt.npz"), "kitti_eigen")
    with pytest.raises(EvalInputError, match="GT item 0 .* no valid depth"):
        evaluate_saved_predictions(pred, [np.zeros((8, 24)), ok], "kitti_eigen")
    far = np.full((8, 24), 120.0, np.float32)
    why = r"sample 1: no valid GT pixel .*GT depths span 120\.\.120; the protocol keeps depths in \(0.001, 80\)"
    with pytest.warns(UserWarning, match=why):
        evaluate_saved_predictions(pred, [ok, far], "kitti_eigen")


def _gts(n=3, hw=(40, 120)):
    rng = np.random.default_rng(0)
    return [rng.uniform(2, 60, hw).astype(np.float32) for _ in range(n)]


def test_score_rejects_wrong_aspect_ratio_and_transposed_predictions():
    gts = _gts()
    good = np.full((3, 16, 48), 0.2, np.float32)
    evaluate_saved_predictions(good, gts, "kitti_eigen")
    with pytest.raises(EvalInputError, match=r"sample 0: prediction of 16x16 .*aspect ratios are more than 15% apart"):
        evaluate_saved_predictions(np.full((3, 16, 16), 0.2, np.float32), gts, "kitti_eigen")
    with pytest.raises(EvalInputError, match=r"sample 0: prediction of 48x16 .*transposed"):
        evaluate_saved_predictions(np.full((3, 48, 16), 0.2, np.float32), gts, "kitti_eigen")
    # zero-shot protocols (another dataset's input size) only reject a transposed prediction
    gt = [np.full((40, 60), 5.0, np.float32)]
    evaluate_saved_predictions(np.full((1, 16, 48), 0.2, np.float32), gt, "diml")
    with pytest.raises(EvalInputError, match="transposed"):
        evaluate_saved_predictions(np.full((1, 48, 16), 0.2, np.float32), gt, "diml")


@pytest.mark.parametrize("value,kind,match", [
    (0.0, "disp", "zero, infinite or NaN at 1 of"),
    (np.inf, "disp", "zero, infinite or NaN at 1 of"),
    (0.0, "depth", "zero, infinite or NaN"),
    (np.nan, "disp", "NaN value"),
])
def test_score_rejects_zero_and_infinite_predictions_before_clamping(value, kind, match):
    gts = _gts(hw=(16, 48))
    pred = np.full((3, 16, 48), 0.2 if kind == "disp" else 5.0, np.float32)
    pred[2, 8, 24] = value
    with pytest.raises(EvalInputError, match=rf"sample 2: .*{match}"):
        evaluate_saved_predictions(pred, gts, "kitti_eigen", kind=kind)


def test_score_rejects_negative_disparities():
    gts = _gts(hw=(16, 48))
    pos = np.random.default_rng(1).uniform(0.05, 0.5, (3, 16, 48)).astype(np.float32)
    evaluate_saved_predictions(pos, gts, "kitti_eigen")
    neg = pos.copy()
    neg[1] *= -1  # median scaling would flip the sign back and score it like pos[1]
    with pytest.raises(EvalInputError, match="sample 1: the prediction has 768 negative value"):
        evaluate_saved_predictions(neg, gts, "kitti_eigen")
    ev = DepthEvaluator("kitti_eigen")
    with pytest.raises(ValueError, match="sample 0: .*negative"):
        ev.add_sample(-pos[0], gts[0])
