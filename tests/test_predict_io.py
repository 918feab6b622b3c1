"""predict reads and resizes images exactly as the datasets do, and rejects what they reject."""
from pathlib import Path

import pytest
import torch

from dcpi.predict import ImageFilesDataset, MediaError


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from dcpi.data import synthetic

    out = tmp_path_factory.mktemp("pio") / "set"
    synthetic.generate(out, scenes=1, val_scenes=1, test_scenes=1, frames=3, height=48, width=160, progress=False)
    return out


@pytest.mark.parametrize("size", [(32, 96), (64, 224)])  # down- and upscaled
def test_predict_input_equals_the_test_sample(tiny, size):
    from dcpi.data import SyntheticDataModule

    dm = SyntheticDataModule(str(tiny), height=size[0], width=size[1], batch_size=1, num_workers=0)
    dm.setup("test")
    ds = dm.test_dataloader().dataset
    files = sorted((tiny / "testing" / "color").glob("*.jpg"))
    assert len(files) == len(ds) == 3
    pred = ImageFilesDataset(files, *size)
    for i in range(len(files)):
        want = ds[i]["image"]
        got = pred[i]["image"]
        assert got.shape == want.shape == (3, *size)
        assert torch.equal(got, want), (i, (got - want).abs().max())


def test_truncated_jpeg_is_refused_naming_the_file(tiny, tmp_path):
    src = sorted((tiny / "testing" / "color").glob("*.jpg"))[0]
    bad = tmp_path / "cut.jpg"
    data = src.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(MediaError, match="cut.jpg"):
        ImageFilesDataset([bad], 32, 96)[0]


@pytest.mark.parametrize("size", [(32, 96), (64, 224)])  # down- and upscaled
def test_predict_input_equals_the_training_frame(tiny, size):
    """The training pipeline's un-augmented target frame (what the losses compare) is exactly what
    predict feeds the network for the same file."""
    from dcpi.data import SyntheticDataModule

    dm = SyntheticDataModule(str(tiny), height=size[0], width=size[1], batch_size=1, num_workers=0)
    dm.setup("fit")
    ds = dm.train_dataloader().dataset
    ds = getattr(ds, "ds", ds)  # the dataset under the keyed-augmentation wrapper
    ds.augment = False
    for i in range(min(len(ds), 2)):
        item = ds._load_train(i)
        sample = ds._build_train(item, i)
        ti = list(ds.frame_ids).index(0)
        got = ImageFilesDataset([Path(item.paths[ti])], *size)[0]["image"]
        want = sample["frames"][ti]
        assert got.shape == want.shape == (3, *size)
        assert torch.equal(got, want), (i, (got - want).abs().max())
