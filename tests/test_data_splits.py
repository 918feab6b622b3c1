"""dcpi.data.splits: split files and scene lists (the real ones in ../shared, when present, and tiny ones written here)."""
from __future__ import annotations

import pytest

from dcpi.data import DatasetError, read_split_file
from tests.datatrees import SPLITS, data_warnings, write_lines

REAL_COUNTS = {
    "eigen/test_files.txt": 697,
    "eigen_benchmark/test_files.txt": 652,
    "eigen_zhou/train_files.txt": 39810,
    "eigen_zhou/val_files.txt": 4424,
    "eigen_zhou_pp/train_files.txt": 42576,
    "eigen_zhou_pp/val_files.txt": 2266,
    "eigen_zhou_pp/test_files.txt": 697,
    "ddad/train_files.txt": 12609,
    "ddad/val_files.txt": 3950,
    "ddad/test_files.txt": 3950,
    "nuscenes/train_files.txt": 79760,
    "nuscenes/val_files.txt": 6019,
    "nuscenes/test_files.txt": 6019,
    "nuscenes/test_mask_files.txt": 6019,
    "nuscenes_dayclear/test_files.txt": 4449,
    "nuscenes_dayclear/test_mask_files.txt": 4449,
    "waymo/val_files.txt": 2216,
    "waymo/test_files.txt": 2216,
    "waymo/test_mask_files.txt": 1881,
    "make3d/test_files.txt": 134,
    "diml/test_files.txt": 500,
}


@pytest.mark.skipif(not SPLITS.is_dir(), reason=f"split files not found at {SPLITS} (../shared/data/splits)")
def test_every_real_split_file_parses_with_expected_counts():
    found = sorted(str(p.relative_to(SPLITS)) for p in SPLITS.glob("*/*.txt"))
    assert set(found) == set(REAL_COUNTS), "new or missing split files: update REAL_COUNTS"
    for rel, n in REAL_COUNTS.items():
        lines = read_split_file(SPLITS / rel)
        assert len(lines) == n, rel
        if rel.startswith("make3d"):
            assert lines[0].frame is None and lines[0].folder == "060705-17.10.14-p-049t000"
        else:
            assert all(isinstance(l.frame, int) and l.frame >= 0 for l in lines), rel
    e = read_split_file(SPLITS / "eigen/test_files.txt")[0]
    b = read_split_file(SPLITS / "eigen_benchmark/test_files.txt")[0]
    assert (e.frame_str, b.frame_str) == ("0000000069", "69") and e.frame == b.frame == 69
    assert e.folder == "2011_09_26/2011_09_26_drive_0002_sync" and e.cam == 2
    z = read_split_file(SPLITS / "eigen_zhou/train_files.txt")
    assert {l.side for l in z} == {"l", "r"} and z[0].cam == 3


def test_split_parser_formats_and_errors(tmp_path):
    p = tmp_path / "crlf.txt"
    p.write_bytes(b"a/b 0000000012 l\r\n\r\na/b 7 r\r\n")
    L = read_split_file(p)
    assert [(l.folder, l.frame, l.side, l.cam) for l in L] == [("a/b", 12, "l", 2), ("a/b", 7, "r", 3)]
    two = write_lines(tmp_path / "two.txt", ["scenes/scene-0003 6"])
    assert read_split_file(two)[0].side is None and read_split_file(two)[0].frame == 6
    for name, lines, what in [
        ("empty.txt", [], "empty split"),
        ("blank.txt", ["", "   "], "empty split"),
        ("side.txt", ["a 1 x"], "side"),
        ("frame.txt", ["a b l"], "not an integer"),
        ("mixed.txt", ["a 1 l", "a 2"], "columns"),
        ("four.txt", ["a 1 l extra"], "columns"),
    ]:
        f = write_lines(tmp_path / name, lines)
        with pytest.raises(DatasetError, match=what) as ei:
            read_split_file(f)
        assert str(f) in str(ei.value)
    with pytest.raises(DatasetError, match="missing split file"):
        read_split_file(tmp_path / "nope.txt")


@pytest.mark.skipif(not SPLITS.is_dir(), reason=f"split files not found at {SPLITS} (../shared/data/splits)")
def test_no_line_of_the_real_split_files_is_a_duplicate_or_outside():
    from dcpi.data.splits import drop_duplicate_lines, entry_outside, read_split_file

    files = sorted(SPLITS.rglob("*.txt"))
    assert files
    for f in files:
        lines = read_split_file(f)
        kitti = lines[0].folder.startswith("2011_")  # KITTI raw: l and r of one frame are two cameras
        kept, msgs = data_warnings(lambda lines=lines, f=f, kitti=kitti: drop_duplicate_lines(lines, f, ignore_side=not kitti))
        assert kept == lines and msgs == [], f
        assert [ln for ln in lines if entry_outside("/data/root/training", ln.folder)] == [], f
