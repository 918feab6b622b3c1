"""Bad input of the folder format that passed silently (issue 39, second round): intrinsics that do
not fit a scene stored at another size, duplicate split lines, scenes shorter than a snippet,
split entries outside ``data_root`` and a ``data_root`` that is a file. Each case writes a tiny
dataset in the real on-disk layout (``tests.test_data.make_folder``) and breaks one thing."""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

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
from dcpi.data.io import DataWarning
from tests.test_data import FH, FOLDER, FOLDER_K, FW, SPLITS, make_folder, make_kitti, write_lines

#: test intrinsics given so that the nominal-K warning does not mix with the ones looked for
TEST_K = [0.5, 1.6, 0.5, 0.5]


def _dm(root: Path, **kw) -> FolderDataModule:
    return FolderDataModule(str(root), height=16, width=48, num_workers=0, test_intrinsics=TEST_K, **kw)


def _warnings_of(problems) -> dict:
    return {p.path: p.problem for p in problems if p.severity == "warning"}


def _errors_of(problems) -> dict:
    return {p.path: p.problem for p in problems if p.severity == "error"}


def _data_warnings(fn):
    """(result of ``fn()``, the DataWarning messages it issued)."""
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        out = fn()
    return out, [str(w.message) for w in rec if issubclass(w.category, DataWarning)]


# ---------------------------------------------------------------------------------------------
# 4. cam.txt that does not fit the stored images
# ---------------------------------------------------------------------------------------------
def _K(fx, fy, cx, cy) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


#: published intrinsics at the native size (H, W) of each camera
REAL_CAMERAS = {
    "kitti_2011_09_26": (_K(721.5377, 721.5377, 609.5593, 172.854), (375, 1242)),
    "kitti_2011_09_30": (_K(707.0912, 707.0912, 601.8873, 183.1104), (370, 1226)),
    "kitti_2011_10_03": (_K(718.856, 718.856, 607.1928, 185.2157), (376, 1241)),
    "ddad_camera_01": (_K(2181.5, 2181.5, 928.0, 615.9), (1216, 1936)),
    "nuscenes_cam_front": (_K(1266.417, 1266.417, 816.267, 491.507), (900, 1600)),
    "waymo_front": (_K(2055.6, 2055.6, 939.7, 641.1), (1280, 1920)),
    "cityscapes": (_K(2262.52, 2265.30, 1096.98, 513.137), (1024, 2048)),
    "nyu_v2": (_K(518.86, 519.47, 325.58, 253.74), (480, 640)),
}


@pytest.mark.parametrize("name", sorted(REAL_CAMERAS))
def test_the_intrinsics_rule_passes_real_cameras_and_catches_unscaled_k(name):
    from dcpi.data.base import intrinsics_problem

    K, (h, w) = REAL_CAMERAS[name]
    assert intrinsics_problem(K, (h, w)) is None
    for th, tw in ((192, 640), (384, 640), (288, 512), (320, 480), (128, 416)):  # resized, K scaled along
        Ks = K.copy()
        Ks[0] *= tw / w
        Ks[1] *= th / h
        assert intrinsics_problem(Ks, (th, tw)) is None, (th, tw)
    cropped = K.copy()
    cropped[1, 2] -= h // 3  # the top third cut off (a crop on one side moves cy only)
    assert intrinsics_problem(cropped, (h - h // 3, w)) is None
    for s in (2.0, 0.5):  # the images stored at 2x / 0.5x, K not rescaled
        why = intrinsics_problem(K, (round(h * s), round(w * s)))
        assert why is not None and "without rescaling K" in why, (s, why)
    normalised = np.array([[K[0, 0] / w, 0, 0.5], [0, K[1, 1] / h, 0.5], [0, 0, 1]])
    assert "normalised" in intrinsics_problem(normalised, (h, w))


def _restore_at(scene_dir: Path, factor: float) -> tuple[int, int]:
    """Re-store every frame of a scene at ``factor`` times its size (cam.txt left as it is)."""
    for p in sorted(scene_dir.glob("*.jpg")):
        img = cv2.imread(str(p))
        cv2.imwrite(str(p), cv2.resize(img, None, fx=factor, fy=factor, interpolation=cv2.INTER_AREA))
    return cv2.imread(str(next(scene_dir.glob("*.jpg")))).shape[:2]


def test_a_scene_resized_without_its_cam_txt_warns_in_training_and_in_the_check(tmp_path):
    root = make_folder(tmp_path / "f")
    dm = _dm(root, batch_size=2)
    assert check_data(dm) == []
    big = _restore_at(root / "training/scene_a", 2.0)
    small = _restore_at(root / "training/scene_b", 0.5)
    assert big == (2 * FH, 2 * FW) and small == (FH // 2, FW // 2)
    cam_a, cam_b = root / "training/scene_a/cam.txt", root / "training/scene_b/cam.txt"
    # the check reports each scene once, naming its cam.txt and the stored size
    warns = _warnings_of(check_data(dm))
    assert set(warns) == {str(cam_a), str(cam_b)}, warns
    assert f"{2 * FH}x{2 * FW} (HxW)" in warns[str(cam_a)] and "without rescaling K" in warns[str(cam_a)]
    assert f"{FH // 2}x{FW // 2} (HxW)" in warns[str(cam_b)]
    # a training run warns too (the training loader), once per scene, and goes on with K as stored
    dm.setup("fit")
    loader = dm.train_dataloader()
    batches, msgs = _data_warnings(lambda: list(loader))
    assert len(batches) == len(dm.train_set) // dm.batch_size
    assert sorted(m.split(" do not fit")[0] for m in msgs) == [f"intrinsics {cam_a}", f"intrinsics {cam_b}"], msgs
    assert all("K is used as it is" in m for m in msgs)
    _, again = _data_warnings(lambda: [dm.train_set[i] for i in range(len(dm.train_set))])
    assert again == []  # once per cam.txt and size


def test_a_test_cam_file_that_does_not_fit_the_test_images_is_reported(tmp_path):
    root = make_folder(tmp_path / "f")
    np.savetxt(root / "testing/cam.txt", FOLDER_K * [[2], [2], [1]])  # K of images at 2x
    ds = FolderTestDataset(str(root), FH, FW)
    _, msgs = _data_warnings(lambda: ds[0])
    assert len(msgs) == 1 and str(root / "testing/cam.txt") in msgs[0] and f"{FH}x{FW}" in msgs[0]
    assert str(root / "testing/cam.txt") in _warnings_of(check_data(FolderDataModule(str(root), 16, 48, num_workers=0),
                                                                    stages=("test",)))


# ---------------------------------------------------------------------------------------------
# 5. duplicate lines of split files and scene lists
# ---------------------------------------------------------------------------------------------
def test_a_duplicate_scene_list_line_is_dropped_with_a_warning_and_reported(tmp_path):
    root = make_folder(tmp_path / "f")
    clean = len(FolderDataset(str(root), "train", FH, FW))
    lst = write_lines(root / "train.txt", ["scene_a", "scene_b", "", "scene_a/"])
    ds, msgs = _data_warnings(lambda: FolderDataset(str(root), "train", FH, FW))
    assert len(ds) == clean  # scene_a is not counted twice
    assert len(msgs) == 1 and str(lst) in msgs[0] and "dropped" in msgs[0]
    assert "line 4 ('scene_a/') repeats line 1 ('scene_a')" in msgs[0]
    warns = _warnings_of(check_data(_dm(root), stages=("fit",)))
    assert "line 4" in warns[str(lst)] and "line 1" in warns[str(lst)]


def test_duplicate_split_file_lines_are_dropped_with_a_warning_and_reported(tmp_path):
    root = make_folder(tmp_path / "f")
    split = write_lines(tmp_path / "train_files.txt",
                        ["scene_a 1 l", "scene_a 2 l", "scene_b 2 l", "scene_a 000001 l", "scene_a 2 r"])
    ds, msgs = _data_warnings(lambda: FolderDataset(str(root), "train", FH, FW, split_file=str(split)))
    assert len(ds) == 3 and [d.name for d, *_ in ds.samples] == ["scene_a", "scene_a", "scene_b"]
    assert len(msgs) == 1 and str(split) in msgs[0] and "2 duplicate line(s) dropped" in msgs[0]
    assert "line 4 ('scene_a 000001 l') repeats line 1 ('scene_a 1 l')" in msgs[0]
    assert "line 5 ('scene_a 2 r') repeats line 2" in msgs[0]  # the side reads the same frame here
    warns = _warnings_of(check_data(_dm(root, train_split=str(split)), stages=("fit",)))
    assert "line 4" in warns[str(split)] and "line 1" in warns[str(split)]
    test_split = write_lines(tmp_path / "test_files.txt", ["color 000000 l", "color 1 l", "color 0 l"])
    ts, msgs = _data_warnings(lambda: FolderTestDataset(str(root), FH, FW, split_file=str(test_split),
                                                        test_intrinsics=TEST_K))
    assert len(ts) == 2 and len(msgs) == 1 and "line 3 ('color 0 l') repeats line 1" in msgs[0]


@pytest.mark.skipif(not SPLITS.is_dir(), reason=f"split files not found at {SPLITS} (../shared/data/splits)")
def test_no_line_of_the_real_split_files_is_a_duplicate_or_outside():
    from dcpi.data.splits import drop_duplicate_lines, entry_outside, read_split_file

    files = sorted(SPLITS.rglob("*.txt"))
    assert files
    for f in files:
        lines = read_split_file(f)
        kitti = lines[0].folder.startswith("2011_")  # KITTI raw: l and r of one frame are two cameras
        kept, msgs = _data_warnings(lambda lines=lines, f=f, kitti=kitti: drop_duplicate_lines(lines, f, ignore_side=not kitti))
        assert kept == lines and msgs == [], f
        assert [ln for ln in lines if entry_outside("/data/root/training", ln.folder)] == [], f


# ---------------------------------------------------------------------------------------------
# 6. scenes with fewer frames than a snippet
# ---------------------------------------------------------------------------------------------
def test_a_scene_shorter_than_a_snippet_warns_with_its_frame_count_and_is_reported(tmp_path):
    root = make_folder(tmp_path / "f")
    short = root / "training/scene_c"
    short.mkdir()
    np.savetxt(short / "cam.txt", FOLDER_K)
    for i in range(2):
        (short / f"{i:06d}.jpg").write_bytes((root / f"training/scene_a/{i:06d}.jpg").read_bytes())
    write_lines(root / "train.txt", ["scene_a", "scene_b", "scene_c"])
    ds, msgs = _data_warnings(lambda: FolderDataset(str(root), "train", FH, FW))
    assert len(ds) == 4 + 2
    assert len(msgs) == 1 and str(short) in msgs[0] and "2 frame(s)" in msgs[0] and "the 3 a snippet spans" in msgs[0]
    warns = _warnings_of(check_data(_dm(root), stages=("fit",)))
    assert "2 frame(s)" in warns[str(short)]
    # with stride 2 a snippet spans 5 frames: scene_b (4 frames) is short as well
    ds, msgs = _data_warnings(lambda: FolderDataset(str(root), "train", FH, FW, stride=2))
    assert len(ds) == 6 - 4
    assert sorted(m.split(" has ")[0] for m in msgs) == [f"scene {root / 'training/scene_b'}", f"scene {short}"]
    assert any("4 frame(s)" in m and "the 5 a snippet spans" in m and "stride 2" in m for m in msgs), msgs


# ---------------------------------------------------------------------------------------------
# 7. split entries outside data_root
# ---------------------------------------------------------------------------------------------
def _elsewhere(tmp_path: Path, root: Path) -> Path:
    """A valid scene outside the dataset root (a copy of scene_a)."""
    import shutil

    out = tmp_path / "elsewhere" / "scene"
    shutil.copytree(root / "training/scene_a", out)
    return out


def test_split_entries_outside_the_data_root_are_errors_naming_file_and_line(tmp_path):
    root = make_folder(tmp_path / "f")
    other = _elsewhere(tmp_path, root)
    rel = os.path.relpath(other, root / "training")
    assert rel.startswith("..") and (root / "training" / rel).is_dir()  # readable if allowed
    split = write_lines(tmp_path / "train_files.txt", ["scene_a 1 l", f"{rel} 2 l", f"{other} 3 l"])
    with pytest.raises(DatasetError, match="2 entries of split file") as ei:
        FolderDataset(str(root), "train", FH, FW, split_file=str(split))
    msg = str(ei.value)
    assert f"split file {split}, line 2: '{rel}' resolves to {os.path.normpath(other)}, outside" in msg
    assert f"split file {split}, line 3: '{other}' is an absolute path" in msg
    lst = write_lines(root / "train.txt", ["scene_a", "../../elsewhere/scene"])
    with pytest.raises(DatasetError, match=f"scene list {lst}, line 2: '../../elsewhere/scene' resolves to"):
        FolderDataset(str(root), "train", FH, FW)
    test_split = write_lines(tmp_path / "test_files.txt", ["color 0 l", "../training/scene_a 1 l"])
    with pytest.raises(DatasetError, match=f"split file {test_split}, line 2: '../training/scene_a' resolves"):
        FolderTestDataset(str(root), FH, FW, split_file=str(test_split))
    # the check reports each line as an error and still checks the rest
    problems = [p for p in check_data(_dm(root, train_split=str(split)), stages=("fit",)) if p.severity == "error"]
    assert sorted(p.problem.split(": ")[0] for p in problems) == [f"split file {split}, line 2",
                                                                   f"split file {split}, line 3"]


def test_scene_folders_that_are_symlinks_elsewhere_still_work(tmp_path):
    root = make_folder(tmp_path / "f")
    other = _elsewhere(tmp_path, root)
    (root / "training/linked").symlink_to(other, target_is_directory=True)
    split = write_lines(tmp_path / "train_files.txt", ["linked 1 l", "./scene_b/ 2 l"])
    assert len(FolderDataset(str(root), "train", FH, FW, split_file=str(split))) == 2
    write_lines(root / "train.txt", ["linked", "scene_b"])
    assert len(FolderDataset(str(root), "train", FH, FW)) == 4 + 2
    link_root = tmp_path / "root_link"  # a data_root that is itself a symbolic link
    link_root.symlink_to(root, target_is_directory=True)
    assert len(FolderDataset(str(link_root), "train", FH, FW, split_file=str(split))) == 2


# ---------------------------------------------------------------------------------------------
# 13. a data_root that is a file
# ---------------------------------------------------------------------------------------------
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
            errors = _errors_of(check_data(dm, stages=(stage,)))
            assert list(errors) == [str(f)] and "is a file, not a folder" in errors[str(f)], (type(dm), errors)
    # a missing root still says missing; a KITTI root that exists still works
    with pytest.raises(DatasetError, match="missing dataset root"):
        FolderDataset(str(tmp_path / "nope"), "train", FH, FW)
    kroot = make_kitti(tmp_path / "k")
    assert len(KittiDataModule(str(kroot), str(sd), 16, 48, num_workers=0).make_dataset("train")) == 1


# ---------------------------------------------------------------------------------------------
# python cli.py check: all of it in one report
# ---------------------------------------------------------------------------------------------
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
    h, w = _restore_at(bad / "training/train_000", 2.0)  # stored at 2x, cam.txt as it was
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


# ---------------------------------------------------------------------------------------------
# KITTI raw: the same rules for its split files and root
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    return make_kitti(tmp_path_factory.mktemp("kitti39"))


def test_kitti_duplicate_split_lines_are_dropped_with_a_warning(kitti, tmp_path):
    from dcpi.data.kitti import KittiRawDataset

    split = write_lines(tmp_path / "train_files.txt", [f"{FOLDER} 2 l", f"{FOLDER} 3 l", f"{FOLDER} 0000000002 l"])
    with pytest.warns(DataWarning, match=r"(?s)train_files\.txt.*line 3 .* repeats line 1"):
        ds = KittiRawDataset(str(kitti), str(split), "train", 16, 48, augment=False)
    assert len(ds) == 2
    other_side = write_lines(tmp_path / "sides.txt", [f"{FOLDER} 2 l", f"{FOLDER} 2 r"])  # two cameras: kept
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        assert len(KittiRawDataset(str(kitti), str(other_side), "train", 16, 48, augment=False)) == 2


@pytest.mark.parametrize("entry", ["../elsewhere/2011_09_26_drive_0001_sync", "/abs/2011_09_26_drive_0001_sync"])
def test_kitti_split_entries_outside_the_root_are_errors_naming_the_line(kitti, tmp_path, entry):
    from dcpi.data.kitti import KittiRawDataset

    split = write_lines(tmp_path / "train_files.txt", [f"{FOLDER} 2 l", f"{entry} 2 l"])
    with pytest.raises(DatasetError, match=r"(?s)train_files\.txt: 1 entr.* outside .*line 2: "):
        KittiRawDataset(str(kitti), str(split), "train", 16, 48, augment=False)


def test_a_kitti_root_that_is_a_file_says_so(tmp_path):
    from dcpi.data.kitti import KittiRawDataset

    f = tmp_path / "kitti_raw"
    f.write_text("not a folder")
    split = write_lines(tmp_path / "train_files.txt", [f"{FOLDER} 2 l"])
    with pytest.raises(DatasetError, match=r"kitti_raw is a file, not a folder"):
        KittiRawDataset(str(f), str(split), "train", 16, 48, augment=False)
