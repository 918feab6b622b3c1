"""``predict --input`` on bad input, second round (issue 39): it replaces no file of the user's
without ``--overwrite``, shows photos as a viewer does (EXIF orientation), counts a video's
frames against its header, states how each input is resized (and warns on a changed aspect
ratio), checks that the output folder can be written before any model is built, and skips
hidden files (macOS ``._`` resource files) of an input folder.

The runs use ``configs/synthetic.yaml`` without a checkpoint (an untrained network at 64x224):
what is tested is the reading, the checks and the writing, not the depth values."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from dcpi import cli
from dcpi import predict as media
from tests.test_cli_robustness import digest, one_error_line

ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(ROOT / "configs" / "synthetic.yaml")
NET_H, NET_W = 64, 224  # the network input of configs/synthetic.yaml


def predict(*args: str) -> int:
    return cli.main(["predict", "--config", CONFIG, *args])


def images(folder: Path, sizes: dict[str, tuple[int, int]]) -> Path:
    """Random images ``{name: (H, W)}`` written with OpenCV into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for name, (h, w) in sizes.items():
        assert cv2.imwrite(str(folder / name), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    return folder


@pytest.fixture
def no_model(monkeypatch):
    """Fail the test if the command gets as far as building the model."""
    def build(*a, **k):
        raise AssertionError("the model was built before the check")

    monkeypatch.setattr(cli.DCPICLI, "instantiate_classes", build)


# ------------------------------------------------------------------ 1. no file replaced without --overwrite
def test_existing_outputs_are_refused_before_the_model_and_replaced_with_overwrite(tmp_path, capsys, monkeypatch):
    folder = images(tmp_path / "in", {"b.png": (40, 60), "photo.jpg": (40, 60)})
    out = tmp_path / "out"
    out.mkdir()
    np.save(out / "photo.npy", np.arange(6.0))  # the user's own file, next to the name predict writes
    (out / "b.png").write_bytes(b"the user's b.png")
    (out / "notes.txt").write_text("not predict's")
    before = digest(out)
    with monkeypatch.context() as m:
        m.setattr(cli.DCPICLI, "instantiate_classes", lambda *a, **k: pytest.fail("the model was built before the check"))
        assert predict("--input", str(folder), "--output", str(out)) == 2
        line = one_error_line(capsys)
        assert str(out) in line and "b.png, photo.npy" in line and "--overwrite" in line
        assert digest(out) == before  # nothing written, nothing removed
        # a video's outputs: its mp4 and any of its frame files
        video = tmp_path / "clip.avi"
        write_video(video, 3)
        (out / "clip_000002.png").write_bytes(b"x")
        (out / "clip_depth.mp4").write_bytes(b"y")
        assert predict("--input", str(video), "--output", str(out)) == 2
        line = one_error_line(capsys)
        assert "2 file(s)" in line and "clip_000002.png, clip_depth.mp4" in line
        assert predict("--input", str(video), "--output", str(out), "--no_video") == 2
        assert "1 file(s)" in one_error_line(capsys)
    # --overwrite replaces predict's files, and only those
    assert predict("--input", str(folder), "--output", str(out), "--overwrite") == 0
    assert np.load(out / "photo.npy").shape == (40, 60)
    assert cv2.imread(str(out / "b.png")).shape == (40, 60, 3)
    assert (out / "notes.txt").read_text() == "not predict's"
    # the second run into the same folder is refused again
    assert predict("--input", str(folder), "--output", str(out)) == 2
    assert "4 file(s)" in one_error_line(capsys)


# ------------------------------------------------------------------ 2. EXIF orientation
def _exif_jpeg(path: Path, rgb: np.ndarray, orientation: int) -> None:
    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.fromarray(rgb).save(path, exif=exif, quality=95)


def test_a_portrait_phone_photo_is_predicted_upright(tmp_path, capsys):
    """Orientation 6: stored landscape (40x60), shown rotated 90 degrees clockwise (60x40)."""
    from dcpi.data.io import read_image

    folder = tmp_path / "in"
    folder.mkdir()
    rgb = np.zeros((40, 60, 3), np.uint8)
    rgb[:10, :10] = 255  # a white corner: stored top left, displayed top right
    _exif_jpeg(folder / "portrait.jpg", rgb, 6)
    stored = read_image(folder / "portrait.jpg", bgr=True)
    assert stored.shape == (40, 60, 3)  # the datasets' reader keeps the stored pixels
    shown = read_image(folder / "portrait.jpg", bgr=True, exif_orientation=True)
    assert shown.shape == (60, 40, 3) and shown[:10, -10:].min() > 200 and shown[-10:, :10].max() < 60
    # predict's input is the displayed image, pixel for pixel
    upright = tmp_path / "upright.png"
    cv2.imwrite(str(upright), np.ascontiguousarray(np.rot90(stored, k=-1)))
    got = media.ImageFilesDataset([folder / "portrait.jpg"], NET_H, NET_W)[0]
    want = media.ImageFilesDataset([upright], NET_H, NET_W)[0]
    assert tuple(got["orig_size"].tolist()) == (60, 40)
    assert np.array_equal(got["image"].numpy(), want["image"].numpy())
    # and the written depth has the displayed orientation
    out = tmp_path / "out"
    assert predict("--input", str(folder), "--output", str(out)) == 0
    assert np.load(out / "portrait.npy").shape == (60, 40)
    assert cv2.imread(str(out / "portrait.png")).shape == (60, 40, 3)
    assert "portrait.jpg: 60x40 (HxW)" in capsys.readouterr().out


# ------------------------------------------------------------------ 3. a truncated video
def write_video(path: Path, n: int, h: int = 48, w: int = 64) -> None:
    rng = np.random.default_rng(1)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h))
    assert vw.isOpened()
    for _ in range(n):
        vw.write(rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    vw.release()


def _decodable(path: Path) -> int:
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


def test_a_truncated_video_is_a_warning_and_the_summary_counts_its_frames(tmp_path, capsys, caplog):
    full = tmp_path / "full.avi"
    write_video(full, 20)
    clip = tmp_path / "clip.avi"
    data = full.read_bytes()
    clip.write_bytes(data[: int(len(data) * 0.4)])  # cut short: the header still says 20 frames
    n = _decodable(clip)
    assert 0 < n < 20
    out = tmp_path / "out"
    with caplog.at_level("WARNING", logger="dcpi.predict"):
        assert predict("--input", str(clip), "--output", str(out)) == 0
    warned = [r.getMessage() for r in caplog.records if "header" in r.getMessage()]
    assert len(warned) == 1 and str(clip) in warned[0] and f"decoded {n} of the 20 frames" in warned[0]
    assert f"wrote {n} depth maps to {out} ({n} of 20 frames of {clip} decoded)" in capsys.readouterr().out
    assert len(list(out.glob("clip_*.npy"))) == n
    # a complete video: every frame, no warning
    caplog.clear()
    ds = media.VideoDataset(full, NET_H, NET_W)
    with caplog.at_level("WARNING", logger="dcpi.predict"):
        assert sum(1 for _ in ds) == 20
    assert ds.decoded == ds.expected == 20 and not [r for r in caplog.records if "header" in r.getMessage()]
    assert ds.frames_summary() == f"20 of 20 frames of {full} decoded"


# ------------------------------------------------------------------ 4. the resize is stated
def test_the_output_size_of_a_huge_photo_is_capped_with_its_aspect_ratio():
    assert media.output_size(6000, 8000) == (3072, 4096)  # 48 MB of float32 instead of 192 MB
    assert media.output_size(3024, 4032) == (3024, 4032)  # a 12 MP phone photo keeps its size
    assert media.output_size(2160, 3840) == (2160, 3840)  # and a 4K video frame
    assert media.output_size(6000, 8000, max_side=0) == (6000, 8000)
    assert media.output_size(5000, 10, max_side=100) == (100, 1)


def test_predict_states_the_resize_and_warns_when_the_aspect_ratio_changes(tmp_path, capsys, caplog):
    folder = images(tmp_path / "in", {"wide.png": (56, 196), "photo.png": (300, 400)})  # 3.5 = 224/64; 4:3
    out = tmp_path / "out"
    with caplog.at_level("WARNING", logger="dcpi.predict"):
        assert predict("--input", str(folder), "--output", str(out), "--max_output_side", "200") == 0
    printed = capsys.readouterr().out
    assert f"{folder / 'photo.png'}: 300x400 (HxW) -> network input 64x224 -> depth 150x200" in printed
    assert "--max_output_side 200" in printed
    assert f"{folder / 'wide.png'}: 56x196 (HxW) -> network input 64x224 -> depth 56x196" in printed
    aspect = [r.getMessage() for r in caplog.records if "aspect ratio" in r.getMessage()]
    assert len(aspect) == 1 and str(folder / "photo.png") in aspect[0] and "1.33" in aspect[0], aspect
    assert "3.50" in aspect[0] and "%" in aspect[0]
    assert np.load(out / "photo.npy").shape == (150, 200)  # capped, aspect ratio kept
    assert np.load(out / "wide.npy").shape == (56, 196)  # below the cap: the input's own size
    assert cv2.imread(str(out / "photo.png")).shape == (150, 200, 3)


# ------------------------------------------------------------------ 5. an output folder that cannot be written
def test_an_unwritable_output_folder_is_one_error_line_before_the_model(tmp_path, capsys, no_model):
    folder = images(tmp_path / "in", {"a.png": (40, 60)})
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for out in (a_file / "out", a_file / "deeper" / "out", tmp_path / ("x" * 300)):  # under a file; name too long
        assert predict("--input", str(folder), "--output", str(out)) == 2
        line = one_error_line(capsys)
        assert line.startswith("error: cannot write into the output folder") and str(out) in line
    assert a_file.read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "in"]


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes into a read-only folder")
def test_a_read_only_output_folder_is_one_error_line_before_the_model(tmp_path, capsys, no_model):
    folder = images(tmp_path / "in", {"a.png": (40, 60)})
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        for out in (ro, ro / "sub"):
            assert predict("--input", str(folder), "--output", str(out)) == 2
            assert str(out) in one_error_line(capsys)
    finally:
        ro.chmod(0o755)


def test_the_write_probe_leaves_nothing_behind(tmp_path):
    media.check_writable(tmp_path / "new" / "a" / "b")  # made, probed, removed again
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "kept").mkdir()
    media.check_writable(tmp_path / "kept")
    assert list((tmp_path / "kept").iterdir()) == []


# ------------------------------------------------------------------ 6. hidden files of an input folder
APPLE_DOUBLE = b"\x00\x05\x16\x07\x00\x02\x00\x00Mac OS X        " + bytes(4096 - 24)  # a `._` resource file


def test_hidden_and_macos_resource_files_of_a_folder_are_skipped(tmp_path, capsys):
    folder = images(tmp_path / "in", {"photo.png": (40, 60)})
    (folder / "._photo.png").write_bytes(APPLE_DOUBLE)
    (folder / ".thumb.jpg").write_bytes(b"not a jpeg")
    out = tmp_path / "out"
    assert predict("--input", str(folder), "--output", str(out)) == 0
    assert sorted(p.name for p in out.iterdir()) == ["photo.npy", "photo.png"]
    printed = capsys.readouterr().out
    assert f"{folder}: skipped 2 hidden file(s)" in printed and "._photo.png" in printed
    # a folder of hidden files only holds no image
    only = tmp_path / "only"
    only.mkdir()
    (only / "._a.png").write_bytes(APPLE_DOUBLE)
    assert predict("--input", str(only), "--output", str(tmp_path / "o2")) == 2
    line = one_error_line(capsys)
    assert f"folder {only} holds no image" in line and "1 hidden file(s) skipped" in line


def test_an_unreadable_image_that_is_not_hidden_is_still_an_error_naming_it(tmp_path, capsys):
    folder = images(tmp_path / "in", {"good.png": (40, 60)})
    (folder / "bad.png").write_bytes(APPLE_DOUBLE)
    assert predict("--input", str(folder), "--output", str(tmp_path / "out")) == 2
    line = one_error_line(capsys)
    assert "cannot read image" in line and str(folder / "bad.png") in line
