"""dcpi.experiments.priors: a prior's EPE and its triangulated depth, against the synthetic set's exact GT."""
import math

import pytest
import torch

from dcpi.experiments.oracles import pair_indices
from dcpi.experiments.priors import bands_table, prior_quality, quality_table


@pytest.fixture(scope="module")
def val_batches(tiny_synthetic):
    from dcpi.data import SyntheticDataModule

    dm = SyntheticDataModule(str(tiny_synthetic), batch_size=2, num_workers=0)
    dm.setup("fit")
    return list(dm.val_dataloader())


class _Shifted:
    """The batch's GT flow plus a constant vector: a prior whose EPE is known exactly."""

    def __init__(self, batches, du: float, dv: float) -> None:
        self.flows = [b["flow_gt"] for b in batches]
        self.frames = [b["frames"][:, pair_indices(b)[0]] for b in batches]
        self.d = torch.tensor([du, dv]).view(1, 2, 1, 1)

    def __call__(self, img_t, img_s):
        i = next(k for k, f in enumerate(self.frames) if f.shape == img_t.shape and torch.equal(f, img_t))
        return self.flows[i] + self.d


def test_epe_fl_and_triangulated_depth_of_known_priors(val_batches):
    res = prior_quality(val_batches, {"exact": _Shifted(val_batches, 0, 0), "off5": _Shifted(val_batches, 3, 4),
                                      "off1": _Shifted(val_batches, 0, 1)})
    gt, exact, off5, off1 = res["gt_flow"], res["exact"], res["off5"], res["off1"]
    assert gt["epe_static_mean"] == 0 and gt["fl_static"] == 0 and gt["pixels_static"] > 0 and gt["pixels_dynamic"] > 0
    # (3, 4) px everywhere: EPE 5 px on every pixel; an outlier wherever 5 > 5 % of |F_gt| (all: |F_gt| < 100 px here)
    assert off5["epe_static_mean"] == pytest.approx(5.0, abs=1e-5) and off5["epe_static_median"] == pytest.approx(5.0, abs=1e-5)
    assert off5["epe_dynamic_mean"] == pytest.approx(5.0, abs=1e-5) and off5["fl_static"] == pytest.approx(100.0)
    assert off1["epe_all_mean"] == pytest.approx(1.0, abs=1e-5) and off1["fl_static"] == 0  # 1 px < 3 px: no outlier
    # D^G from the GT flow and the GT pose is the GT depth where the camera moves (eq. 6); the exact prior is the same
    per = gt["per_image"]
    moving = [i for i, t in enumerate(per["gt_pose_t_norm"]) if t > 0.01]
    assert moving and gt["n_images"] == len(per["gt_pose_t_norm"]) == len(per["dg_abs_rel_metric_median"])
    assert max(per["dg_abs_rel_metric_median"][i] for i in moving) < 1e-3, per
    assert exact["dg_abs_rel_metric_median"] == gt["dg_abs_rel_metric_median"]
    shifted = [v for i, v in enumerate(off1["per_image"]["dg_abs_rel_metric_median"]) if i in moving and math.isfinite(v)]
    assert shifted and min(shifted) > 1e-3  # a 1 px error shows in D^G (NaN: no static pixel left valid)
    shares = [b["share"] for b in gt["bands"]]
    assert all(0 <= s <= 1 for s in shares) and 0.5 < sum(shares) <= 1 + 1e-9
    assert sum(b["pixels"] for b in gt["bands"]) <= gt["dg_valid_static"] * gt["pixels_static"] + 1
    table = quality_table(res)
    assert "| off5 | 5.000 | 5.000 | 100.0 |" in table and table.count("\n") == 5
    assert "off1: median / mean" in bands_table(res)


def test_bad_priors_and_inputs_are_refused(val_batches):
    with pytest.raises(ValueError, match="control"):
        prior_quality(val_batches, {"gt_flow": _Shifted(val_batches, 0, 0)})
    with pytest.raises(ValueError, match=r"prior 'half'.*shape"):
        prior_quality(val_batches, {"half": lambda a, b: torch.zeros(a.shape[0], 2, 4, 4)})
    with pytest.raises(ValueError, match="lacks"):
        prior_quality([{"frames": val_batches[0]["frames"]}], {})
    with pytest.raises(ValueError, match="no batch"):
        prior_quality([], {})
    with pytest.raises(ValueError, match="bands"):
        prior_quality(val_batches, {}, bands=(0.0,))
    assert math.isnan(prior_quality(val_batches, {}, bands=(500.0, 600.0))["gt_flow"]["bands"][0]["abs_rel_median"])
