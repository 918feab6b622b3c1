"""Nothing executes from a data or weights file (issue 39).

The malicious files here are real: an object array / checkpoint entry whose ``__reduce__`` writes
a marker file when unpickled (``test_the_bombs_are_live`` shows that plain numpy / torch loading
does run it). Every loader of a user-given path must refuse them with an error naming the file,
and the marker must never appear. Legacy pickled GT files holding only arrays still read, the
new ``export-gt`` format round-trips without pickle, and a legacy pickled checkpoint loads only
with ``trust_pickled_weights``.
"""
from __future__ import annotations

import argparse
import io
import pathlib
import struct
import zipfile

import numpy as np
import pytest
import torch

from dcpi import models as M
from dcpi.eval import EvalInputError
from dcpi.eval.external import load_gt_source
from dcpi.gt_file import RefusedPickleError, read_gt_file, write_gt_file
from dcpi.models.weights import UntrustedPickleError
from tests.conftest import SYNTHETIC_CONFIG, synthetic_data_args
from tests.datatrees import FOLDER, make_kitti, write_lines

torch.set_num_threads(2)


class _WriteMarker:
    """Unpickling this writes ``marker`` (what an attacker's ``os.system`` would do)."""

    def __init__(self, marker: pathlib.Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return pathlib.Path.write_text, (pathlib.Path(self.marker), "pwned")


class _ExecMarker(_WriteMarker):
    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').write('pwned')",)


class _NumpyFunctionMarker(_WriteMarker):
    """A numpy function that is not one of the globals an array needs: refused as well."""

    def __reduce__(self):
        return np.savetxt, (str(self.marker), np.zeros(1))


BOMBS = [_WriteMarker, _ExecMarker, _NumpyFunctionMarker]


def _maps(sizes=((6, 8), (5, 9), (6, 8)), seed=0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for h, w in sizes:
        m = np.zeros((h, w), np.float32)
        sel = rng.random((h, w)) < 0.5
        m[sel] = rng.uniform(1, 80, sel.sum())
        out.append(m)
    return out


def _bomb_npz(path: pathlib.Path, marker: pathlib.Path, bomb=_WriteMarker) -> pathlib.Path:
    data = np.empty(2, dtype=object)
    data[0] = _maps()[0]
    data[1] = bomb(marker)
    np.savez_compressed(path, data=data)  # numpy's default: the object array is pickled
    return path


def _bomb_ckpt(path: pathlib.Path, marker: pathlib.Path, net: torch.nn.Module) -> pathlib.Path:
    torch.save({"state_dict": net.state_dict(), "hyper_parameters": {"x": _WriteMarker(marker)}}, path)
    return path


# --------------------------------------------------------------------------------- the bombs
def test_the_bombs_are_live(tmp_path):
    """Plain numpy / torch loading runs them: the marker checks below can fail."""
    for i, bomb in enumerate(BOMBS):
        marker = tmp_path / f"marker{i}"
        np.load(_bomb_npz(tmp_path / f"gt{i}.npz", marker, bomb), allow_pickle=True)["data"]
        assert marker.exists()
    marker = tmp_path / "marker_ckpt"
    torch.load(_bomb_ckpt(tmp_path / "w.ckpt", marker, torch.nn.Linear(2, 2)), weights_only=False)
    assert marker.exists()


# --------------------------------------------------------------------------------- GT files
@pytest.mark.parametrize("bomb", BOMBS, ids=lambda b: b.__name__)
def test_score_gt_refuses_pickled_code(tmp_path, bomb):
    marker = tmp_path / "marker"
    gt = _bomb_npz(tmp_path / "gt_depths.npz", marker, bomb)
    with pytest.raises(EvalInputError) as e:
        load_gt_source(gt, "kitti_eigen")
    assert not marker.exists(), "the GT file's pickle ran"
    assert str(gt) in str(e.value) and "refused to unpickle" in str(e.value)
    assert isinstance(e.value.__cause__, RefusedPickleError)
    # the refused global is named (with the same module numpy would have imported)
    with pytest.raises(RefusedPickleError, match=r"refused to unpickle the global (pathlib|builtins|numpy)\."):
        read_gt_file(gt)
    assert not marker.exists()


def test_score_gt_refuses_a_bare_npy_with_pickled_code(tmp_path):
    marker = tmp_path / "marker"
    arr = np.empty(1, dtype=object)
    arr[0] = _WriteMarker(marker)
    path = tmp_path / "gt.npy"
    np.save(path, arr)
    try:
        with pytest.raises(EvalInputError, match="gt.npy"):
            load_gt_source(path, "kitti_eigen")
    finally:
        assert not marker.exists(), "the GT file's pickle ran"


def test_score_cli_refuses_pickled_code(tmp_path, capsys):
    from dcpi import cli

    marker = tmp_path / "marker"
    gt = _bomb_npz(tmp_path / "gt_depths.npz", marker)
    pred = tmp_path / "disp.npy"
    np.save(pred, np.full((2, 6, 8), 0.1, np.float32))
    assert cli.main(["score", "--pred", str(pred), "--gt", str(gt)]) == 2
    assert not marker.exists(), "the GT file's pickle ran"
    err = capsys.readouterr().err
    assert str(gt) in err and "refused" in err and "pathlib" in err


def test_kitti_gt_file_refuses_pickled_code(tmp_path):
    from dcpi.data import DatasetError, KittiTestDataset

    root = make_kitti(tmp_path / "k")
    split = write_lines(tmp_path / "eigen" / "test_files.txt", [f"{FOLDER} 2 l", f"{FOLDER} 3 l"])
    marker = tmp_path / "marker"
    gt = _bomb_npz(tmp_path / "gt_depths.npz", marker)
    try:
        with pytest.raises(DatasetError) as e:
            KittiTestDataset(str(root), str(split), 16, 48, gt_depths_path=str(gt))
    finally:
        assert not marker.exists(), "the GT file's pickle ran"
    assert str(gt) in str(e.value) and "pathlib" in str(e.value)


def _py2_npz(path: pathlib.Path, maps: list[np.ndarray]) -> pathlib.Path:
    """``gt_depths.npz`` as Python 2's numpy 1.x pickled an object array of float32 maps:
    protocol 2, ``numpy.core.multiarray`` names, the raw data as (latin1) py2 ``str``."""

    def pystr(b: bytes) -> bytes:  # SHORT_BINSTRING / BINSTRING
        return (b"U" + bytes([len(b)]) if len(b) < 256 else b"T" + struct.pack("<I", len(b))) + b

    def num(n: int) -> bytes:  # BININT
        return b"J" + struct.pack("<i", n)

    def glob(module: bytes, name: bytes) -> bytes:
        return b"c" + module + b"\n" + name + b"\n"

    def dtype(code: bytes, order: bytes, flags: int) -> bytes:  # dtype(code, 0, 1) + its version-3 state
        return (glob(b"numpy", b"dtype") + pystr(code) + num(0) + num(1) + b"\x87R"
                + b"(" + num(3) + pystr(order) + b"NNN" + num(-1) + num(-1) + num(flags) + b"tb")

    def array(shape, dt: bytes, data: bytes) -> bytes:  # _reconstruct(ndarray, (0,), 'b') + state
        return (glob(b"numpy.core.multiarray", b"_reconstruct") + glob(b"numpy", b"ndarray")
                + num(0) + b"\x85" + pystr(b"b") + b"\x87R"
                + b"(" + num(1) + b"(" + b"".join(num(n) for n in shape) + b"t" + dt + b"\x89" + data + b"tb")

    items = b"".join(array(m.shape, dtype(b"f4", b"<", 0), pystr(m.astype("<f4").tobytes())) for m in maps)
    pickled = b"\x80\x02" + array((len(maps),), dtype(b"O8", b"|", 63), b"](" + items + b"e") + b"."
    npy = io.BytesIO()
    np.lib.format.write_array_header_1_0(npy, {"descr": "|O", "fortran_order": False, "shape": (len(maps),)})
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("data.npy", npy.getvalue() + pickled)
    return path


def test_legacy_object_array_gt_still_reads_identically(tmp_path):
    maps = _maps()
    # as Monodepth2's export_gt_depth.py writes it (python 3, numpy's pickle of an object array)
    md2 = tmp_path / "gt_depths.npz"
    np.savez_compressed(md2, data=np.array(maps, dtype=object))
    # as Python 2 / numpy 1.x wrote it; numpy itself reads it the same way
    py2 = _py2_npz(tmp_path / "gt_py2.npz", maps)
    ref = np.load(py2, allow_pickle=True, encoding="latin1")["data"]
    assert all(np.array_equal(r, m) for r, m in zip(ref, maps, strict=True))
    for path in (md2, py2):
        got = read_gt_file(path)
        assert len(got) == len(maps)
        for g, m in zip(got, maps, strict=True):
            assert g.dtype == np.float32 and g.shape == m.shape and np.array_equal(g, m)
        scored = load_gt_source(path, "kitti_eigen")
        assert all(np.array_equal(s["depth_gt"], m) for s, m in zip(scored, maps, strict=True))
    # a legacy object array of dicts (earlier `export-gt --config`) reads too
    dicts = np.empty(2, dtype=object)
    dicts[:] = [{"depth_gt": m, "eval_mask": m > 10} for m in maps[:2]]
    legacy = tmp_path / "legacy_dicts.npz"
    np.savez_compressed(legacy, data=dicts)
    got = read_gt_file(legacy)
    pairs = zip(got, maps[:2], strict=True)
    assert all(np.array_equal(g["depth_gt"], m) and np.array_equal(g["eval_mask"], m > 10) for g, m in pairs)


def test_legacy_object_array_drives_the_kitti_test_set(tmp_path):
    from dcpi.data import KittiTestDataset, export_gt_depths

    root = make_kitti(tmp_path / "k")
    split = write_lines(tmp_path / "eigen" / "test_files.txt", [f"{FOLDER} 2 l", f"{FOLDER} 2 r"])
    new = export_gt_depths(root, split, tmp_path / "new.npz")
    maps = read_gt_file(new)
    assert len(maps) == 2 and not np.array_equal(maps[0], maps[1])
    legacy = tmp_path / "legacy.npz"
    data = np.empty(len(maps), dtype=object)  # the object array of the old export-gt
    for i, m in enumerate(maps):
        data[i] = m
    np.savez_compressed(legacy, data=data)
    for path in (new, legacy):
        ds = KittiTestDataset(str(root), str(split), 16, 48, gt_depths_path=str(path))
        for i, m in enumerate(maps):
            assert np.array_equal(ds[i]["depth_gt"][0].numpy(), m)


def _members_without_pickle(path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def test_export_gt_format_roundtrips_exactly_without_pickle(tmp_path):
    # different sizes (and masks on some samples): per-sample keys
    maps = _maps()
    items = [{"depth_gt": maps[0], "eval_mask": maps[0] > 5}, maps[1], {"depth_gt": maps[2], "dynamic_mask": maps[2] > 50}]
    out = write_gt_file(tmp_path / "gt.npz", items)
    raw = _members_without_pickle(out)
    assert str(raw["layout"]) == "per_sample" and int(raw["count"]) == 3
    assert not any(a.dtype.hasobject for a in raw.values())
    got = read_gt_file(out)
    assert np.array_equal(got[0]["depth_gt"], maps[0]) and np.array_equal(got[0]["eval_mask"], maps[0] > 5)
    assert isinstance(got[1], np.ndarray) and np.array_equal(got[1], maps[1])
    assert set(got[2]) == {"depth_gt", "dynamic_mask"} and np.array_equal(got[2]["dynamic_mask"], maps[2] > 50)
    assert got[0]["depth_gt"].dtype == np.float32
    # one size: an (N,H,W) 'data' array, what Monodepth2's own code reads
    same = _maps(((6, 8),) * 3)
    out = write_gt_file(tmp_path / "same.npz", [{"depth_gt": m, "eval_mask": m > 0} for m in same])
    raw = _members_without_pickle(out)
    assert str(raw["layout"]) == "stacked" and raw["data"].shape == (3, 6, 8) and raw["eval_mask"].dtype == bool
    got = read_gt_file(out)
    assert all(np.array_equal(g["depth_gt"], m) and np.array_equal(g["eval_mask"], m > 0) for g, m in zip(got, same, strict=True))
    # a plain (N,H,W) 'data' array without a layout key
    plain = tmp_path / "plain.npz"
    np.savez(plain, data=np.stack(same))
    assert all(np.array_equal(g, m) for g, m in zip(read_gt_file(plain), same, strict=True))


def test_kitti_export_gt_writes_no_pickle(tmp_path):
    from dcpi.data import export_gt_depths

    root = make_kitti(tmp_path / "k")
    split = write_lines(tmp_path / "eigen" / "test_files.txt", [f"{FOLDER} 2 l", f"{FOLDER} 2 r"])
    out = export_gt_depths(root, split, tmp_path / "gt_depths.npz")
    raw = _members_without_pickle(out)
    assert not any(a.dtype.hasobject for a in raw.values())
    assert len(read_gt_file(out)) == 2


def test_export_gt_config_writes_no_pickle_and_score_reads_it(tiny_synthetic, tmp_path, capsys):
    from dcpi import cli

    out = tmp_path / "gt.npz"
    assert cli.main(["export-gt", "--config", SYNTHETIC_CONFIG, *synthetic_data_args(tiny_synthetic),
                     "--out", str(out)]) == 0
    raw = _members_without_pickle(out)
    assert not any(a.dtype.hasobject for a in raw.values())
    items = read_gt_file(out)
    assert items and all("depth_gt" in s and "eval_mask" in s for s in items)
    scored = load_gt_source(out, "synthetic")
    assert len(scored) == len(items) and np.array_equal(scored[0]["depth_gt"], items[0]["depth_gt"])


# --------------------------------------------------------------------------------- weights
@pytest.mark.parametrize("make", [
    lambda **kw: M.ResNet18DepthNet(**kw),
    lambda **kw: M.DISFlowNet(refine=True, **kw),
], ids=["resnet18", "dis_refiner"])
def test_weights_path_refuses_pickled_code(tmp_path, make):
    marker = tmp_path / "marker"
    ckpt = _bomb_ckpt(tmp_path / "legacy.ckpt", marker, make())
    try:
        with pytest.raises(UntrustedPickleError) as e:
            make(weights_path=str(ckpt))
    finally:
        assert not marker.exists(), "the checkpoint's pickle ran"
    msg = str(e.value)
    assert str(ckpt) in msg and "weights_only=True" in msg and "trust_pickled_weights" in msg
    assert "global" in msg.lower()  # torch's reason: the refused global (getattr, for protocol 2)


def test_weights_path_in_a_release_folder_refuses_pickled_code(tmp_path):
    marker = tmp_path / "marker"
    net = M.ResNet18DepthNet()
    sd = net.state_dict()
    rel = tmp_path / "release"
    rel.mkdir()
    torch.save({k: v for k, v in sd.items() if k.startswith("encoder.")} | {"height": _WriteMarker(marker)},
               rel / "encoder.pth")
    torch.save({k: v for k, v in sd.items() if k.startswith("decoder.")}, rel / "depth.pth")
    try:
        with pytest.raises(UntrustedPickleError, match="encoder.pth"):
            M.ResNet18DepthNet(weights_path=str(rel))
    finally:
        assert not marker.exists(), "the checkpoint's pickle ran"


def test_trust_pickled_weights_is_the_only_way_to_load_a_pickled_checkpoint(tmp_path):
    torch.manual_seed(0)
    net = M.ResNet18DepthNet()
    ckpt = tmp_path / "lightning_legacy.ckpt"
    torch.save({"state_dict": {f"depth_net.{k}": v for k, v in net.state_dict().items()},
                "hyper_parameters": argparse.Namespace(lr=1e-4, name="legacy")}, ckpt)
    with pytest.raises(UntrustedPickleError) as e:
        M.ResNet18DepthNet(weights_path=str(ckpt))
    msg = str(e.value)
    assert str(ckpt) in msg and "argparse.Namespace" in msg and "trust_pickled_weights" in msg
    other = M.ResNet18DepthNet(weights_path=str(ckpt), trust_pickled_weights=True)
    assert other.load_report.complete
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), other.state_dict().values(), strict=True))
    # the setting reaches every network that takes weights_path (LightningCLI builds it from the hint)
    import inspect

    for cls in (M.ResNetDepthNet, M.ResNet18DepthNet, M.ResNet50DepthNet, M.DIFFNet, M.LiteMono, M.PoseNet,
                M.RAFTFlowNet, M.DISFlowNet):
        p = inspect.signature(cls.__init__).parameters["trust_pickled_weights"]
        assert p.default is False and p.annotation in (bool, "bool"), cls
        assert "trust_pickled_weights" in (cls.__doc__ or ""), cls


# --------------------------------------------------------------------------------- through the CLI
def test_cli_refuses_a_pickled_weights_path_in_one_error_line(tiny_synthetic, tmp_path, capsys):
    from dcpi import cli

    marker = tmp_path / "marker"
    ckpt = _bomb_ckpt(tmp_path / "legacy.ckpt", marker, M.ResNet18DepthNet())
    argv = ["fit", "--config", SYNTHETIC_CONFIG, *synthetic_data_args(tiny_synthetic),
            "--trainer.default_root_dir", str(tmp_path / "logs"), "--trainer.logger", "false",
            "--model.init_args.depth_net.init_args.weights_path", str(ckpt),
            "--model.init_args.depth_net.init_args.trust_pickled_weights", "false", "--trainer.max_steps", "1"]
    assert cli.main(argv) == 2
    assert not marker.exists(), "the checkpoint's pickle ran"
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error:"), err
    assert str(ckpt) in err[0] and "trust_pickled_weights" in err[0]


def test_cli_unknown_lite_mono_variant_is_one_error_line(tiny_synthetic, tmp_path, capsys):
    from dcpi import cli

    argv = ["fit", "--config", SYNTHETIC_CONFIG, *synthetic_data_args(tiny_synthetic),
            "--trainer.default_root_dir", str(tmp_path / "logs"), "--trainer.logger", "false",
            "--model.init_args.depth_net", "dcpi.models.LiteMono",
            "--model.init_args.depth_net.init_args.variant", "bogus", "--trainer.max_steps", "1"]
    assert cli.main(argv) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("error:"), err
    assert "'bogus'" in err[0] and all(v in err[0] for v in M.LITE_MONO_VARIANTS)
