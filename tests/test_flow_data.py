"""dcpi.flow.data: the flow DataModules on small files in the real layouts (KITTI Flow 2015, Sintel,
FlyingChairs) and the synthetic flow set, generated for a depth set and kept apart from it."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from dcpi.data.io import DatasetError
from dcpi.flow import SyntheticFlowDataModule
from dcpi.flow import augment as A
from dcpi.flow.formats import read_kitti_flow, write_flo, write_kitti_flow
from tests.flowsets import FLOW_SET, flow_dm

# ---------------------------------------------------------------------------------------------
# real-format layouts
# ---------------------------------------------------------------------------------------------


def _img(path: Path, rng, h: int, w: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))


def test_kitti_datamodule_reads_its_layout(tmp_path):
    from dcpi.flow import KittiFlowDataModule

    rng = np.random.default_rng(0)
    t = tmp_path / "kitti" / "training"
    flows = {}
    for i in range(2):
        _img(t / "image_2" / f"{i:06d}_10.png", rng, 12, 20)
        _img(t / "image_2" / f"{i:06d}_11.png", rng, 12, 20)
        flows[i] = np.round(rng.uniform(-5, 5, (2, 12, 20)) * 64) / 64
        valid = rng.random((12, 20)) > 0.3
        (t / "flow_occ").mkdir(exist_ok=True)
        write_kitti_flow(t / "flow_occ" / f"{i:06d}_10.png", flows[i], valid)
        obj = np.zeros((12, 20), np.uint8)
        obj[2:5, 3:9] = 1
        (t / "obj_map").mkdir(exist_ok=True)
        cv2.imwrite(str(t / "obj_map" / f"{i:06d}_10.png"), obj)
    dm = KittiFlowDataModule(str(tmp_path / "kitti"), crop=[8, 16], num_workers=0, batch_size=1)
    dm.setup("fit")
    assert [p.name for p in dm.datasets["train"].pairs] == ["000001"] and [p.name for p in dm.datasets["val"].pairs] == ["000000"]
    b = next(iter(dm.val_dataloader()))
    f, v = read_kitti_flow(t / "flow_occ" / "000000_10.png")
    assert torch.equal(b["valid"][0, 0], torch.from_numpy(v))
    assert torch.equal(b["flow_gt"][0][:, b["valid"][0, 0]], torch.from_numpy(flows[0][:, v]).float())
    assert b["dynamic"][0, 0, 2:5, 3:9].all() and int(b["dynamic"].sum()) == 18
    rgb = cv2.imread(str(t / "image_2" / "000000_10.png"))[..., ::-1].copy()
    assert b["img_t"].shape == (1, 3, 12, 20)
    assert torch.allclose(b["img_t"][0], torch.from_numpy(rgb).permute(2, 0, 1) / 255.0)
    tb = next(iter(dm.train_dataloader()))
    assert tb["img_t"].shape == (1, 3, 8, 16) and tb["flow_gt"].shape == (1, 2, 8, 16)
    assert dm.hparams["crop"] == [8, 16] and isinstance(dm.hparams["augmentation"], dict)


def test_sintel_and_chairs_datamodules_read_their_layouts(tmp_path):
    from dcpi.flow import ChairsFlowDataModule, SintelFlowDataModule

    rng = np.random.default_rng(2)
    root = tmp_path / "sintel" / "training"
    want = {}
    for scene in ("alley_1", "cave_4"):
        for k in (1, 2, 3):
            _img(root / "clean" / scene / f"frame_{k:04d}.png", rng, 10, 14)
        for k in (1, 2):
            (root / "flow" / scene).mkdir(parents=True, exist_ok=True)
            want[(scene, k)] = rng.normal(0, 3, (2, 10, 14)).astype(np.float32)
            write_flo(root / "flow" / scene / f"frame_{k:04d}.flo", want[(scene, k)])
    dm = SintelFlowDataModule(str(tmp_path / "sintel"), val_scenes=["cave_4"], crop=None, num_workers=0, batch_size=2,
                              augmentation=A.FlowAugmentation(enabled=False))
    dm.setup("fit")
    assert [p.name for p in dm.datasets["val"].pairs] == ["cave_4/0001", "cave_4/0002"]
    b = next(iter(dm.val_dataloader()))
    assert torch.equal(b["flow_gt"][0], torch.from_numpy(want[("cave_4", 1)])) and b["valid"].all()
    assert not b["dynamic"].any()
    tb = next(iter(dm.train_dataloader()))
    assert sorted(tb["name"]) == ["alley_1/0001", "alley_1/0002"]
    with pytest.raises(DatasetError, match="not in"):
        SintelFlowDataModule(str(tmp_path / "sintel"), val_scenes=["market_6"], num_workers=0).setup("fit")

    data = tmp_path / "chairs" / "data"
    for i in range(1, 4):
        _img(data / f"{i:05d}_img1.ppm", rng, 8, 10)
        _img(data / f"{i:05d}_img2.ppm", rng, 8, 10)
        write_flo(data / f"{i:05d}_flow.flo", np.full((2, 8, 10), float(i), np.float32))
    dm = ChairsFlowDataModule(str(tmp_path / "chairs"), crop=None, num_workers=0)
    with pytest.raises(DatasetError, match="FlyingChairs_train_val.txt"):
        dm.setup("fit")
    (tmp_path / "chairs" / "FlyingChairs_train_val.txt").write_text("1\n2\n1\n")
    dm.setup("fit")
    assert [p.name for p in dm.datasets["train"].pairs] == ["00001", "00003"]
    assert float(next(iter(dm.val_dataloader()))["flow_gt"].mean()) == 2.0


# ---------------------------------------------------------------------------------------------
# the synthetic flow set (``flow_sets``: tests/conftest.py)
# ---------------------------------------------------------------------------------------------


def test_synthetic_flow_set_is_made_for_its_depth_set(flow_sets):
    root, depth = flow_sets
    meta, dmeta = json.loads((root / "meta.json").read_text()), json.loads((depth / "meta.json").read_text())
    assert meta["purpose"] == "flow" and "purpose" not in dmeta and meta["seed"] == 1
    assert (meta["height"], meta["width"], meta["ext"]) == (dmeta["height"], dmeta["width"], dmeta["ext"])
    assert meta["test_scenes"] == 0 and meta["val"] == ["val_000"]
    from dcpi.data.synthetic import is_generated

    kw = dict(scenes=2, val_scenes=1, test_scenes=0, frames=5, height=64, width=128, seed=1)
    assert is_generated(root, **kw, purpose="flow") and not is_generated(root, **kw)
    dm = flow_dm(flow_sets)
    dm.setup("fit")
    assert len(dm.datasets["train"]) == 2 * 4 and len(dm.datasets["val"]) == 4
    b = next(iter(dm.val_dataloader()))
    assert b["img_t"].shape == (4, 3, 64, 128) and b["flow_gt"].shape == (4, 2, 64, 128)
    assert b["name"][0] == "val_000/000000" and b["valid"].dtype == torch.bool and not b["valid"].all()  # sky out
    import numpy as np

    assert torch.equal(b["flow_gt"][0], torch.from_numpy(np.load(root / "training" / "val_000" / "flow" / "000000.npy")))
    dm.setup("test")
    assert {p.img_t.parent for p in dm.datasets["test"].pairs} == {depth / "training" / "val_000"}


def test_a_flow_set_sharing_seed_or_scenes_with_the_depth_set_is_refused(flow_sets, tmp_path):
    root, depth = flow_sets
    # the seed of the depth set: refused before anything is generated
    with pytest.raises(DatasetError, match="seed 0") as e:
        SyntheticFlowDataModule(str(tmp_path / "new"), str(depth), generate=True, **dict(FLOW_SET, gen_seed=0)).prepare_data()
    assert str(depth / "meta.json") in str(e.value) and not (tmp_path / "new").exists()
    # an existing set whose meta.json records the depth set's seed (both files named)
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    meta = json.loads((copy / "meta.json").read_text())
    (copy / "meta.json").write_text(json.dumps({**meta, "seed": 0}))
    with pytest.raises(DatasetError) as e:
        SyntheticFlowDataModule(str(copy), str(depth), **dict(FLOW_SET, gen_seed=0)).setup("fit")
    assert str(copy / "meta.json") in str(e.value) and str(depth / "meta.json") in str(e.value)
    # one of the depth set's scenes under another seed (the same camera draws): refused by name
    dmeta = json.loads((depth / "meta.json").read_text())
    stats = dict(meta["scene_stats"], train_001=dmeta["scene_stats"]["val_000"])
    (copy / "meta.json").write_text(json.dumps({**meta, "scene_stats": stats}))
    with pytest.raises(DatasetError, match="shares 1 scene") as e:
        SyntheticFlowDataModule(str(copy), str(depth), **FLOW_SET).setup("fit")
    assert "train_001 = val_000" in str(e.value) and str(depth / "meta.json") in str(e.value)
    # a depth set (purpose depth) is no flow set
    with pytest.raises(DatasetError, match="not for flow training"):
        SyntheticFlowDataModule(str(depth), str(root), **dict(FLOW_SET, gen_seed=0)).setup("fit")
    # other generation parameters than the existing set's
    with pytest.raises(DatasetError, match="frames=5"):
        SyntheticFlowDataModule(str(root), str(depth), **dict(FLOW_SET, frames=6)).setup("fit")
    with pytest.raises(DatasetError, match="depth_root"):
        SyntheticFlowDataModule(str(tmp_path / "x"), str(tmp_path / "no_depth"), generate=True).prepare_data()


def test_a_flow_set_is_not_taken_as_a_depth_set(flow_sets):
    from dcpi.data import DatasetError, SyntheticDataModule

    root, _ = flow_sets
    dm = SyntheticDataModule(str(root), scenes=FLOW_SET["scenes"], val_scenes=FLOW_SET["val_scenes"], test_scenes=0,
                             frames=FLOW_SET["frames"], gen_seed=FLOW_SET["gen_seed"], num_workers=0)
    with pytest.raises(DatasetError, match=r"meta\.json.*purpose=flow.*purpose=depth"):
        dm.prepare_data()
