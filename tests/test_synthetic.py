"""dcpi.data.synthetic: the generated files against the renderer's own exact GT, checked with the
independent machinery of dcpi.geometry (rigid_flow, warp, triangulate_depth).

A small set (1 train + 1 val + 1 test scene of 8 frames at 48x160) is generated once per module
as png (lossless: the "before JPEG" checks) and once as jpg (JPEG quality 95).
"""
import filecmp
import json
import os

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from dcpi import geometry as g
from dcpi.data import synthetic as S

H, W, FRAMES, SEED = 48, 160, 8, 3
SMALL = dict(scenes=1, val_scenes=1, test_scenes=1, frames=FRAMES, height=H, width=W, seed=SEED, progress=False)


# not the session's tiny set (tests/conftest.py): the generator's own checks need png and jpg
# twins, 8 frames, another seed and a non-default size
@pytest.fixture(scope="module")
def png_set(tmp_path_factory):
    return S.generate(tmp_path_factory.mktemp("syn_png"), ext="png", **SMALL)


@pytest.fixture(scope="module")
def jpg_set(tmp_path_factory):
    return S.generate(tmp_path_factory.mktemp("syn_jpg"), ext="jpg", **SMALL)


# ---------------------------------------------------------------------------------------------
def _scenes(root):
    return [n for f in ("train.txt", "val.txt") for n in (root / f).read_text().split()]


def _img(path):
    im = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert im is not None, path
    return cv2.cvtColor(im, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def _mask(path):
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert m is not None and m.dtype == np.uint8 and m.shape == (H, W), path
    assert set(np.unique(m)) <= {0, 255}, path
    return m > 0


def _frame(root, scene, i, ext):
    d = root / "training" / scene
    fr = {"image": _img(d / f"{i:06d}.{ext}"), "depth": np.load(d / "depth" / f"{i:06d}.npy"),
          "K": np.loadtxt(d / "cam.txt").astype(np.float32),
          "instance": cv2.imread(str(d / "instance" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED).astype(np.int64)}
    for k in ("moving", "dynamic", "sky", "textureless"):
        fr[k] = _mask(d / k / f"{i:06d}.png")
    if i < FRAMES - 1:
        fr["flow"] = np.load(d / "flow" / f"{i:06d}.npy")
        fr["T"] = np.loadtxt(d / "pose" / f"{i:06d}.txt").astype(np.float32)
    return fr


def _t(x):  # (H,W) -> (1,1,H,W); (H,W,3) -> (1,3,H,W); (2,H,W) -> (1,2,H,W); K/T -> (1,...)
    x = torch.from_numpy(np.ascontiguousarray(x))
    if x.ndim == 3 and x.shape[-1] == 3:
        return x.permute(2, 0, 1)[None]
    return x[None, None] if x.ndim == 2 and x.shape == (H, W) else x[None]


def _interior(inst, r=1):
    """(H,W) bool: the (2r+1)^2 neighbourhood lies on one object (r=1: the pixel filter, which
    reaches half a pixel out, sees one surface)."""
    x = torch.from_numpy(inst.astype(np.float32))[None, None]
    xp = F.pad(x, (r, r, r, r), mode="replicate")
    k = 2 * r + 1
    return (F.max_pool2d(xp, k, 1) == -F.max_pool2d(-xp, k, 1))[0, 0].numpy()


def _pairs(root, ext):
    for scene in _scenes(root):
        frames = [_frame(root, scene, i, ext) for i in range(FRAMES)]
        for i in range(FRAMES - 1):
            yield scene, i, frames[i], frames[i + 1]


def _static_visible(a, b):
    """Rigid flow of frame a and the mask of static, non-sky pixels of a that are visible in b:
    in bounds, a z-test (inverse depth of b warped to a vs the projected depth, 1%), the same
    object at all 4 bilinear neighbours in b, and a 3x3-interior pixel of a (away from object
    outlines, whose antialiased colour mixes two surfaces that move apart)."""
    D, K, T = _t(a["depth"]), _t(a["K"]), _t(a["T"])
    flow, valid = g.rigid_flow(D, K, T)
    z_proj = g.transform_points(g.backproject(D, K), T)[:, 2:3]
    inv_b, inb = g.warp(1.0 / _t(b["depth"]), flow)
    nonocc = (inb & valid & ((inv_b * z_proj - 1).abs() < 0.01))[0, 0].numpy()
    p = (g.pixel_grid(1, H, W) + flow)[0].numpy()
    u0 = np.clip(np.floor(p[0]).astype(int), 0, W - 1)
    v0 = np.clip(np.floor(p[1]).astype(int), 0, H - 1)
    u1, v1 = np.minimum(u0 + 1, W - 1), np.minimum(v0 + 1, H - 1)
    ib, ia = b["instance"], a["instance"]
    same = (ib[v0, u0] == ia) & (ib[v0, u1] == ia) & (ib[v1, u0] == ia) & (ib[v1, u1] == ia)
    m = nonocc & same & _interior(ia) & ~a["moving"] & ~a["sky"]
    return flow, m


# ---------------------------------------------------------------------------------------------
def test_layout(png_set, jpg_set):
    for root, ext in ((png_set, "png"), (jpg_set, "jpg")):
        meta = json.loads((root / "meta.json").read_text())
        assert meta["generator"] == "dcpi.data.synthetic" and meta["version"] == S.GENERATOR_VERSION
        assert (meta["seed"], meta["frames"], meta["height"], meta["width"], meta["ext"]) == (SEED, FRAMES, H, W, ext)
        assert (root / "train.txt").read_text() == "train_000\n"
        assert (root / "val.txt").read_text() == "val_000\n"
        assert not (root / S.INCOMPLETE_MARKER).exists()
        assert sorted(os.listdir(root / "training")) == ["train_000", "val_000"]
        for scene in _scenes(root):
            d = root / "training" / scene
            K = np.loadtxt(d / "cam.txt")
            assert K.shape == (3, 3) and np.array_equal(K[2], [0, 0, 1]) and K[0, 1] == K[1, 0] == 0
            assert abs(K[0, 0] / (0.58 * W) - 1) < 0.05 and abs(K[1, 1] / (1.92 * H) - 1) < 0.05
            assert abs(K[0, 2] - (W - 1) / 2) < 0.05 * W and abs(K[1, 2] - (H - 1) / 2) < 0.05 * H
            assert K[0, 2] != (W - 1) / 2
            for i in range(FRAMES):
                im = cv2.imread(str(d / f"{i:06d}.{ext}"), cv2.IMREAD_UNCHANGED)
                assert im.shape == (H, W, 3) and im.dtype == np.uint8
                dep = np.load(d / "depth" / f"{i:06d}.npy")
                assert dep.shape == (H, W) and dep.dtype == np.float32
                assert np.all(dep > 0) and np.all(dep <= S.SKY_DEPTH)
                sky = _mask(d / "sky" / f"{i:06d}.png")
                assert np.all(dep[sky] == S.SKY_DEPTH) and np.all(dep[~sky] < S.SKY_DEPTH)
                for k in ("moving", "dynamic", "textureless"):
                    _mask(d / k / f"{i:06d}.png")
                inst = cv2.imread(str(d / "instance" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
                assert inst.dtype == np.uint16 and inst.shape == (H, W)
                assert np.array_equal(inst == 0, sky)
                last = i == FRAMES - 1
                assert (d / "flow" / f"{i:06d}.npy").exists() != last
                assert (d / "pose" / f"{i:06d}.txt").exists() != last
                if not last:
                    fl = np.load(d / "flow" / f"{i:06d}.npy")
                    assert fl.shape == (2, H, W) and fl.dtype == np.float32 and np.isfinite(fl).all()
                    T = np.loadtxt(d / "pose" / f"{i:06d}.txt")
                    assert T.shape == (4, 4) and np.array_equal(T[3], [0, 0, 0, 1])
                    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
                    assert np.linalg.norm(T[:3, 3]) <= 1.6  # <= 15 m/s at 10 fps (+ bounce)
        t = root / "testing"
        names = sorted(os.listdir(t / "color"))
        assert names == [f"{j:06d}.{ext}" for j in range(FRAMES)]
        for j in range(FRAMES):
            assert cv2.imread(str(t / "color" / f"{j:06d}.{ext}")).shape == (H, W, 3)
            dep = np.load(t / "depth" / f"{j:06d}.npy")
            assert dep.shape == (H, W) and dep.dtype == np.float32
            sky = _mask(t / "sky" / f"{j:06d}.png")
            assert np.all(dep[sky] == S.SKY_DEPTH)
            _mask(t / "mask" / f"{j:06d}.png")
            K = np.loadtxt(t / "cam" / f"{j:06d}.txt")
            assert K.shape == (3, 3) and abs(K[0, 0] / (0.58 * W) - 1) < 0.05
        assert meta["test"] == ["test_000"] and not set(meta["test"]) & set(_scenes(root))
        assert S.is_generated(root, ext=ext, **{k: v for k, v in SMALL.items() if k != "progress"})


def test_gt_flow_is_rigid_flow_on_static_pixels_and_dynamic_mask_is_exact(png_set):
    n_dyn = n_moving_slow = 0
    for scene, i, a, _ in _pairs(png_set, "png"):
        fr, valid = g.rigid_flow(_t(a["depth"]), _t(a["K"]), _t(a["T"]))
        fr = fr[0].numpy()
        static = ~a["moving"]
        err = np.abs(a["flow"] - fr).max(0)
        assert valid.all()
        assert err[static].max() <= 1e-3, (scene, i, err[static].max())
        diff = np.sqrt(((a["flow"] - fr) ** 2).sum(0))
        want = diff > S.DYNAMIC_THRESHOLD_PX
        clear = np.abs(diff - S.DYNAMIC_THRESHOLD_PX) > 1e-4  # float ties are not a definition issue
        assert np.array_equal(a["dynamic"][clear], want[clear]), (scene, i)
        assert not (a["dynamic"] & ~a["moving"]).any()
        n_dyn += a["dynamic"].sum()
        n_moving_slow += (a["moving"] & ~a["dynamic"]).sum()
    assert n_dyn > 0


def test_warping_with_gt_reproduces_frames(png_set, jpg_set):
    """Before JPEG (png): mean |I_t - warp(I_t+1)| <= 2/255 on every frame pair, over static,
    non-occluded, non-sky pixels (see _static_visible); measured 0.6/255 mean, <= 0.8/255 per
    pair here (0.6-1.0/255 mean, <= 1.4/255 per pair over other seeds and at 96x320).  After
    JPEG (quality 95): measured ~2/255 mean, <= 2.4/255 per pair here (<= 3.1/255 over other
    seeds); bound 4/255 per pair, 3/255 on average."""
    for root, ext, bound in ((png_set, "png", 2.0 / 255), (jpg_set, "jpg", 4.0 / 255)):
        errs = []
        for scene, i, a, b in _pairs(root, ext):
            flow, m = _static_visible(a, b)
            assert m.mean() > 0.25, (scene, i, m.mean())  # the check covers most of the image
            warped, _ = g.warp(_t(b["image"]), flow)
            e = np.abs(warped[0].permute(1, 2, 0).numpy() - a["image"]).mean(-1)
            errs.append(e[m].mean())
            assert errs[-1] <= bound, (ext, scene, i, errs[-1] * 255)
        assert np.mean(errs) <= 0.75 * bound, (ext, np.mean(errs) * 255)


def test_gt_flow_warps_moving_vehicles(png_set):
    """GT flow includes the object motion: warping frame t+1 with it reproduces the visible
    independently moving pixels of frame t (pixel-weighted mean measured 0.2-1.5/255; tiny far
    cars with sub-pixel windows are the worst pairs, measured <= 3.3/255), far better than the
    rigid flow does (measured 2.5-10/255).  Uses the in-memory API (float images), whose
    ``next_depth`` (depth of the moved point in camera t+1) gives the z-test; its GT equals the
    files."""
    num = num_rigid = count = 0.0
    for split in ("train", "val"):
        frames = list(S.render_scene(SEED, split, 0, FRAMES, H, W))
        for i, (a, b) in enumerate(zip(frames[:-1], frames[1:], strict=True)):
            d = png_set / "training" / f"{split}_000"
            assert np.array_equal(a["flow"], np.load(d / "flow" / f"{i:06d}.npy"))
            assert np.array_equal(a["depth"], np.load(d / "depth" / f"{i:06d}.npy"))
            flow = _t(a["flow"])
            inv_b, inb = g.warp(1.0 / _t(b["depth"]), flow)
            ztest = (inb & ((inv_b * _t(a["next_depth"]) - 1).abs() < 0.01))[0, 0].numpy()
            p = g.pixel_grid(1, H, W)[0].numpy() + a["flow"]
            u0 = np.clip(np.floor(p[0]).astype(int), 0, W - 1)
            v0 = np.clip(np.floor(p[1]).astype(int), 0, H - 1)
            u1, v1 = np.minimum(u0 + 1, W - 1), np.minimum(v0 + 1, H - 1)
            ib, ia = b["instance"].astype(np.int64), a["instance"].astype(np.int64)
            same = (ib[v0, u0] == ia) & (ib[v0, u1] == ia) & (ib[v1, u0] == ia) & (ib[v1, u1] == ia)
            m = a["dynamic"] & ztest & same & _interior(ia)
            if not m.any():
                continue
            img_b = _t(b["image"].astype(np.float32))
            warped, _ = g.warp(img_b, flow)
            e = np.abs(warped[0].permute(1, 2, 0).numpy() - a["image"]).mean(-1)[m]
            rigid = g.rigid_flow(_t(a["depth"]), _t(a["K"].astype(np.float32)), _t(a["T"].astype(np.float32)))[0]
            warped_r, _ = g.warp(img_b, rigid)
            e_r = np.abs(warped_r[0].permute(1, 2, 0).numpy() - a["image"]).mean(-1)[m]
            if m.sum() >= 50:
                assert e.mean() <= 4.0 / 255, (split, i, e.mean() * 255)
            num, num_rigid, count = num + e.sum(), num_rigid + e_r.sum(), count + m.sum()
    assert count >= 200, "too few visible independently moving pixels in the fixture"
    assert num / count <= 2.5 / 255 and num <= 0.3 * num_rigid, (num / count * 255, num_rigid / count * 255)


def test_triangulated_depth_equals_gt_on_static_pixels(png_set):
    """triangulate_depth(GT flow, K, T) = GT depth up to float32 rounding: the inputs (pixel +
    flow, K^-1 p) carry ~1e-5 px of rounding error, and the relative depth error is about that
    divided by the parallax (>= min_parallax = 0.1 px on valid pixels), so <= ~1e-3 worst case
    and ~1e-5 typically."""
    rels, n_valid = [], 0
    for scene, i, a, _ in _pairs(png_set, "png"):
        D = _t(a["depth"])
        d, valid = g.triangulate_depth(_t(a["flow"]), _t(a["K"]), _t(a["T"]))
        m = valid[0, 0].numpy() & ~a["moving"] & ~a["sky"]
        rel = ((d - D).abs() / D)[0, 0].numpy()[m]
        n_valid += m.sum()
        if rel.size:
            rels.append(rel)
            assert rel.max() <= 2e-3, (scene, i, rel.max())
    rel = np.concatenate(rels)
    assert n_valid > 0.3 * (len(rels) * H * W) and np.mean(rel) <= 1e-4, (n_valid, np.mean(rel))


def test_textureless_surfaces_and_moving_vehicles(png_set):
    """Every scene: a texture-less surface covering >= 10% of the image in some frame (the saved
    mask; in the image its 3x3 local std is ~0, unlike textured surfaces), and a moving vehicle
    visible in >= 50% of the frames."""
    stds_flat, stds_tex = [], []
    for scene in _scenes(png_set):
        frames = [_frame(png_set, scene, i, "png") for i in range(FRAMES)]
        assert max(f["textureless"].mean() for f in frames) >= 0.10, scene
        assert sum(f["moving"].sum() >= 10 for f in frames) >= FRAMES / 2, scene
        for f in frames:
            im = f["image"]
            mu = cv2.blur(im, (3, 3))
            std = np.sqrt(np.maximum(cv2.blur(im * im, (3, 3)) - mu * mu, 0)).mean(-1)
            inner = _interior(f["instance"], 2)  # 3x3 colours, each filtered over +-0.5 px
            stds_flat.append(std[inner & f["textureless"]])
            stds_tex.append(std[inner & ~f["textureless"] & ~f["sky"]])
    flat, tex = np.concatenate(stds_flat), np.concatenate(stds_tex)
    assert np.median(flat) <= 0.5 / 255 and np.quantile(flat, 0.9) <= 1.5 / 255, (np.median(flat) * 255)
    assert np.median(tex) >= 2 * max(np.median(flat), 0.5 / 255), (np.median(tex) * 255)
    # the test scene (testing/mask holds the moving-vehicle pixels)
    masks = [_mask(png_set / "testing" / "mask" / f"{j:06d}.png") for j in range(FRAMES)]
    assert sum(m.sum() >= 10 for m in masks) >= FRAMES / 2


def test_same_seed_same_bytes_other_seed_other_scene(jpg_set, tmp_path):
    again = S.generate(tmp_path / "again", ext="jpg", **SMALL)
    files = sorted(p.relative_to(jpg_set) for p in jpg_set.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    assert len(files) > 100
    for f in files:
        assert filecmp.cmp(jpg_set / f, again / f, shallow=False), f
    other = S.generate(tmp_path / "other", ext="jpg", **dict(SMALL, seed=SEED + 1, frames=2, val_scenes=0,
                                                                test_scenes=0))
    a = _img(jpg_set / "training" / "train_000" / "000000.jpg")
    b = _img(other / "training" / "train_000" / "000000.jpg")
    assert np.abs(a - b).mean() > 0.02
    assert not np.array_equal(np.loadtxt(jpg_set / "training/train_000/cam.txt"),
                              np.loadtxt(other / "training/train_000/cam.txt"))


def test_cli_and_ensure_generated(tmp_path):
    out = tmp_path / "cli"
    args = ["--out", str(out), "--scenes", "1", "--val-scenes", "0", "--test-scenes", "0", "--frames", "2",
            "--height", "16", "--width", "48", "--ext", "png", "--no-progress"]
    assert S.main(args) == 0
    assert (out / "training" / "train_000" / "000001.png").exists() and (out / "val.txt").read_text() == ""
    kw = dict(scenes=1, val_scenes=0, test_scenes=0, frames=2, height=16, width=48, ext="png", seed=0)
    assert S.is_generated(out, **kw) and not S.is_generated(out, **dict(kw, frames=3))
    stamp = (out / "meta.json").stat().st_mtime_ns
    S.ensure_generated(out, progress=False, **kw)  # already there: nothing rewritten
    assert (out / "meta.json").stat().st_mtime_ns == stamp
    S.ensure_generated(out, progress=False, **dict(kw, frames=3))  # other parameters: regenerated
    assert (out / "training" / "train_000" / "000002.png").exists()
    assert not (out / "training" / "train_000" / "flow" / "000002.npy").exists()


def test_texture_contrast_changes_only_the_textures(tmp_path):
    """``texture_contrast`` scales the textured surfaces only: the same geometry, motion, GT and
    masks, uniform surfaces unchanged, textured ones with more contrast; recorded in meta.json."""
    a, b = S.make_scene(3, "train", 0, 3), S.make_scene(3, "train", 0, 3, texture_contrast=3.0)
    fa, fb = S.render_frame(a, 1, 48, 160), S.render_frame(b, 1, 48, 160)
    for k in ("depth", "flow", "T", "moving", "dynamic", "sky", "textureless"):
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)
    tl = cv2.erode(fa["textureless"].astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert tl.sum() > 50
    np.testing.assert_allclose(fa["image"][tl], fb["image"][tl], atol=1e-6)
    # the texture is linear in its amplitude: I(3) - I(1) = 2 (I(2) - I(1)) (up to clipping to [0, 1])
    f2 = S.render_frame(S.make_scene(3, "train", 0, 3, texture_contrast=2.0), 1, 48, 160)
    road = (~fa["textureless"]) & (~fa["sky"]) & (fa["instance"] == 1)
    assert road.sum() > 500
    d3, d2 = (fb["image"] - fa["image"])[road], (f2["image"] - fa["image"])[road]
    assert np.abs(d3).mean() > 0.02  # the road's texture got stronger
    assert np.mean(np.abs(d3 - 2 * d2) < 1e-4) > 0.95
    out = S.generate(tmp_path / "c3", scenes=1, frames=2, height=24, width=64, test_scenes=0, val_scenes=0,
                     progress=False, texture_contrast=3.0)
    assert json.loads((out / "meta.json").read_text())["texture_contrast"] == 3.0
    assert S.is_generated(out, 1, 2, 24, 64, test_scenes=0, val_scenes=0, texture_contrast=3.0)
    assert not S.is_generated(out, 1, 2, 24, 64, test_scenes=0, val_scenes=0)
    same = dict(scenes=1, frames=2, height=24, width=64, test_scenes=0, val_scenes=0, progress=False)
    S.ensure_generated(out, **same, texture_contrast=3.0)  # kept: the same set
    assert json.loads((out / "meta.json").read_text())["texture_contrast"] == 3.0
    S.ensure_generated(out, **same)  # another contrast: regenerated
    assert "texture_contrast" not in json.loads((out / "meta.json").read_text())
    S.ensure_generated(out, **same, texture_contrast=3.0)  # and back
    assert json.loads((out / "meta.json").read_text())["texture_contrast"] == 3.0
    with pytest.raises(ValueError, match="texture_contrast"):
        S.generate(tmp_path / "bad", scenes=1, frames=2, height=24, width=64, progress=False, texture_contrast=0.0)


def test_meta_mismatches_names_each_differing_field():
    """The one comparison of a meta.json with generation parameters (is_generated and the data
    module's check): each differing field with (recorded, wanted); a missing texture_contrast is 1.0,
    any other missing field differs from every wanted value."""
    from dcpi.data.synthetic.write import meta_mismatches

    meta = {"scenes": 8, "frames": 3, "seed": 0}
    assert meta_mismatches(meta, scenes=8, frames=3, seed=0, texture_contrast=1.0) == {}
    assert meta_mismatches(meta, scenes=9, texture_contrast=3.0) == {"scenes": (8, 9), "texture_contrast": (1.0, 3.0)}
    assert meta_mismatches(meta, height=48) == {"height": (None, 48)}
    assert meta_mismatches({**meta, "texture_contrast": 3.0}, texture_contrast=3) == {}
