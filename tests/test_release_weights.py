"""Released checkpoints (issue #15): release folders through ``weights_path``, key translation,
strict loading, the stored input size, the CLI path, and agreement with the reference outputs that
the official release's own code computed (``../shared/fixtures/reference-nets``)."""
from __future__ import annotations

import json
import math
import os
import warnings
import zlib
from pathlib import Path

import pytest
import torch

from dcpi import models as M
from tests.conftest import synthetic_data_args

torch.set_num_threads(2)

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT.parent / "shared" / "fixtures" / "reference-nets"
DEPTH_REFS = ["lite-mono", "lite-mono-small", "lite-mono-tiny", "lite-mono-8m", "diffnet", "resnet18"]
ALL_REFS = DEPTH_REFS + ["posenet", "raft"]

needs_fixtures = pytest.mark.skipif(
    not FIXTURES.is_dir(), reason=f"reference networks not found: {FIXTURES} (../shared is absent)"
)


# ----------------------------------------------------------------------------- fixture folders
def _fill(key: str, shape: list[int], dtype: str, gain: float) -> torch.Tensor:
    """The README's deterministic fill rule: every tensor is a function of its key."""
    g = torch.Generator().manual_seed(zlib.crc32(key.encode()))
    if dtype == "int64":
        return torch.zeros(shape, dtype=torch.int64)
    if key.endswith("running_var"):
        return 0.5 + torch.rand(shape, generator=g)
    if key.endswith("running_mean"):
        return 0.1 * torch.randn(shape, generator=g)
    if len(shape) >= 2:
        return gain * torch.randn(shape, generator=g) / math.sqrt(math.prod(shape[1:]))
    if key.endswith("weight"):
        return 1 + 0.1 * torch.randn(shape, generator=g)
    return 0.1 * torch.randn(shape, generator=g)


def _rebuild(name: str, out: Path) -> tuple[Path, dict]:
    """Write the release folder ``name`` from its manifest into ``out``; returns (folder, manifest)."""
    manifest = json.loads((FIXTURES / name / "manifest.json").read_text())
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    for fname, entries in manifest["files"].items():
        sd: dict = {k: _fill(k, shape, dtype, manifest["gain"]) for k, shape, dtype in entries}
        sd.update(manifest.get("extra_keys", {}).get(fname, {}))
        torch.save(sd, folder / fname)
    return folder, manifest


def _reference(name: str) -> dict[str, torch.Tensor]:
    return torch.load(FIXTURES / name / "reference.pt", weights_only=True)


@pytest.fixture(scope="module")
def release_dir(module_tmp) -> Path:
    return module_tmp("releases")


# ----------------------------------------------------------------------------- reference agreement
@needs_fixtures
def test_fixture_folder_has_all_eight_networks():
    for name in ALL_REFS:
        assert (FIXTURES / name / "manifest.json").is_file(), name
        assert (FIXTURES / name / "reference.pt").is_file(), name


@needs_fixtures
@pytest.mark.parametrize("name", DEPTH_REFS)
def test_released_depth_net_reproduces_reference(name, release_dir):
    folder, manifest = _rebuild(name, release_dir)
    net = M.create_depth_net(name, weights_path=str(folder)).eval()
    rep = net.load_report
    assert rep.form == "release" and rep.strict and rep.converted
    assert rep.missing == [] and rep.unexpected == [] and rep.mismatched == []
    # every tensor of both files is either loaded or a documented unused/duplicate entry
    n_file = sum(len(v) for v in manifest["files"].values())
    assert len(rep.matched) + len(rep.ignored) == n_file
    assert net.release_size == (192, 640)

    ref = _reference(name)
    with torch.no_grad():
        out = net(ref["input"])
    ref_scales = sorted(int(k.split("_")[1]) for k in ref if k.startswith("disp_"))
    assert sorted(out) == ref_scales
    for s in ref_scales:
        assert out[s].shape == ref[f"disp_{s}"].shape
        diff = (out[s] - ref[f"disp_{s}"]).abs().max().item()
        assert diff < 1e-4, (name, s, diff)


@needs_fixtures
def test_released_depth_net_as_a_list_of_files_in_any_order(release_dir):
    folder, _ = _rebuild("resnet18", release_dir)
    ref = _reference("resnet18")
    net = M.ResNet18DepthNet(weights_path=[str(folder / "depth.pth"), str(folder / "encoder.pth")]).eval()
    assert net.load_report.clean and net.load_report.form == "release"
    with torch.no_grad():
        assert (net(ref["input"])[0] - ref["disp_0"]).abs().max() < 1e-4


def _release_rotation(axisangle: torch.Tensor) -> torch.Tensor:
    """Monodepth2's rot_from_axisangle (its 1e-7 guard included): Rodrigues' formula, (B,3) -> (B,3,3)."""
    angle = axisangle.norm(dim=1, keepdim=True)
    x, y, z = (axisangle / (angle + 1e-7)).unbind(1)
    a = angle[:, 0]
    ca, sa = torch.cos(a), torch.sin(a)
    C = 1 - ca
    return torch.stack([
        torch.stack([x * x * C + ca, x * y * C - z * sa, z * x * C + y * sa], 1),
        torch.stack([x * y * C + z * sa, y * y * C + ca, y * z * C - x * sa], 1),
        torch.stack([z * x * C - y * sa, y * z * C + x * sa, z * z * C + ca], 1),
    ], 1)


@needs_fixtures
def test_released_pose_net_reproduces_reference(release_dir):
    folder, _ = _rebuild("posenet", release_dir)
    net = M.PoseNet(weights_path=str(folder)).eval()
    rep = net.load_report
    assert rep.form == "release" and rep.missing == [] and rep.unexpected == [] and rep.mismatched == []
    assert set(rep.adapted) == {"decoder.pose2.weight", "decoder.pose2.bias"}  # frame 0 of the 2 predicted
    ref = _reference("posenet")
    a, b = ref["image_a"], ref["image_b"]
    aa, tr = ref["axisangle"][:, 0], ref["translation"][:, 0]
    # The release for frame +1: network on cat(target=a, source=b),
    # transformation_from_parameters(invert=False) = translation @ rotation: X_s = R X_t + t.
    R = _release_rotation(aa.double())
    T_ref = torch.eye(4, dtype=torch.float64)[None].clone()
    T_ref[:, :3, :3] = R
    T_ref[:, :3, 3] = tr.double()
    with torch.no_grad():
        T = net.pose(a, b, 1)
        # frame -1 with target b and source a: the network sees (a, b) and the release inverts:
        # invert=True gives rotation^T @ translation(-t): X = R^T (X' - t)
        T_back = net.pose(b, a, -1)
    d = (T.double() - T_ref).abs().max().item()
    assert d < 1e-5, d
    T_inv = torch.eye(4, dtype=torch.float64)[None].clone()
    T_inv[:, :3, :3] = R.transpose(1, 2)
    T_inv[:, :3, 3] = -(R.transpose(1, 2) @ tr.double()[:, :, None])[:, :, 0]
    assert (T_back.double() - T_inv).abs().max().item() < 1e-5
    # the raw vector is the release's frame-0 output itself
    with torch.no_grad():
        vec = net(a, b)
    assert (vec[:, :3] - aa).abs().max() < 1e-6 and (vec[:, 3:] - tr).abs().max() < 1e-6


@needs_fixtures
def test_released_raft_reproduces_reference(release_dir):
    folder, _ = _rebuild("raft", release_dir)
    path = folder / "raft-kitti.pth"
    net = M.create_flow_net("raft_large", weights_path=str(path), num_flow_updates=12)
    rep = net.load_report
    assert rep.form == "release" and rep.strict and rep.converted
    assert rep.missing == [] and rep.unexpected == [] and rep.mismatched == []
    assert all(".norm3." in k for k in rep.ignored)
    ref = _reference("raft")
    flow = net(ref["image_a"], ref["image_b"])
    diff = (flow - ref["flow_12_iters"]).abs().max().item()
    assert diff < 1e-2, diff
    # the same file without DataParallel's prefix loads the same weights
    sd = torch.load(path, weights_only=True)
    assert all(k.startswith("module.") for k in sd)
    bare = folder / "raft-bare.pth"
    torch.save({k[len("module."):]: v for k, v in sd.items()}, bare)
    other = M.create_flow_net("raft_large", weights_path=str(bare), num_flow_updates=12)
    assert other.load_report.clean
    a, b = net.model.state_dict(), other.model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # a princeton-vl file is only converted into raft_large
    with pytest.raises(ValueError, match="raft_large"):
        M.create_flow_net("raft_small", weights_path=str(bare))


@needs_fixtures
def test_released_raft_with_a_missing_key_fails_strictly(release_dir):
    folder, _ = _rebuild("raft", release_dir)
    sd = torch.load(folder / "raft-kitti.pth", weights_only=True)
    del sd["module.update_block.flow_head.conv2.bias"]
    sd["module.update_block.extra.weight"] = torch.zeros(1)
    torch.save(sd, folder / "broken.pth")
    with pytest.raises(M.StrictLoadError) as e:
        M.create_flow_net("raft_large", weights_path=str(folder / "broken.pth"))
    msg = str(e.value)
    assert "update_block.flow_head.conv2.bias" in msg and "update_block.extra.weight" in msg


# ----------------------------------------------------------------------------- release writers (test side)
# Independent statements of the published layouts, used to build folders from our own networks.
def _md2_decoder_modules() -> list[str]:
    # Monodepth2's DepthDecoder creates upconv(i,0), upconv(i,1) for i = 4..0, then dispconv(s)
    return [f"upconv{j}.{i}" for i in (4, 3, 2, 1, 0) for j in (0, 1)] + [f"dispconv.{s}" for s in range(4)]


def _litemono_decoder_modules() -> list[str]:
    return [f"upconv{j}.{i}" for i in (2, 1, 0) for j in (0, 1)] + [f"dispconv.{s}" for s in range(3)]


def _write_depth_release(net: M.DepthNet, folder: Path, modules: list[str], *, encoder_prefix: str,
                         extra_encoder: dict | None = None, height: int = 64, width: int = 128) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    sd = net.state_dict()
    enc = {encoder_prefix + k[len("encoder."):]: v.clone() for k, v in sd.items() if k.startswith("encoder.")}
    enc.update(extra_encoder or {})
    enc.update(height=height, width=width, use_stereo=False)
    dec = {}
    for i, mod in enumerate(modules):
        for k, v in sd.items():
            if k.startswith(f"decoder.{mod}."):
                dec[f"decoder.{i}.{k[len(f'decoder.{mod}.'):]}"] = v.clone()
    assert len(dec) == sum(k.startswith("decoder.") for k in sd)
    torch.save(enc, folder / "encoder.pth")
    torch.save(dec, folder / "depth.pth")
    return folder


def _resnet_release(tmp_path: Path, height: int = 64, width: int = 128) -> tuple[M.DepthNet, Path]:
    torch.manual_seed(1)
    net = M.ResNet18DepthNet().eval()
    fc = {"encoder.fc.weight": torch.randn(1000, 512), "encoder.fc.bias": torch.randn(1000)}
    folder = _write_depth_release(net, tmp_path / "r18", _md2_decoder_modules(), encoder_prefix="encoder.",
                                  extra_encoder=fc, height=height, width=width)
    return net, folder


@pytest.fixture(scope="module")
def resnet_release(module_tmp):
    return _resnet_release(module_tmp("r18rel"))


def _trained_like(net: torch.nn.Module) -> None:
    """Move BatchNorm statistics away from their init so that outputs depend on every tensor."""
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.running_mean.copy_(0.1 * torch.randn(m.running_mean.shape, generator=g))
                m.running_var.copy_(0.5 + torch.rand(m.running_var.shape, generator=g))


def test_resnet_release_folder_round_trip(resnet_release):
    net, folder = resnet_release
    other = M.ResNet18DepthNet(weights_path=str(folder)).eval()
    rep = other.load_report
    assert rep.clean and rep.form == "release" and rep.strict
    assert set(rep.ignored) == {"encoder.fc.weight", "encoder.fc.bias"}
    assert rep.info == {"height": 64, "width": 128, "use_stereo": False}
    sd_a, sd_b = net.state_dict(), other.state_dict()
    assert all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)
    x = torch.rand(1, 3, 64, 128)
    with torch.no_grad():
        assert all(torch.equal(net(x)[s], other(x)[s]) for s in range(4))


def test_litemono_release_round_trip_and_unused_norms(tmp_path):
    torch.manual_seed(2)
    net = M.LiteMono("lite-mono-tiny", drop_path_rate=0.0).eval()
    _trained_like(net)
    # the release builds a LayerNorm in every CDC block that its forward pass never uses
    norms = {}
    for i, depth in enumerate(net.encoder.depth):
        for j in range(depth - 1):
            dim = net.encoder.dims[i]
            norms[f"stages.{i}.{j}.norm.weight"] = torch.ones(dim)
            norms[f"stages.{i}.{j}.norm.bias"] = torch.zeros(dim)
    folder = _write_depth_release(net, tmp_path / "lm", _litemono_decoder_modules(), encoder_prefix="",
                                  extra_encoder=norms, height=320, width=1024)
    other = M.LiteMono("lite-mono-tiny", weights_path=str(folder), drop_path_rate=0.0).eval()
    rep = other.load_report
    assert rep.clean and set(rep.ignored) == set(norms)
    # the release is built for the size stored in encoder.pth: its dilation table is pinned
    assert other.release_size == (320, 1024) and other.encoder.dilations == "320x1024"
    x = torch.rand(1, 3, 64, 128)
    with torch.no_grad(), pytest.warns(UserWarning, match="320x1024"):
        got = other(x)
    net.encoder.dilations = "320x1024"
    with torch.no_grad():
        want = net(x)
    assert all(torch.equal(want[s], got[s]) for s in range(3))
    # an explicit table is kept
    kept = M.LiteMono("lite-mono-tiny", weights_path=str(folder), dilations="192x640")
    assert kept.encoder.dilations == "192x640"


def test_strict_release_load_lists_missing_and_unexpected_keys(resnet_release, tmp_path):
    _, folder = resnet_release
    broken = tmp_path / "broken"
    broken.mkdir()
    enc = torch.load(folder / "encoder.pth", weights_only=True)
    dec = torch.load(folder / "depth.pth", weights_only=True)
    del dec["decoder.13.conv.bias"]  # dispconv(3)
    dec["decoder.14.conv.weight"] = torch.zeros(1, 8, 3, 3)  # a layer our network does not have
    del enc["encoder.layer4.1.bn2.running_var"]
    torch.save(enc, broken / "encoder.pth")
    torch.save(dec, broken / "depth.pth")
    with pytest.raises(M.StrictLoadError) as e:
        M.ResNet18DepthNet(weights_path=str(broken))
    msg = str(e.value)
    assert "decoder.dispconv.3.conv.bias" in msg and "encoder.layer4.1.bn2.running_var" in msg
    assert "decoder.14.conv.weight (in depth.pth)" in msg
    assert "strict_load=false" in msg
    assert e.value.report.missing == ["encoder.layer4.1.bn2.running_var", "decoder.dispconv.3.conv.bias"]
    # nothing is copied into the network before the error
    target = M.ResNet18DepthNet()
    before = {k: v.clone() for k, v in target.state_dict().items()}
    with pytest.raises(M.StrictLoadError):
        target.load_weights(str(broken))
    assert all(torch.equal(before[k], v) for k, v in target.state_dict().items())
    # a shape mismatch is an error too, with both shapes
    dec2 = torch.load(folder / "depth.pth", weights_only=True)
    dec2["decoder.10.conv.weight"] = torch.zeros(1, 17, 3, 3)
    torch.save(dec2, broken / "depth.pth")
    torch.save(torch.load(folder / "encoder.pth", weights_only=True), broken / "encoder.pth")
    with pytest.raises(M.StrictLoadError, match=r"decoder.dispconv.0.conv.weight: \(1, 17, 3, 3\) vs \(1, 16, 3, 3\)"):
        M.ResNet18DepthNet(weights_path=str(broken))


def test_non_strict_release_load_is_explicit_and_reported(resnet_release, tmp_path):
    _, folder = resnet_release
    part = tmp_path / "part"
    part.mkdir()
    dec = torch.load(folder / "depth.pth", weights_only=True)
    del dec["decoder.13.conv.bias"]
    torch.save(torch.load(folder / "encoder.pth", weights_only=True), part / "encoder.pth")
    torch.save(dec, part / "depth.pth")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # strict_load=False: accepted without a warning
        net = M.ResNet18DepthNet(weights_path=str(part), strict_load=False)
    assert net.load_report.missing == ["decoder.dispconv.3.conv.bias"] and not net.load_report.strict


def test_single_file_partial_load_warns_by_default_and_fails_when_strict(resnet_release):
    _, folder = resnet_release
    # the encoder file alone: the decoder stays random, which must not pass silently
    with pytest.warns(UserWarning, match="partial load"):
        net = M.ResNet18DepthNet(weights_path=str(folder / "encoder.pth"))
    assert net.load_report.form == "file" and all(k.startswith("decoder.") for k in net.load_report.missing)
    with pytest.raises(M.StrictLoadError, match="missing"):
        M.ResNet18DepthNet(weights_path=str(folder / "encoder.pth"), strict_load=True)
    # a complete single file loads quietly
    full = folder.parent / "full.pth"
    torch.save(M.ResNet18DepthNet().state_dict(), full)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert M.ResNet18DepthNet(weights_path=str(full), strict_load=True).load_report.clean


def test_bad_release_paths_name_the_file(tmp_path, resnet_release):
    _, folder = resnet_release
    lonely = tmp_path / "lonely"
    lonely.mkdir()
    torch.save(torch.load(folder / "encoder.pth", weights_only=True), lonely / "encoder.pth")
    with pytest.raises(FileNotFoundError, match="depth.pth"):
        M.ResNet18DepthNet(weights_path=str(lonely))
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        M.ResNet18DepthNet(weights_path=[str(folder / "encoder.pth"), str(tmp_path / "nope.pth")])
    (tmp_path / "junk.pth").write_text("not a checkpoint")
    with pytest.raises(ValueError, match="junk.pth"):
        M.ResNet18DepthNet(weights_path=[str(folder / "encoder.pth"), str(tmp_path / "junk.pth")])
    with pytest.raises(ValueError, match="both"):  # the same keys in two files
        M.ResNet18DepthNet(weights_path=[str(folder / "encoder.pth"), str(lonely / "encoder.pth")])
    with pytest.raises(FileNotFoundError, match="pose.pth"):
        M.PoseNet(weights_path=str(folder))


def test_stored_size_is_checked_against_the_input(resnet_release):
    _, folder = resnet_release
    net = M.ResNet18DepthNet(weights_path=str(folder)).eval()
    assert net.release_size == (64, 128)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with torch.no_grad():
            net(torch.rand(1, 3, 64, 128))
    assert net.check_release_size(64, 128)
    with pytest.warns(UserWarning, match=r"trained at 64x128.*input is 96x160"):
        with torch.no_grad():
            net(torch.rand(1, 3, 96, 160))
    with warnings.catch_warnings():  # once per size
        warnings.simplefilter("error")
        assert not net.check_release_size(96, 160)


def test_pose_release_takes_frame_zero_of_two(tmp_path):
    torch.manual_seed(4)
    net = M.PoseNet().eval()
    _trained_like(net)
    sd = net.state_dict()
    folder = tmp_path / "pose"
    folder.mkdir()
    enc = {k: v.clone() for k, v in sd.items() if k.startswith("encoder.")}
    enc["encoder.fc.weight"], enc["encoder.fc.bias"] = torch.randn(1000, 512), torch.randn(1000)
    names = ["squeeze", "pose0", "pose1", "pose2"]
    dec = {f"net.{i}.{p}": sd[f"decoder.{n}.{p}"].clone() for i, n in enumerate(names) for p in ("weight", "bias")}
    # the second predicted frame gets other values: loading them instead of frame 0 must fail the test
    dec["net.3.weight"] = torch.cat([dec["net.3.weight"], torch.randn_like(dec["net.3.weight"])], 0)
    dec["net.3.bias"] = torch.cat([dec["net.3.bias"], torch.randn(6)], 0)
    torch.save(enc, folder / "pose_encoder.pth")
    torch.save(dec, folder / "pose.pth")
    other = M.PoseNet(weights_path=str(folder)).eval()
    assert other.load_report.clean and other.load_report.form == "release"
    assert set(other.load_report.ignored) == {"encoder.fc.weight", "encoder.fc.bias"}
    a, b = torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        assert torch.equal(other(a, b), net(a, b))
    # the pose decoder's output channels must be 6 per frame
    dec["net.3.bias"] = torch.randn(9)
    torch.save(dec, folder / "pose.pth")
    with pytest.raises(ValueError, match="net.3.bias"):
        M.PoseNet(weights_path=str(folder))


@needs_fixtures
def test_diffnet_duplicate_decoder_names_are_aliases(release_dir):
    folder, _ = _rebuild("diffnet", release_dir)
    dec = torch.load(folder / "depth.pth", weights_only=True)
    # in a real release both names hold one module's tensors: make them equal, drop decoder.*
    only_convs = {k: v for k, v in dec.items() if k.startswith("convs.")}
    names = ["up_x9_0", "up_x9_1", "72", "36", "18", "9"] + [f"dispConvScale{s}" for s in range(4)]
    for k in list(dec):
        if k.startswith("decoder."):
            i, rest = k.split(".", 2)[1:]
            only_convs[f"convs.{names[int(i)]}.{rest}"] = dec[k]
    alt = release_dir / "diffnet-convs"
    alt.mkdir(exist_ok=True)
    torch.save(only_convs, alt / "depth.pth")
    if not (alt / "encoder.pth").exists():
        os.link(folder / "encoder.pth", alt / "encoder.pth")
    a = M.DIFFNet(weights_path=str(folder))
    b = M.DIFFNet(weights_path=str(alt))
    assert b.load_report.clean
    sa, sb = a.state_dict(), b.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


# ----------------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def tiny_root(tiny_synthetic):
    return tiny_synthetic  # tests/conftest.py


def _cli():
    from dcpi import cli

    return cli


def _cli_args(tiny_root: Path, folder: Path, logdir: Path) -> list[str]:
    return ["--config", str(ROOT / "configs" / "synthetic.yaml"),
            *synthetic_data_args(tiny_root),
            "--trainer.default_root_dir", str(logdir),
            "--trainer.logger.init_args.save_dir", str(logdir),
            "--model.init_args.depth_net.init_args.weights_path", str(folder)]


def test_cli_builds_predicts_and_exports_a_released_model_without_a_lightning_checkpoint(
        tiny_root, resnet_release, tmp_path, capsys):
    net, folder = resnet_release
    cli = _cli()
    args = _cli_args(tiny_root, folder, tmp_path)
    # the model the CLI builds carries the released weights
    built = cli.DCPICLI(args=args, run=False)
    built.close()
    depth = built.model.depth_net
    assert depth.load_report.form == "release" and depth.load_report.clean
    assert torch.equal(depth.decoder.dispconv[3].conv.weight, net.decoder.dispconv[3].conv.weight)
    assert cli.main(["predict", *args, "--trainer.limit_predict_batches", "1"]) == 0
    onnx_path = tmp_path / "released.onnx"
    assert cli.main(["export", *args, "--output", str(onnx_path)]) == 0
    assert onnx_path.stat().st_size > 1_000_000
    # a broken release fails loudly through the CLI too: one error line with the StrictLoadError's
    # keys (jsonargparse wraps it; the CLI reports the original)
    broken = tmp_path / "broken"
    broken.mkdir()
    os.link(folder / "encoder.pth", broken / "encoder.pth")
    dec = torch.load(folder / "depth.pth", weights_only=True)
    del dec["decoder.0.conv.conv.weight"]
    torch.save(dec, broken / "depth.pth")
    capsys.readouterr()
    assert cli.main(["export", *_cli_args(tiny_root, broken, tmp_path), "--output", str(tmp_path / "x.onnx")]) == 2
    errors = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "StrictLoadError" in errors[0] and "decoder.upconv0.4.conv.conv.weight" in errors[0]
    assert not (tmp_path / "x.onnx").exists()


def test_cli_test_evaluates_a_released_model_without_a_lightning_checkpoint(tiny_root, resnet_release, tmp_path):
    _, folder = resnet_release
    cli = _cli()
    args = _cli_args(tiny_root, folder, tmp_path)
    assert cli.main(["test", *args, "--trainer.limit_test_batches", "1"]) == 0
    metrics = json.loads(next(tmp_path.rglob("metrics.json")).read_text())
    assert metrics
