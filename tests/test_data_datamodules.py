"""dcpi.data.datamodules: the DataModules of every dataset (batches, presets, generation of the synthetic set,
LightningCLI-readable signatures, a data_root that is a file)."""
from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from dcpi.data import (
    DatasetError,
    FolderDataModule,
    FolderDataset,
    FolderTestDataset,
    KittiDataModule,
    Make3DDataModule,
    SyntheticDataModule,
)
from dcpi.data.check import check_data
from tests.datatrees import (
    DATE,
    DRIVE,
    FH,
    FOLDER,
    FW,
    KH,
    KW,
    SH,
    SW,
    TEST_KEYS,
    TRAIN_KEYS,
    errors_of,
    make_folder,
    make_kitti,
    make_make3d,
    write_lines,
)


def _check_train_batch(b, B, F, H, W, S=4):
    assert TRAIN_KEYS <= set(b)
    assert b["frames"].shape == (B, F, 3, H, W) and b["frames_aug"].shape == (B, F, 3, H, W)
    assert b["K"].shape == (B, 3, 3) and b["K_scales"].shape == (B, S, 3, 3) and b["frame_ids"].shape == (B, F)
    assert b["flipped"].dtype == torch.bool and b["index"].dtype == torch.int64


def _check_test_batch(b, H, W, gt_hw):
    assert TEST_KEYS <= set(b)
    assert b["image"].shape == (1, 3, H, W) and b["depth_gt"].shape == (1, 1, *gt_hw) and b["K"].shape == (1, 3, 3)


def test_kitti_datamodule_batches(kitti_root, tmp_path):
    sd = tmp_path / "eigen_zhou"
    write_lines(sd / "train_files.txt", [f"{FOLDER} {i} {s}" for i in (1, 2, 3) for s in "lr"])
    write_lines(sd / "val_files.txt", [f"{FOLDER} 2 l"])
    td = tmp_path / "eigen"
    write_lines(td / "test_files.txt", [f"{FOLDER} 2 l"])
    dm = KittiDataModule(str(kitti_root), str(sd), height=32, width=96, batch_size=4, num_workers=0,
                         test_split_dir=str(td), seed=0)
    dm.setup("fit")
    dm.setup("test")
    _check_train_batch(next(iter(dm.train_dataloader())), 4, 3, 32, 96)
    _check_train_batch(next(iter(dm.val_dataloader())), 1, 3, 32, 96)
    _check_test_batch(next(iter(dm.test_dataloader())), 32, 96, (KH, KW))
    assert len(dm.predict_dataloader()) == 1


def test_kitti_datamodule_reads_the_release_pseudo_depth(tmp_path, capsys):
    """Issue #14: ``pseudo_depth: leres_depth`` reads ``image_0X/data/leres_depth/<frame>.png``
    (the release's LeReS output next to the images), flipped with the frames; configs/kitti.yaml
    turns it and the normal loss (0.01) on."""
    import shutil

    import yaml

    root = make_kitti(tmp_path / "kitti")
    rng = np.random.default_rng(3)
    pd = {}
    for cam in (2, 3):
        d = root / DATE / DRIVE / f"image_0{cam}" / "data" / "leres_depth"
        d.mkdir()
        for i in range(5):
            pd[cam, i] = rng.integers(1, 60000, (KH, KW)).astype(np.uint16)
            cv2.imwrite(str(d / f"{i:010d}.png"), pd[cam, i])
    sd = tmp_path / "eigen_zhou"
    write_lines(sd / "train_files.txt", [f"{FOLDER} {i} {s}" for i in (1, 2, 3) for s in "lr"])
    write_lines(sd / "val_files.txt", [f"{FOLDER} 2 r"])
    cfg = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs/data/kitti.yaml").read_text())["init_args"]
    assert cfg["pseudo_depth"] == "leres_depth"
    dm = KittiDataModule(str(root), str(sd), height=KH, width=KW, batch_size=2, num_workers=0, seed=0,
                         pseudo_depth=cfg["pseudo_depth"], flip_p=0.0)
    dm.setup("fit")
    val = dm.val_set[0]  # frame 2 of camera 3, at the stored size: the file as it is
    assert val["pseudo_depth"].shape == (1, KH, KW) and val["pseudo_depth"].dtype == torch.float32
    assert torch.equal(val["pseudo_depth"][0], torch.from_numpy(pd[3, 2].astype(np.float32)))
    b = next(iter(dm.train_dataloader()))
    assert b["pseudo_depth"].shape == (2, 1, KH, KW) and (b["pseudo_depth"] > 0).all()
    # flipped samples flip their pseudo depth with the frames
    flipped = KittiDataModule(str(root), str(sd), height=KH, width=KW, num_workers=0, pseudo_depth="leres_depth",
                              flip_p=1.0, jitter_p=0.0)
    flipped.setup("fit")
    i = next(k for k in range(len(flipped.train_set)) if flipped.train_set[k]["flipped"])
    assert torch.equal(flipped.train_set[i]["pseudo_depth"], dm.train_set[i]["pseudo_depth"].flip(-1))
    # a missing file is an error naming it
    shutil.rmtree(root / DATE / DRIVE / "image_02" / "data" / "leres_depth")
    with pytest.raises(DatasetError, match="leres_depth"):
        dm.train_set[0]
    # the config: the release's KITTI script (normal loss 0.01 on the leres_depth pseudo depth)
    with pytest.raises(SystemExit):
        from dcpi import cli

        cli.main(["fit", "--config", str(Path(__file__).resolve().parents[1] / "configs/kitti.yaml"), "--print_config"])
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["model"]["init_args"]["loss"]["normal_weight"] == 0.01
    assert printed["data"]["init_args"]["pseudo_depth"] == "leres_depth"


def _preset(name: str, **kw) -> FolderDataModule:
    """``configs/data/<name>.yaml`` (a preset of FolderDataModule) with ``kw`` on top."""
    import yaml

    doc = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs" / "data" / f"{name}.yaml").read_text())
    assert doc["class_path"] == "dcpi.data.FolderDataModule"
    return FolderDataModule(**{**doc["init_args"], **kw})


@pytest.mark.parametrize("name,fmt,gt_hw", [("ddad", "sparse_npz", (FH, FW)), ("nuscenes", "points", (900, 1600)),
                                           ("waymo", "points", (1280, 1920)), ("diml", "npy", (FH, FW))])
def test_folder_presets_batches(tmp_path, name, fmt, gt_hw):
    root = make_folder(tmp_path / "f", fmt, gt_hw=gt_hw)
    dm = _preset(name, data_root=str(root), height=16, width=48, batch_size=2, num_workers=0, pseudo_depth=None)
    assert dm.ds_kwargs["gt_format"] == fmt and dm.eval_protocol == name
    if fmt == "points":
        assert dm.ds_kwargs["gt_size"] == gt_hw
    dm.setup("fit")
    dm.setup("test")
    _check_train_batch(next(iter(dm.train_dataloader())), 2, 3, 16, 48)
    _check_train_batch(next(iter(dm.val_dataloader())), 2, 3, 16, 48)
    with pytest.warns(UserWarning, match="nominal K"):
        _check_test_batch(next(iter(dm.test_dataloader())), 16, 48, gt_hw)


def test_synthetic_datamodule_batches(tiny_synthetic, tmp_path, caplog):
    dm = SyntheticDataModule(str(tiny_synthetic), batch_size=2, num_workers=0)
    dm.setup("fit")
    dm.setup("test")
    b = next(iter(dm.train_dataloader()))
    _check_train_batch(b, 2, 3, SH, SW)
    assert b["depth_gt"].shape == (2, 1, SH, SW) and b["flow_gt"].shape == (2, 2, SH, SW) and b["pose_gt"].shape == (2, 4, 4)
    assert b["dynamic_mask"].dtype == torch.bool
    _check_train_batch(next(iter(dm.val_dataloader())), 2, 3, SH, SW)
    t = next(iter(dm.test_dataloader()))
    _check_test_batch(t, SH, SW, (SH, SW))
    assert t["eval_mask"].dtype == torch.bool and t["dynamic_mask"].shape == (1, 1, SH, SW)
    sky = cv2.imread(str(tiny_synthetic / "testing/sky/000000.png"), cv2.IMREAD_UNCHANGED) > 0
    assert torch.equal(t["eval_mask"][0, 0], torch.from_numpy(~sky))
    # prepare_data generates a missing set when asked to (here: a tiny one), and says so
    out = tmp_path / "gen"
    kw = dict(scenes=1, val_scenes=0, test_scenes=0, frames=3, height=16, width=48, num_workers=0)
    with pytest.raises(DatasetError, match="generate: true") as ei:  # a mistyped data_root generates nothing
        SyntheticDataModule(str(out), **kw).prepare_data()
    assert str(out) in str(ei.value) and not out.exists()
    dm2 = SyntheticDataModule(str(out), generate=True, **kw)
    with caplog.at_level(logging.WARNING, logger="dcpi.data.datamodules"):
        dm2.prepare_data()
    assert [r.getMessage() for r in caplog.records if "generating the synthetic set" in r.getMessage()] == [
        f"generating the synthetic set in {out} (scenes=1, val_scenes=0, test_scenes=0, frames=3, height=16, width=48)"]
    assert (out / "train.txt").is_file() and (out / "training/train_000/cam.txt").is_file()
    with pytest.warns(UserWarning, match="validation is switched off"):
        dm2.setup("fit")
    assert dm2.val_dataloader() == [] and len(dm2.train_set) == 1
    assert dm2.has_val_set is False and dm2.val_has_depth_gt is False


def test_synthetic_datamodule_generates_the_asked_contrast_and_refuses_a_set_made_otherwise(tmp_path):
    """texture_contrast reaches the generator; an existing set whose meta.json disagrees with a
    generation parameter that the config gives is an error naming that file and field, and the
    set is left as it was."""
    import json

    out = tmp_path / "tc"
    kw = dict(scenes=1, val_scenes=0, test_scenes=0, frames=3, height=16, width=48, num_workers=0)
    SyntheticDataModule(str(out), generate=True, texture_contrast=3.0, **kw).prepare_data()
    meta = json.loads((out / "meta.json").read_text())
    assert meta["texture_contrast"] == 3.0 and meta["frames"] == 3
    # the contrast reached the renderer: the same scene at the default contrast has other pixels
    # (what the contrast does to the textures is tested in tests/test_synthetic.py)
    ref = tmp_path / "ref"
    SyntheticDataModule(str(ref), generate=True, **kw).prepare_data()
    a = cv2.imread(str(out / "training/train_000/000000.jpg")).astype(np.float32)
    b = cv2.imread(str(ref / "training/train_000/000000.jpg")).astype(np.float32)
    assert np.abs(a - b).mean() > 1.0
    SyntheticDataModule(str(out), texture_contrast=3.0, **kw).prepare_data()  # matches: no error
    SyntheticDataModule(str(out), num_workers=0).prepare_data()  # nothing asked: nothing checked
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    for bad, field in ((dict(texture_contrast=1.0), "texture_contrast=1.0"), (dict(frames=4), "frames=4"),
                       (dict(gen_seed=5), "gen_seed=5"), (dict(scenes=2), "scenes=2")):
        args = {**kw, **bad}
        with pytest.raises(DatasetError, match=field) as ei:
            SyntheticDataModule(str(out), generate=True, **args).prepare_data()
        assert str(out / "meta.json") in str(ei.value) and ei.value.path == str(out / "meta.json")
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before  # nothing regenerated or removed
    with pytest.raises(ValueError, match="texture_contrast must be > 0"):
        SyntheticDataModule(str(out), texture_contrast=0.0)


def test_make3d_datamodule_batches(tmp_path):
    dm = Make3DDataModule(str(make_make3d(tmp_path / "m")), height=16, width=32, num_workers=0)
    dm.setup("test")
    _check_test_batch(next(iter(dm.test_dataloader())), 16, 32, (55, 305))
    with pytest.raises(RuntimeError, match="no training data"):
        dm.train_dataloader()


def test_datamodule_signatures_are_lightningcli_readable():
    jsonargparse = pytest.importorskip("jsonargparse")
    p = jsonargparse.ArgumentParser()
    p.add_class_arguments(FolderDataModule, "data")
    cfg = p.parse_args(["--data.data_root=/x", "--data.frame_ids=[0,-2,2]", "--data.gt_format=points",
                        "--data.gt_size=[900,1600]", "--data.eval_protocol=nuscenes"])
    assert cfg.data.gt_size == (900, 1600) and cfg.data.height == 192 and cfg.data.frame_ids == [0, -2, 2]
    with pytest.raises(SystemExit):  # the GT formats are a Literal: a typo is a parse error
        p.parse_args(["--data.data_root=/x", "--data.gt_format=npz"])
    assert cfg.data.batch_size == 12 and cfg.data.allow_missing_neighbors is False
    p = jsonargparse.ArgumentParser()
    p.add_class_arguments(KittiDataModule, "data")
    cfg = p.parse_args(["--data.data_root=/x", "--data.split_dir=/y"])
    assert (cfg.data.height, cfg.data.width, cfg.data.frame_ids) == (192, 640, [0, -1, 1])
    for cls in (FolderDataModule, SyntheticDataModule, Make3DDataModule):
        q = jsonargparse.ArgumentParser()
        q.add_class_arguments(cls, "data")


def test_a_data_root_that_is_a_file_is_reported_as_a_file_by_every_datamodule(tmp_path):
    f = tmp_path / "data.tar"
    f.write_bytes(b"not a folder")
    for make in (lambda: FolderDataset(str(f), "train", FH, FW), lambda: FolderTestDataset(str(f), FH, FW)):
        with pytest.raises(DatasetError, match=f"{f} is a file, not a folder"):
            make()
    sd = tmp_path / "eigen_zhou"
    write_lines(sd / "train_files.txt", [f"{FOLDER} 1 l"])
    write_lines(sd / "test_files.txt", [f"{FOLDER} 1 l"])
    modules = {
        "fit": [FolderDataModule(str(f), num_workers=0), SyntheticDataModule(str(f), num_workers=0),
                KittiDataModule(str(f), str(sd), num_workers=0)],
        "test": [Make3DDataModule(str(f), num_workers=0)],
    }
    for stage, dms in modules.items():
        for dm in dms:
            with pytest.raises(DatasetError, match=f"{f} is a file, not a folder"):
                dm.setup(stage)
            errors = errors_of(check_data(dm, stages=(stage,)))
            assert list(errors) == [str(f)] and "is a file, not a folder" in errors[str(f)], (type(dm), errors)
    # a missing root still says missing; a KITTI root that exists still works
    with pytest.raises(DatasetError, match="missing dataset root"):
        FolderDataset(str(tmp_path / "nope"), "train", FH, FW)
    kroot = make_kitti(tmp_path / "k")
    assert len(KittiDataModule(str(kroot), str(sd), 16, 48, num_workers=0).make_dataset("train")) == 1


# ---------------------------------------------------------------------------------------------
# frames and GT missing from the synthetic set
# ---------------------------------------------------------------------------------------------
def test_missing_frame_in_the_synthetic_set_and_missing_gt_extras(tiny_synthetic, tmp_path):
    import shutil

    root = tmp_path / "set"
    shutil.copytree(tiny_synthetic, root)
    (root / "training/train_000/000002.jpg").unlink()
    dm = SyntheticDataModule(str(root), num_workers=0)
    with pytest.raises(DatasetError, match="000002.jpg missing between 000001.jpg and 000003.jpg") as ei:
        dm.setup("fit")
    assert str(root / "training/train_000") in str(ei.value)
    shutil.rmtree(root)
    shutil.copytree(tiny_synthetic, root)
    gone = root / "training/train_000/depth/000002.npy"
    gone.unlink()
    with pytest.raises(DatasetError, match="missing GT") as ei:
        SyntheticDataModule(str(root), num_workers=0).setup("fit")
    assert str(gone) in str(ei.value)
