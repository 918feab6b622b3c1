"""configs/kitti.yaml runs the release's KITTI recipe (issue #38 item 3; the values are those of
../shared/notes/reference-facts.md: the release's scripts/training.sh and options.py)."""

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def kitti() -> dict:
    out = subprocess.run([sys.executable, "cli.py", "fit", "--config", "configs/kitti.yaml", "--print_config"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return yaml.safe_load(out.stdout)


def test_kitti_trainer_is_the_release_fp32_30_epochs(kitti):
    assert str(kitti["trainer"]["precision"]) == "32"
    assert kitti["trainer"]["max_epochs"] == 30


def test_kitti_batch_and_data_are_the_release_script(kitti):
    data = kitti["data"]
    assert data["class_path"] == "dcpi.data.KittiDataModule"
    assert data["init_args"]["batch_size"] == 8  # the paper states 12
    assert (data["init_args"]["height"], data["init_args"]["width"]) == (192, 640)
    assert data["init_args"]["pseudo_depth"] == "leres_depth"


def test_kitti_losses_are_the_release_options(kitti):
    model = kitti["model"]["init_args"]
    loss = model["loss"]
    assert (loss["min_depth"], loss["max_depth"]) == (0.1, 80.0)
    assert loss["normal_weight"] == 0.01
    assert (loss["cpg_weight"], loss["dpc_weight"], loss["bsca_weight"]) == (0.01, 0.2, 0.2)
    assert (loss["cgdc_outlier"], loss["dpc_outlier"], loss["bsca_outlier"]) == (2.0, 0.2, 0.5)
    assert model["depth_net"]["init_args"]["variant"] == "lite-mono-8m"


def test_the_default_depth_range_elsewhere_is_unchanged():
    """Only the KITTI config sets 80 m: the dataclass default stays (docs/fidelity.md records both)."""
    from dcpi.losses.objective import LossConfig

    assert LossConfig().max_depth == 100.0
