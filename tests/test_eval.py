"""Tests for dcpi.eval: metrics, protocols/crops, point-list GT, regions, reports, score CLI."""

import csv
import json
import math
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from dcpi.data.gt import points_to_depth_map
from dcpi.eval import (
    MAKE3D_METRICS,
    DepthEvaluator,
    EvalInputError,
    EvalProtocol,
    compute_depth_metrics,
    crop_mask,
    evaluate_sample,
    evaluate_saved_predictions,
    format_table,
    garg_crop_box,
    get_protocol,
    list_protocols,
    make3d_crop_box,
    write_reports,
)
from dcpi.eval.score import main as score_main

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LN2, LG2 = math.log(2.0), math.log10(2.0)


# ------------------------------------------------------------------------------------------
# Metrics
# ------------------------------------------------------------------------------------------
def test_metrics_hand_example():
    # gt = [1, 2, 4], pred = [1, 1, 8]: |diff| = [0, 1, 4], ratio max(g/p, p/g) = [1, 2, 2]
    m = compute_depth_metrics(np.array([1.0, 2.0, 4.0]), np.array([1.0, 1.0, 8.0]))
    assert m["abs_rel"] == pytest.approx((0 / 1 + 1 / 2 + 4 / 4) / 3)  # 0.5
    assert m["sq_rel"] == pytest.approx((0 / 1 + 1 / 2 + 16 / 4) / 3)  # 1.5
    assert m["rmse"] == pytest.approx(math.sqrt((0 + 1 + 16) / 3))  # 2.38048
    assert m["rmse_log"] == pytest.approx(math.sqrt((0 + LN2**2 + LN2**2) / 3))  # 0.56595
    assert m["a1"] == pytest.approx(1 / 3)
    assert m["a2"] == pytest.approx(1 / 3)  # 2 > 1.5625
    assert m["a3"] == pytest.approx(1 / 3)  # 2 > 1.953125
    assert m["log10"] == pytest.approx((0 + LG2 + LG2) / 3)  # 0.20069
    assert m["rmse_log10"] == pytest.approx(math.sqrt((0 + LG2**2 + LG2**2) / 3))  # 0.24579
    assert m["abs_rel"] == pytest.approx(0.5) and m["sq_rel"] == pytest.approx(1.5)
    assert all(type(v) is float for v in m.values())


def test_metrics_thresholds_and_symmetry():
    # ratios 1, 1.3, 1.7, 2.5 -> below 1.25: 1; below 1.5625: 2; below 1.953125: 3
    m = compute_depth_metrics(np.ones(4), np.array([1.0, 1.3, 1.7, 2.5]))
    assert (m["a1"], m["a2"], m["a3"]) == pytest.approx((0.25, 0.5, 0.75))
    # delta uses max(g/p, p/g): under-prediction by the same factor counts the same
    m2 = compute_depth_metrics(np.ones(4), 1.0 / np.array([1.0, 1.3, 1.7, 2.5]))
    assert (m2["a1"], m2["a2"], m2["a3"]) == pytest.approx((0.25, 0.5, 0.75))
    # gt = [10], pred = [8]: abs_rel 0.2, sq_rel 0.4, rmse 2, rmse_log |ln 1.25|
    m3 = compute_depth_metrics([10.0], [8.0])
    assert m3["abs_rel"] == pytest.approx(0.2)
    assert m3["sq_rel"] == pytest.approx(0.4)
    assert m3["rmse"] == pytest.approx(2.0)
    assert m3["rmse_log"] == pytest.approx(math.log(1.25))
    assert m3["a1"] == 0.0 and m3["a2"] == 1.0  # ratio exactly 1.25 is not < 1.25
    assert m3["log10"] == pytest.approx(math.log10(1.25))
    m4 = compute_depth_metrics([1.0, 1.0], [1.5625, 1.953125])  # exactly 1.25^2 and 1.25^3: strict <
    assert (m4["a1"], m4["a2"], m4["a3"]) == (0.0, 0.0, 0.5)


def test_metrics_perfect_and_torch_input():
    torch = pytest.importorskip("torch")
    g = torch.tensor([1.0, 5.0, 20.0])
    m = compute_depth_metrics(g, g.clone())
    for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "log10", "rmse_log10"):
        assert m[k] == 0.0
    assert m["a1"] == m["a2"] == m["a3"] == 1.0
    mt = compute_depth_metrics(torch.tensor([1.0, 2.0, 4.0]), torch.tensor([1.0, 1.0, 8.0]))
    assert mt["abs_rel"] == pytest.approx(0.5) and type(mt["rmse"]) is float


def test_metrics_bad_input():
    with pytest.raises(ValueError, match="same number"):
        compute_depth_metrics([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="at least one"):
        compute_depth_metrics([], [])
    with pytest.raises(ValueError, match="positive"):
        compute_depth_metrics([1.0, 0.0], [1.0, 1.0])


# ------------------------------------------------------------------------------------------
# Protocols and crops
# ------------------------------------------------------------------------------------------
def test_garg_crop_375x1242():
    assert garg_crop_box(375, 1242) == (153, 371, 44, 1197)
    m = crop_mask(get_protocol("kitti_eigen"), 375, 1242)
    assert m.shape == (375, 1242) and m.sum() == (371 - 153) * (1197 - 44)
    rows, cols = np.nonzero(m.any(1))[0], np.nonzero(m.any(0))[0]
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (153, 370, 44, 1196)
    assert m[153, 44] and m[370, 1196] and not m[152, 44] and not m[371, 44] and not m[153, 43] and not m[153, 1197]
    assert (crop_mask(get_protocol("kitti_eigen_benchmark"), 375, 1242) == m).all()


def test_make3d_centre_crop():
    # raw 55x305 laser grid spanning a 2272x1704 portrait image -> rows 17:38 (Monodepth2 #392)
    assert make3d_crop_box(55, 305, (2272, 1704)) == (17, 38, 0, 305)
    # full-resolution GT (square pixels): centre band of height W/2 = 852 -> rows 710:1562
    assert make3d_crop_box(2272, 1704) == (710, 1562, 0, 1704)
    # a frame wider than 2:1 is cropped in columns to width 2H
    assert make3d_crop_box(100, 400) == (0, 100, 100, 300)
    p = get_protocol("make3d")
    assert p.max_depth == 70.0 and p.crop == "make3d_center" and p.metrics == MAKE3D_METRICS


def test_protocol_registry_defaults():
    names = set(list_protocols())
    assert {"kitti_eigen", "kitti_eigen_benchmark", "ddad", "nuscenes", "waymo", "make3d", "diml", "synthetic"} <= names
    k = get_protocol("kitti_eigen")
    assert (k.min_depth, k.max_depth, k.crop, k.scaling) == (1e-3, 80.0, "garg", "median")
    assert get_protocol("ddad").max_depth == 200.0 and get_protocol("ddad").min_depth == 1e-3
    assert get_protocol("nuscenes").max_depth == 75.0 and get_protocol("nuscenes").gt_resolution == (900, 1600)
    assert get_protocol("waymo").max_depth == 75.0 and get_protocol("waymo").gt_resolution == (1280, 1920)
    assert get_protocol("diml").pred_cap == 10.0
    assert get_protocol("synthetic").max_depth == 80.0
    assert get_protocol("kitti_eigen", scaling="none").scaling == "none"
    assert get_protocol("kitti_eigen").scaling == "median"  # overrides do not mutate the registry
    with pytest.raises(KeyError, match="kitti_eigen"):
        get_protocol("kitty")
    with pytest.raises(ValueError):
        EvalProtocol(name="x", scaling="mean")
    with pytest.raises(ValueError):
        EvalProtocol(name="x", metrics=("abs_rel", "nope"))
    with pytest.raises(ValueError):
        EvalProtocol(name="x", min_depth=10, max_depth=5)


# ------------------------------------------------------------------------------------------
# Scaling, resizing, clamping, masks
# ------------------------------------------------------------------------------------------
def _kitti_like(seed=0, h=375, w=1242, density=0.08):
    rng = np.random.default_rng(seed)
    gt = np.zeros((h, w), np.float32)
    sel = rng.random((h, w)) < density
    gt[sel] = rng.uniform(1.0, 100.0, sel.sum())  # includes > 80 m (masked out)
    smooth = cv2.resize(rng.uniform(2.0, 60.0, (6, 20)).astype(np.float32), (160, 48))
    disp = (1.0 / smooth).astype(np.float32)
    return gt, disp


def test_median_scaling_invariant_to_prediction_scale():
    gt, disp = _kitti_like()
    base = evaluate_sample(disp, gt, "kitti_eigen", "disp").metrics["all"]
    for k in (1e-3, 0.37, 2.0, 55.0, 1e4):
        m = evaluate_sample(disp * k, gt, "kitti_eigen", "disp").metrics["all"]
        for name, v in base.items():
            # float32 resize (as Monodepth2's saved disparities) -> agreement to ~1e-7
            assert m[name] == pytest.approx(v, rel=1e-6, abs=1e-9), (k, name)
        md = evaluate_sample(k / disp, gt, "kitti_eigen", "depth").metrics["all"]
        for name, v in base.items():
            assert md[name] == pytest.approx(v, rel=1e-5, abs=1e-9), (k, name)
    # without median scaling the scale matters
    none1 = evaluate_sample(disp, gt, get_protocol("kitti_eigen", scaling="none"), "disp").metrics["all"]
    none2 = evaluate_sample(disp * 2, gt, get_protocol("kitti_eigen", scaling="none"), "disp").metrics["all"]
    assert none1["abs_rel"] != pytest.approx(none2["abs_rel"])


def test_matches_monodepth2_pipeline():
    """Our KITTI Eigen scoring equals Monodepth2's evaluate_depth.py steps written out by hand."""
    gt, disp = _kitti_like(seed=3)
    res = evaluate_sample(disp, gt, "kitti_eigen", "disp")
    d = 1.0 / cv2.resize(disp, (1242, 375))  # resize disparity (bilinear), then invert
    mask = (gt > 1e-3) & (gt < 80)
    crop = np.zeros_like(mask)
    crop[153:371, 44:1197] = True
    mask &= crop
    g, p = gt[mask].astype(np.float64), d[mask].astype(np.float64)
    ratio = np.median(g) / np.median(p)
    p = np.clip(p * ratio, 1e-3, 80)
    thresh = np.maximum(g / p, p / g)
    expected = {
        "abs_rel": np.mean(np.abs(g - p) / g), "sq_rel": np.mean((g - p) ** 2 / g),
        "rmse": np.sqrt(np.mean((g - p) ** 2)), "rmse_log": np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2)),
        "a1": np.mean(thresh < 1.25), "a2": np.mean(thresh < 1.25**2), "a3": np.mean(thresh < 1.25**3),
    }
    assert res.ratio == pytest.approx(ratio, rel=1e-5)
    assert res.num_pixels["all"] == mask.sum()
    for k, v in expected.items():
        assert res.metrics["all"][k] == pytest.approx(v, rel=1e-4), k


def test_no_scaling_fixed_scaling_and_clamp():
    gt = np.array([[10.0, 20.0], [79.0, 0.0]], np.float32)
    proto = get_protocol("ddad", max_depth=80.0, scaling="none")
    exact = evaluate_sample(gt.clip(1, None), gt, proto, "depth").metrics["all"]
    assert exact["abs_rel"] == 0.0 and exact["a1"] == 1.0
    fixed = get_protocol("ddad", max_depth=80.0, scaling="fixed", fixed_scale=4.0)
    assert evaluate_sample(gt.clip(1, None) / 4.0, gt, fixed, "depth").metrics["all"]["rmse"] == pytest.approx(0.0, abs=1e-9)
    # prediction 100 m where GT is 79 m -> clamped to 80 m: abs_rel over 3 valid pixels = (1/79) / 3
    pred = np.array([[10.0, 20.0], [100.0, 5.0]])
    m = evaluate_sample(pred, gt, proto, "depth").metrics["all"]
    assert m["abs_rel"] == pytest.approx((1.0 / 79.0) / 3.0)
    unclamped = evaluate_sample(pred, gt, proto.replace(clamp_pred=False), "depth").metrics["all"]
    assert unclamped["abs_rel"] == pytest.approx((21.0 / 79.0) / 3.0)


def test_resize_is_in_disparity_space():
    disp = np.array([[1.0, 0.25], [0.5, 0.125]], np.float32)
    gt = np.full((4, 4), 5.0, np.float32)
    res = evaluate_sample(disp, gt, get_protocol("ddad", scaling="none", clamp_pred=False), "disp", keep_maps=True)
    expected = 1.0 / cv2.resize(disp, (4, 4), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_allclose(res.maps["pred_depth"], expected, rtol=1e-6)
    # interpolating depth instead gives different values (so the choice is observable)
    depth_interp = cv2.resize(1.0 / disp, (4, 4), interpolation=cv2.INTER_LINEAR)
    assert not np.allclose(res.maps["pred_depth"], depth_interp)
    res_d = evaluate_sample(1.0 / disp, gt, get_protocol("ddad", scaling="none", clamp_pred=False), "depth", keep_maps=True)
    np.testing.assert_allclose(res_d.maps["pred_depth"], expected, rtol=1e-5)


def test_depth_caps_per_protocol():
    gt = np.array([[150.0, 10.0, 78.0, 0.0005]], np.float32)
    pred = gt.clip(1, None)
    assert evaluate_sample(pred, gt, "ddad", "depth").num_pixels["all"] == 3  # 150 < 200 counted
    assert evaluate_sample(pred, gt, "nuscenes", "depth").num_pixels["all"] == 1  # only 10 m (< 75)
    assert evaluate_sample(pred, gt, "kitti_eigen_benchmark", "depth").num_pixels["all"] == 0
    # DIML caps the unscaled prediction at 10 m before median scaling
    g = np.array([[2.0, 4.0, 6.0]])
    p = np.array([[2.0, 4.0, 30.0]])
    res = evaluate_sample(p, g, get_protocol("diml", scaling="none"), "depth", keep_maps=True)
    np.testing.assert_allclose(res.maps["pred_depth"], [[2.0, 4.0, 10.0]])


def test_eval_mask_excludes_sky():
    gt = np.full((4, 6), 10.0, np.float32)
    gt[0] = 150.0  # sky row
    pred = np.full((4, 6), 10.0)
    pred[1, :3] = 30.0  # wrong, but masked out by eval_mask below
    mask = np.ones((4, 6), bool)
    mask[0] = False
    mask[1, :3] = False
    proto = get_protocol("synthetic", scaling="none")
    m = evaluate_sample(pred, gt, proto, "depth", eval_mask=mask)
    assert m.num_pixels["all"] == 24 - 6 - 3 and m.metrics["all"]["abs_rel"] == 0.0
    m2 = evaluate_sample(pred, gt, proto, "depth")
    assert m2.num_pixels["all"] == 24 - 6  # sky still out by max_depth 80, bad pixels now in
    assert m2.metrics["all"]["abs_rel"] == pytest.approx(3 * 2.0 / 18)


# ------------------------------------------------------------------------------------------
# Point-list GT
# ------------------------------------------------------------------------------------------
def test_points_to_depth_map():
    pts = np.array([
        [3.4, 1.6, 5.0],    # -> row 2, col 3
        [0.0, 0.0, 2.0],    # -> (0, 0)
        [9.4, 4.4, 3.0],    # -> (4, 9), last pixel
        [5.0, 2.0, 10.0],   # collision at (2, 5) ...
        [5.2, 1.8, 4.0],    # ... nearest (4 m) wins
        [4.9, 2.3, 7.0],
        [-0.6, 1.0, 1.0],   # x rounds to -1: out
        [9.6, 1.0, 1.0],    # x rounds to 10: out (width 10)
        [1.0, 4.5, 1.0],    # y rounds to 5: out (height 5)
        [2.0, 2.0, 0.0],    # depth 0: dropped
        [np.nan, 2.0, 1.0],  # non-finite: dropped
    ])
    d = points_to_depth_map(pts, 5, 10)
    assert d.shape == (5, 10) and d.dtype == np.float32
    assert d[2, 3] == 5.0 and d[0, 0] == 2.0 and d[4, 9] == 3.0 and d[2, 5] == 4.0
    assert np.count_nonzero(d) == 4
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        points_to_depth_map(np.zeros((4, 2)), 5, 10)


def test_point_list_gt_is_rasterised_by_protocol():
    proto = get_protocol("nuscenes", gt_resolution=(6, 8), scaling="none")
    pts = np.array([[1.0, 1.0, 10.0], [6.0, 4.0, 20.0], [7.0, 5.0, 90.0], [20.0, 2.0, 5.0]])  # 90 m > cap, last OOB
    pred = np.full((6, 8), 10.0)
    res = evaluate_sample(pred, pts, proto, "depth")
    assert res.num_pixels["all"] == 2
    assert res.metrics["all"]["abs_rel"] == pytest.approx((0.0 + 10.0 / 20.0) / 2)


# ------------------------------------------------------------------------------------------
# Regions
# ------------------------------------------------------------------------------------------
def test_region_metrics_use_only_their_pixels():
    gt = np.full((10, 10), 10.0, np.float32)
    dyn = np.zeros((10, 10), bool)
    dyn[:2, :5] = True  # 10 dynamic pixels
    pred = gt.astype(np.float64).copy()
    pred[dyn] = 20.0  # exact on static, 2x on dynamic
    for proto in (get_protocol("ddad", scaling="none"), get_protocol("ddad")):  # metric and median-scaled
        r = evaluate_sample(pred, gt, proto, "depth", dynamic_mask=dyn)
        assert r.num_pixels == {"all": 100, "static": 90, "dynamic": 10}
        st, dy, al = r.metrics["static"], r.metrics["dynamic"], r.metrics["all"]
        assert st["abs_rel"] == 0.0 and st["rmse"] == 0.0 and st["a1"] == 1.0
        assert dy["abs_rel"] == pytest.approx(1.0) and dy["rmse"] == pytest.approx(10.0) and dy["a3"] == 0.0
        assert al["abs_rel"] == pytest.approx(0.1) and al["a1"] == pytest.approx(0.9)


def test_evaluator_regions_skip_images_without_dynamic_pixels():
    torch = pytest.importorskip("torch")
    gt = torch.full((2, 1, 8, 8), 10.0)
    dyn = torch.zeros(2, 1, 8, 8, dtype=torch.bool)
    dyn[0, 0, :2] = True  # only image 0 has dynamic pixels
    pred_depth = gt.clone()
    pred_depth[dyn] = 20.0
    ev = DepthEvaluator("ddad", pred_kind="depth", scaling="none")
    ev.update(pred_depth, {"depth_gt": gt, "dynamic_mask": dyn, "index": torch.tensor([7, 8])})
    res = ev.compute()
    assert res["num_images"] == {"all": 2, "static": 2, "dynamic": 1}
    assert res["regions"]["dynamic"]["abs_rel"] == pytest.approx(1.0)
    assert res["regions"]["static"]["abs_rel"] == 0.0
    # image 0: 16/64 pixels at abs_rel 1 -> 0.25; image 1: 0 -> mean 0.125
    assert res["regions"]["all"]["abs_rel"] == pytest.approx(0.125)
    assert [r.index for r in ev.records] == [7, 8]
    # without dynamic masks only the full image is reported
    ev2 = DepthEvaluator("ddad", pred_kind="depth")
    ev2.update(pred_depth, {"depth_gt": gt})
    assert list(ev2.compute()["regions"]) == ["all"]


def test_a_constant_depths_score_is_reported_beside_the_table():
    """Under median scaling, the results carry a constant prediction's metrics and the report
    prints them; by hand: GT 2 on 3/4 of the pixels and 8 on 1/4 -> median 2, so a constant
    scores Abs Rel (1/4)*|2-8|/8 = 0.1875, δ1 = 3/4 (full image); on the dynamic region (the 8s)
    Abs Rel 0.75, δ1 0; per_region scaling takes the region's own median (8 there: exact)."""
    from dcpi.eval.report import format_report

    gt = np.full((8, 8), 2.0, np.float32)
    gt[:2] = 8.0
    dyn = np.zeros((8, 8), bool)
    dyn[:2] = True
    pred = np.random.default_rng(0).uniform(1, 5, (8, 8))  # the prediction does not enter the reference
    r = evaluate_sample(pred, gt, "ddad", "depth", dynamic_mask=dyn)
    assert r.constant["all"]["abs_rel"] == pytest.approx(0.1875) and r.constant["all"]["a1"] == pytest.approx(0.75)
    assert r.constant["dynamic"]["abs_rel"] == pytest.approx(0.75) and r.constant["dynamic"]["a1"] == 0.0
    assert r.constant["static"]["abs_rel"] == 0.0
    per = evaluate_sample(pred, gt, "ddad", "depth", dynamic_mask=dyn, region_scaling="per_region")
    assert per.constant["dynamic"]["abs_rel"] == 0.0 and per.constant["all"] == r.constant["all"]
    # a constant prediction scores exactly the reference
    same = evaluate_sample(np.full((8, 8), 3.0), gt, "ddad", "depth", dynamic_mask=dyn)
    assert same.metrics == same.constant
    ev = DepthEvaluator("ddad", pred_kind="depth")
    ev.update(np.stack([pred[None], pred[None]]), {"depth_gt": np.stack([gt[None], gt[None] * 2]),
                                                   "dynamic_mask": np.stack([dyn[None], dyn[None]])})
    res = ev.compute()
    assert res["reference"]["constant"]["all"]["abs_rel"] == pytest.approx(0.1875)
    text = format_report(res)
    assert ("A constant depth (median-scaled; what a network that learned nothing scores): full image Abs Rel "
            "0.188, δ<1.25 0.750; static Abs Rel 0.000, δ<1.25 1.000; dynamic Abs Rel 0.750, δ<1.25 0.000") in text
    # without median scaling there is no such reference, and no line
    fixed = DepthEvaluator("ddad", pred_kind="depth", scaling="none")
    fixed.update(pred[None, None], {"depth_gt": gt[None, None]})
    res = fixed.compute()
    assert "reference" not in res and "constant depth" not in format_report(res)

def test_evaluator_variable_size_gt_and_scaling_stats():
    gts = [np.full((1, 6, 9), 10.0, np.float32), np.full((1, 5, 7), 4.0, np.float32)]
    preds = np.stack([np.full((1, 4, 4), 0.5), np.full((1, 4, 4), 0.25)])  # disparities
    ev = DepthEvaluator("ddad", pred_kind="disp")
    ev.update(preds, {"depth_gt": gts})
    res = ev.compute()
    # ratios: 10 / 2 = 5 and 4 / 4 = 1 -> median 3, std(ratios / 3) = std([5/3, 1/3]) = 2/3
    assert res["scaling"]["median"] == pytest.approx(3.0)
    assert res["scaling"]["std"] == pytest.approx(2.0 / 3.0)
    assert res["regions"]["all"]["abs_rel"] == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="batch size"):
        ev.update(preds[:1], {"depth_gt": gts})
    with pytest.raises(KeyError, match="depth_gt"):
        ev.update(preds, {"image": preds})


def test_make3d_prediction_covers_crop():
    rng = np.random.default_rng(1)
    gt = rng.uniform(5.0, 60.0, (55, 305)).astype(np.float32)
    gt[:17] = 1000.0  # outside the 2:1 band: must not matter (would be masked anyway)
    gt[17:38, :10] = 75.0  # >= 70 m: excluded
    band = gt[17:38]
    res = evaluate_sample(1.0 / band, gt, "make3d", "disp")  # prediction of the cropped image
    assert res.num_pixels["all"] == 21 * 295
    assert res.metrics["all"]["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError):
        evaluate_sample(1.0 / band, gt, "make3d", "disp", eval_mask=np.ones((3, 3), bool))


# ------------------------------------------------------------------------------------------
# Reports
# ------------------------------------------------------------------------------------------
def _results_with_regions():
    gt = np.full((12, 16), 10.0, np.float32)
    dyn = np.zeros((12, 16), bool)
    dyn[:3] = True
    ev = DepthEvaluator("ddad", pred_kind="depth", num_vis=2)
    for s in (1.0, 1.1, 0.9):
        pred = gt * s
        pred[dyn] *= 1.5
        ev.add_sample(pred, gt, dynamic_mask=dyn, image=np.random.default_rng(0).random((3, 6, 8)))
    return ev


def test_write_reports_files_parse(tmp_path):
    ev = _results_with_regions()
    res = ev.compute()
    paths = ev.write(str(tmp_path))
    for key in ("json", "csv", "latex", "markdown", "qualitative"):
        assert os.path.isfile(paths[key]), key
    js = json.load(open(paths["json"]))
    assert set(js["regions"]) == {"all", "static", "dynamic"}
    assert js["regions"]["all"]["abs_rel"] == pytest.approx(res["regions"]["all"]["abs_rel"])
    assert js["scaling"]["mode"] == "median" and js["metrics"][0] == "abs_rel"
    rows = list(csv.DictReader(open(paths["csv"])))
    assert [r["region"] for r in rows] == ["all", "static", "dynamic"]
    assert float(rows[1]["abs_rel"]) == pytest.approx(res["regions"]["static"]["abs_rel"], abs=1e-6)
    lines = open(paths["latex"]).read().strip().splitlines()
    assert len(lines) == 3
    vals = lines[0].split("%")[0].strip()
    assert vals.endswith("\\\\")
    nums = [float(v) for v in vals[:-2].split("&")]
    assert len(nums) == 7
    assert all(len(v.strip().split(".")[1]) == 3 for v in vals[:-2].split("&"))
    assert nums[0] == pytest.approx(round(res["regions"]["all"]["abs_rel"], 3))
    img = cv2.imread(paths["qualitative"])
    assert img is not None and img.shape == (2 * 6, 4 * 8, 3)


def test_make3d_report_has_four_columns(tmp_path):
    gt = np.full((55, 305), 20.0, np.float32)
    ev = DepthEvaluator("make3d", pred_kind="depth")
    ev.add_sample(np.full((21, 305), 10.0), gt)
    paths = write_reports(ev.compute(), str(tmp_path))
    line = open(paths["latex"]).readline().split("%")[0].strip()[:-2]
    assert len(line.split("&")) == 4
    table = format_table(ev.compute())
    header = table.splitlines()[0]
    assert header.index("Abs Rel") < header.index("Sq Rel") < header.index("RMSE") < header.index("log10")


def test_table_column_order():
    ev = _results_with_regions()
    table = format_table(ev.compute(), fmt="plain")
    header = table.splitlines()[0]
    labels = ["Abs Rel", "Sq Rel", "RMSE ", "RMSE log", "δ<1.25 ", "δ<1.25²", "δ<1.25³"]
    pos = [header.index(l) for l in labels]
    assert pos == sorted(pos)
    assert [l.split()[0] for l in table.splitlines()[2:]] == ["full", "static", "dynamic"]


# ------------------------------------------------------------------------------------------
# External predictions / score CLI
# ------------------------------------------------------------------------------------------
def _saved(tmp_path, n=3, object_array=False):
    rng = np.random.default_rng(5)
    gts, disps = [], []
    for i in range(n):
        h, w = (40 + i, 120) if object_array else (40, 120)
        g = np.zeros((h, w), np.float32)
        sel = rng.random((h, w)) < 0.3
        g[sel] = rng.uniform(2, 70, sel.sum())
        gts.append(g)
        disps.append(rng.uniform(0.05, 0.5, (16, 48)).astype(np.float32))
    pred_path = tmp_path / "disps.npy"
    np.save(pred_path, np.stack(disps))
    gt_path = tmp_path / "gt_depths.npz"
    data = np.empty(n, dtype=object)
    if object_array:
        data[:] = gts
    else:
        data = np.stack(gts)
    np.savez_compressed(gt_path, data=data)
    return str(pred_path), str(gt_path), gts, disps


@pytest.mark.parametrize("object_array", [False, True])
def test_evaluate_saved_predictions_matches_evaluator(tmp_path, object_array):
    pred_path, gt_path, gts, disps = _saved(tmp_path, object_array=object_array)
    res = evaluate_saved_predictions(pred_path, gt_path, "kitti_eigen", kind="disp")
    ev = DepthEvaluator("kitti_eigen")
    for p, g in zip(disps, gts, strict=True):
        ev.add_sample(p, g)
    ref = ev.compute()
    assert res["regions"]["all"] == pytest.approx(ref["regions"]["all"])
    # the same predictions saved as depth, (N,1,H,W), score identically
    depth_path = tmp_path / "depth.npy"
    np.save(depth_path, (1.0 / np.stack(disps))[:, None])
    res_d = evaluate_saved_predictions(str(depth_path), gt_path, "kitti_eigen", kind="depth")
    assert res_d["regions"]["all"] == pytest.approx(ref["regions"]["all"], rel=1e-5)
    # iterable of dicts as GT source
    res_it = evaluate_saved_predictions(pred_path, [{"depth_gt": g} for g in gts], "kitti_eigen")
    assert res_it["regions"]["all"] == pytest.approx(ref["regions"]["all"])


def test_score_cli_ok(tmp_path, capsys):
    pred_path, gt_path, _, _ = _saved(tmp_path, object_array=True)
    out_dir = tmp_path / "out"
    rc = score_main(["--pred", pred_path, "--gt", gt_path, "--protocol", "kitti_eigen", "--kind", "disp",
                     "--out-dir", str(out_dir)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "Scaling ratios | med:" in out and "Abs Rel" in out and "full image" in out
    assert (out_dir / "metrics.json").is_file()
    rc = score_main(["--pred", pred_path, "--gt", gt_path, "--protocol", "ddad", "--fixed-scale", "5.4"])
    assert rc == 0 and "Fixed scale factor: 5.4" in capsys.readouterr().out


def test_score_cli_bad_input(tmp_path, capsys):
    pred_path, gt_path, _, disps = _saved(tmp_path)
    # wrong N
    short = tmp_path / "short.npy"
    np.save(short, np.stack(disps[:2]))
    assert score_main(["--pred", str(short), "--gt", gt_path]) == 2
    err = capsys.readouterr().err
    assert "short.npy" in err and "2 predictions" in err and "gt_depths.npz" in err and "3" in err
    # wrong shape
    bad = tmp_path / "bad_shape.npy"
    np.save(bad, np.zeros((3, 2, 16, 48), np.float32))
    assert score_main(["--pred", str(bad), "--gt", gt_path]) == 2
    err = capsys.readouterr().err
    assert "bad_shape.npy" in err and "(N,H,W)" in err
    # missing key
    nokey = tmp_path / "nokey.npz"
    np.savez(nokey, depths=np.zeros((3, 4, 4)))
    assert score_main(["--pred", pred_path, "--gt", str(nokey)]) == 2
    err = capsys.readouterr().err
    assert "nokey.npz" in err and "'data'" in err and "depths" in err
    # missing file
    assert score_main(["--pred", str(tmp_path / "missing.npy"), "--gt", gt_path]) == 2
    assert "missing.npy" in capsys.readouterr().err
    # bad GT entry shape
    bad_gt = tmp_path / "bad_gt.npz"
    np.savez(bad_gt, data=np.zeros((3, 2, 4, 4)))
    assert score_main(["--pred", pred_path, "--gt", str(bad_gt)]) == 2
    err = capsys.readouterr().err
    assert "bad_gt.npz" in err and "GT item 0" in err
    with pytest.raises(EvalInputError, match="kind"):
        evaluate_saved_predictions(pred_path, gt_path, kind="inverse")


def test_score_module_runs_as_script(tmp_path):
    pred_path, gt_path, _, _ = _saved(tmp_path, n=2)
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "dcpi.eval.score", "--pred", pred_path, "--gt", gt_path,
           "--protocol", "kitti_eigen", "--kind", "disp"]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "RMSE log" in p.stdout
    p = subprocess.run(cmd[:4] + [gt_path, "--gt", gt_path], capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 2 and "gt_depths.npz" in p.stderr
