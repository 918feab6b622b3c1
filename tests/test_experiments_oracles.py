"""dcpi.experiments.oracles: the GT flow and GT pose in place of the FlowNet and the PoseNet."""
import pytest
import torch

from dcpi.experiments.oracles import OracleFeed, OracleFlow, OraclePose, pair_indices, posenet_scale, uses_oracle


def _batch(B=2, H=8, W=8):
    P = torch.eye(4).repeat(B, 3, 1, 1)
    P[:, 1, :3, 3] = torch.tensor([1.0, 2.0, -4.0])
    P[:, 2, :3, 3] = torch.tensor([0.0, 0.0, 2.0])
    return {"frames": torch.rand(B, 3, 3, H, W), "frame_ids": torch.tensor([[0, -1, 1]] * B),
            "flow_gt": torch.randn(B, 2, H, W), "poses_gt": P, "pose_gt": P[:, 2]}


def test_pair_indices_follow_the_frame_offsets():
    assert pair_indices({"frame_ids": torch.tensor([[0, -1, 1]])}) == (0, 2)
    assert pair_indices({"frame_ids": torch.tensor([[-2, 0, 2]])}) == (1, 2)  # stride 2


def test_oracle_flow_returns_the_fed_flow_and_refuses_a_batch_it_was_not_given():
    net, b = OracleFlow(), _batch()
    assert not net.trainable and not list(net.parameters())
    with pytest.raises(RuntimeError, match="no GT flow"):
        net(b["frames"][:, 0], b["frames"][:, 2])
    net.flow = b["flow_gt"]
    assert torch.equal(net(b["frames"][:, 0], b["frames"][:, 2]), b["flow_gt"])
    with pytest.raises(RuntimeError, match="no GT flow"):
        net(b["frames"][:1, 0], b["frames"][:1, 2])  # another batch's size


def test_oracle_pose_scales_the_gt_translation_and_leaves_the_batch_alone():
    oracle, b = OraclePose(0.5), _batch()
    with pytest.raises(RuntimeError, match="no GT pose of frame -1"):
        oracle.pose(b["frames"][:, 0], None, -1)
    oracle.feed(b)
    T = oracle.pose(b["frames"][:, 0], None, -1)
    assert torch.equal(T[:, :3, 3], torch.tensor([[0.5, 1.0, -2.0]] * 2))
    assert torch.equal(T[:, :3, :3], b["poses_gt"][:, 1, :3, :3])
    assert torch.equal(b["poses_gt"][:, 1, :3, 3], torch.tensor([[1.0, 2.0, -4.0]] * 2))
    with pytest.raises(RuntimeError, match="no GT pose"):
        oracle.pose(torch.zeros(3, 3, 8, 8), None, 1)
    with pytest.raises(RuntimeError, match="poses_gt"):
        oracle.feed({"frame_ids": b["frame_ids"]})


def test_oracle_feed_hands_the_gt_over_for_one_step_only():
    module = torch.nn.Module()
    module.flow_net, module.pose_net = OracleFlow(), OraclePose(1.0)
    assert uses_oracle(module)
    feed, b = OracleFeed(), _batch()
    feed.on_train_batch_start(None, module, b, 0)
    assert module.flow_net.flow is b["flow_gt"] and module.pose_net.poses is not None
    feed.on_train_batch_end(None, module, None, b, 0)
    assert module.flow_net.flow is None and module.pose_net.poses is None
    with pytest.raises(RuntimeError, match="flow_gt"):
        feed.on_train_batch_start(None, module, {k: v for k, v in b.items() if k != "flow_gt"}, 0)
    plain = torch.nn.Module()
    plain.flow_net, plain.pose_net = None, torch.nn.Identity()
    assert not uses_oracle(plain)


def test_posenet_scale_is_the_median_translation_ratio():
    class Scaled(torch.nn.Module):  # a PoseNet whose translation is k times the GT one
        def __init__(self, batches, ks):
            super().__init__()
            self.it = iter(zip(batches, ks, strict=True))

        def pose(self, img_t, img_s, fid):
            b, k = next(self.it)
            T = b["pose_gt"].clone()
            T[:, :3, 3] *= k
            return T

    batches = [_batch(), _batch(), _batch()]
    net = Scaled(batches, [2.0, 3.0, 5.0])
    assert posenet_scale(net, batches) == pytest.approx(3.0)
    with pytest.raises(ValueError, match="no batch"):
        posenet_scale(net, [])
