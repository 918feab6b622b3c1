"""The data check (issue 18): every file a run would read, every problem at once."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dcpi.data import DatasetError, FolderDataModule, KittiDataModule, SyntheticDataModule
from dcpi.data.check import DataProblem, check_data
from tests.datatrees import FH, FOLDER, FW, make_folder, make_kitti, restore_at, write_lines


def _break_folder(root):
    """Five problems in five places, of five kinds."""
    bad = {}
    p = root / "training/scene_a/000002.jpg"  # a truncated frame (in 3 snippets: reported once)
    p.write_bytes(p.read_bytes()[:300])
    bad["truncated"] = p
    p = root / "training/scene_b/cam.txt"  # bad intrinsics: scene_b cannot be indexed (train and val)
    p.write_text("40 0 nan\n0 40 11.5\n0 0 1\n")
    bad["cam"] = p
    p = root / "testing/depth/000000.npy"  # unusable test GT
    np.save(p, np.zeros((FH, FW), np.float32))
    bad["gt"] = p
    p = root / "testing/depth/000001.npy"  # NaN GT: a warning
    g = np.full((FH, FW), 5.0, np.float32)
    g[0] = np.nan
    np.save(p, g)
    bad["nan"] = p
    return bad


def test_check_data_reports_every_problem_at_once(tmp_path):
    root = make_folder(tmp_path / "f")
    dm = FolderDataModule(str(root), height=16, width=48, num_workers=0, test_intrinsics=[0.5, 1.6, 0.5, 0.5])
    assert check_data(dm) == []
    bad = _break_folder(root)
    for workers in (1, 2):
        problems = check_data(dm, num_workers=workers)
        assert all(isinstance(p, DataProblem) for p in problems)
        errors = {p.path: p.problem for p in problems if p.severity == "error"}
        warns = [p for p in problems if p.severity == "warning"]
        assert set(errors) == {str(bad["truncated"]), str(bad["cam"]), str(bad["gt"])}, problems
        assert "truncated image" in errors[str(bad["truncated"])]
        assert "NaN or inf" in errors[str(bad["cam"])]
        assert "no valid depth" in errors[str(bad["gt"])]
        assert [w.path for w in warns] == [str(bad["nan"])] and "NaN or inf" in warns[0].problem
    # stages: only what that stage reads
    assert {p.path for p in check_data(dm, stages=("test",))} == {str(bad["gt"]), str(bad["nan"])}
    with pytest.raises(ValueError, match="unknown stage"):
        check_data(dm, stages=("train",))


def test_check_true_raises_one_error_listing_every_problem_in_setup(tmp_path):
    root = make_folder(tmp_path / "f")
    bad = _break_folder(root)
    (root / "training/scene_a/000004.jpg").unlink()  # and a frame missing from scene_a
    dm = FolderDataModule(str(root), height=16, width=48, num_workers=2, check=True,
                          test_intrinsics=[0.5, 1.6, 0.5, 0.5])
    with pytest.raises(DatasetError, match=r"data check of FolderDataModule \(fit\): 3 problem\(s\)") as ei:
        dm.setup("fit")
    msg = str(ei.value)
    assert str(bad["cam"]) in msg and "000004.jpg missing between 000003.jpg and 000005.jpg" in msg
    assert str(bad["truncated"]) in msg  # scene_a is still read, without the snippets that bridge the gap
    assert len(ei.value.problems) == 3
    with pytest.raises(DatasetError, match="1 problem") as ei:
        dm.setup("test")
    assert str(bad["gt"]) in str(ei.value) and str(bad["nan"]) not in str(ei.value)  # a warning does not stop
    # without check, fit stops at the index problems: the truncated frame is not read yet
    with pytest.raises(DatasetError) as ei:
        FolderDataModule(str(root), height=16, width=48, num_workers=0).setup("fit")
    assert str(bad["truncated"]) not in str(ei.value)


def test_check_data_kitti_velodyne_calibration_and_missing_val(tmp_path):
    root = make_kitti(tmp_path / "k")
    sd = tmp_path / "eigen_zhou"
    write_lines(sd / "train_files.txt", [f"{FOLDER} {i} l" for i in (1, 2, 3)])
    write_lines(sd / "test_files.txt", [f"{FOLDER} 2 l"])
    dm = KittiDataModule(str(root), str(sd), height=16, width=48, num_workers=0)
    problems = check_data(dm)
    assert [(p.severity, "validation is switched off" in p.problem) for p in problems] == [("warning", True)]
    velo = root / FOLDER / "velodyne_points/data/0000000002.bin"
    velo.write_bytes(velo.read_bytes() + b"\x00")
    img = root / FOLDER / "image_02/data/0000000003.png"
    img.write_bytes(img.read_bytes()[:200])
    errors = [p for p in check_data(dm) if p.severity == "error"]
    assert {p.path for p in errors} == {str(velo), str(img)}, errors


def test_check_data_on_a_clean_synthetic_set_and_a_mistyped_root(tiny_synthetic, tmp_path):
    dm = SyntheticDataModule(str(tiny_synthetic), num_workers=0, test_batch_size=2)  # check_data only reads
    assert check_data(dm, num_workers=2) == []
    typo = SyntheticDataModule(str(tmp_path / "sett"), num_workers=0)
    [p] = check_data(typo)
    assert p.path == str(tmp_path / "sett") and "generate: true" in p.problem and not (tmp_path / "sett").exists()


def test_check_data_reports_gt_sizes_that_cannot_share_a_test_batch(tmp_path):
    root = make_folder(tmp_path / "f")
    g = np.zeros((2 * FH, 2 * FW), np.float32)
    g[1, 1] = 3.0
    np.save(root / "testing/depth/000001.npy", g)
    kw = dict(height=16, width=48, num_workers=0, test_intrinsics=[0.5, 1.6, 0.5, 0.5])
    assert check_data(FolderDataModule(str(root), **kw), stages=("test",)) == []  # test_batch_size 1
    [p] = check_data(FolderDataModule(str(root), test_batch_size=2, **kw), stages=("test",))
    assert "GT maps of different sizes in test batch 0" in p.problem and f"{2 * FH}x{2 * FW}" in p.problem


def test_check_and_generate_are_lightningcli_arguments():
    jsonargparse = pytest.importorskip("jsonargparse")
    for cls, extra in ((SyntheticDataModule, ["--data.generate=true"]), (FolderDataModule, ["--data.data_root=/x"]),
                       (KittiDataModule, ["--data.data_root=/x", "--data.split_dir=/s"])):
        p = jsonargparse.ArgumentParser()
        p.add_class_arguments(cls, "data")
        cfg = p.parse_args(extra + ["--data.check=true"])
        assert cfg.data.check is True
        if cls is SyntheticDataModule:
            assert cfg.data.generate is True


def test_cli_check_prints_each_of_these_problems(tiny_synthetic, tmp_path, capsys):
    import shutil

    from dcpi import cli
    from tests.conftest import synthetic_data_args

    config = str(Path(__file__).resolve().parents[1] / "configs" / "synthetic.yaml")
    bad = tmp_path / "bad"
    shutil.copytree(tiny_synthetic, bad)
    train = write_lines(bad / "train.txt", ["train_000", "train_000"])  # a duplicate line
    val = write_lines(bad / "val.txt", ["val_000", "../../elsewhere/val_000"])  # outside data_root
    shutil.copytree(bad / "training/val_000", tmp_path / "elsewhere/val_000")
    scene = bad / "training/val_000"
    for p in sorted(scene.glob("*.jpg"))[2:]:  # 2 frames left: shorter than a snippet
        p.unlink()
    h, w = restore_at(bad / "training/train_000", 2.0)  # stored at 2x, cam.txt as it was
    assert cli.main(["check", "--config", config, *synthetic_data_args(bad)]) == 1
    cap = capsys.readouterr()
    lines = cap.out.splitlines()
    assert any(ln.startswith(f"warning: scene list {train}: 1 duplicate line(s) dropped") for ln in lines), cap.out
    assert "line 2 ('train_000') repeats line 1 ('train_000')" in cap.out
    assert f"scene list {val}, line 2: '../../elsewhere/val_000' resolves to" in cap.out
    assert any(ln.startswith(f"warning: scene {scene} has 2 frame(s)") for ln in lines), cap.out
    assert f"warning: intrinsics {bad / 'training/train_000/cam.txt'} do not fit the {h}x{w} (HxW)" in cap.out
    # val.txt has no scene left that gives a snippet: what a run would stop at
    assert f"no training snippets from scene list {val}" in cap.out
    assert "check: 2 error(s), 3 warning(s)" in cap.err, cap.out
