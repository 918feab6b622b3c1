"""Monodepth2's pose network (Godard et al., ICCV 2019), as used by DCPI-Depth.

Network
    A ResNet-18 (torchvision, no classifier) whose first conv takes the two frames stacked along
    the channels (6 channels), normalised inside as ``(x - 0.45) / 0.225``.  With ImageNet
    weights (``pretrained=True``, or a 3-channel ResNet checkpoint through ``weights_path``) the
    conv1 kernel is duplicated along the input channels and halved, as in Monodepth2.  The pose
    decoder: 1x1 conv 512 -> 256 + ReLU, two 3x3 convs 256 -> 256 (zero padding) + ReLU, 1x1 conv
    256 -> 6, mean over the spatial positions, times 0.01.  The 6-vector is
    ``[axis-angle (3), translation (3)]``.

Convention (precise)
    ``forward(img_a, img_b)`` takes a pair *in temporal order* (``a`` earlier than ``b``) and
    returns the raw (B,6) vector; it is interpreted as ``T_{a->b} = pose_vec2mat(vec)``, the
    rigid transform mapping camera-a coordinates to camera-b coordinates
    (``X_b = R X_a + t``).  :meth:`PoseNet.pose` returns ``T_{t->s}`` (target-camera coordinates
    to source-camera coordinates, ``dcpi.geometry``'s convention) for a source frame at offset
    ``frame_id`` from the target, always feeding the frames in temporal order:

    * ``frame_id > 0`` (source after target): ``T_{t->s} = pose_vec2mat(net(target, source))``;
    * ``frame_id < 0`` (source before target): ``T_{t->s} = invert_pose(pose_vec2mat(net(source, target)))``.

    This is Monodepth2's scheme (``invert=(frame_id < 0)``); ``pose_vec2mat`` builds
    ``[R(axis-angle) | t]``, the matrix of Monodepth2's ``transformation_from_parameters(axisangle,
    translation, invert=False)``, and ``invert_pose`` the one of ``invert=True``.

Released models
    ``weights_path=<folder with pose_encoder.pth + pose.pth>`` (or a list of the two files), as the
    official release and Monodepth2 save them.  ``pose_encoder.pth`` holds ``encoder.<torchvision
    ResNet name>`` with a 6-channel conv1 (its unused ImageNet classifier ``encoder.fc.*`` is
    ignored); ``pose.pth`` the ``PoseDecoder`` ModuleList ``net.0..3`` = squeeze, pose0, pose1,
    pose2.  The release's decoder predicts 2 frames (``pose2`` has 12 output channels, read as
    ``view(-1, 2, 1, 6)``) and its trainer uses frame index 0: its first 6 output channels are
    loaded.
"""
from __future__ import annotations

import re

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .record import RecordsInit
from .resnet import build_resnet
from .weights import Conversion, LoadReport, WeightsPath, load_weights

_RELEASE_POSE_KEY = re.compile(r"^net\.(\d+)\.(weight|bias)$")
_RELEASE_POSE_ORDER = ("squeeze", "pose0", "pose1", "pose2")

__all__ = ["PoseNet", "PoseDecoder"]


class PoseDecoder(nn.Module):
    """Monodepth2's pose decoder for one pair: (B,512,h,w) -> (B,6)."""

    def __init__(self, in_channels: int = 512) -> None:
        super().__init__()
        self.squeeze = nn.Conv2d(in_channels, 256, 1)
        self.pose0 = nn.Conv2d(256, 256, 3, padding=1)
        self.pose1 = nn.Conv2d(256, 256, 3, padding=1)
        self.pose2 = nn.Conv2d(256, 6, 1)

    def forward(self, f: Tensor) -> Tensor:
        x = F.relu(self.squeeze(f))
        x = F.relu(self.pose0(x))
        x = F.relu(self.pose1(x))
        return 0.01 * self.pose2(x).mean(dim=(2, 3))


def _adapt_conv1(key: str, value: Tensor, target: Tensor) -> Tensor | None:
    """3-channel ImageNet conv1 -> 6 channels: duplicated along the input channels and halved."""
    if key.endswith("conv1.weight") and value.dim() == 4 and value.shape[1] * 2 == target.shape[1]:
        return torch.cat([value, value], 1) / 2
    return None


class PoseNet(RecordsInit):
    """Two-frame ResNet-18 pose network (see the module docstring for the convention). It records its
    constructor arguments (:mod:`dcpi.models.record`), so a checkpoint can rebuild it.

    Args:
        pretrained: ImageNet ResNet-18 weights (torchvision ``IMAGENET1K_V1``), conv1 duplicated
            and halved.
        weights_path: a local checkpoint: a whole PoseNet, or a (3-channel) ResNet-18 state dict; or
            a released model: a folder with ``pose_encoder.pth`` + ``pose.pth`` or a list of the two.
        strict_load: True: any missing / unexpected / mismatched key is an error; None (default):
            strict for a release folder or list, a warning for a partial load of a single file;
            False: accept a partial load.
        num_layers: ResNet depth of the encoder (18 in the paper).
        init_translation: the translation ``t`` (3 values, ``T_{a->b}`` of a pair in temporal
            order) that the untrained network predicts, set through the bias of its last layer
            (Monodepth2 and the release start from ~0). A forward-driving prior such as
            ``[0, 0, -0.05]`` (the camera moves along +z, so points come 0.05 closer per frame)
            starts the depth scale where near objects fit in ``[min_depth, max_depth]``; see
            docs/results.md, section 3. Loaded weights replace it.
        trust_pickled_weights: read a ``weights_path`` file that ``torch.load(weights_only=True)``
            refuses (e.g. an old Lightning checkpoint with pickled hyper-parameters) as a full
            pickle. Unpickling can run code from the file: set it only for files you trust. False
            (default): such a file is an error naming it.
    """

    release_files: tuple[str, ...] = ("pose_encoder.pth", "pose.pth")

    def __init__(self, pretrained: bool = False, weights_path: str | list[str] | None = None,
                 strict_load: bool | None = None, num_layers: int = 18,
                 init_translation: list[float] | None = None, trust_pickled_weights: bool = False) -> None:
        super().__init__()
        self.load_report: LoadReport | None = None
        resnet, channels = build_resnet(num_layers, pretrained=pretrained)
        w3 = resnet.conv1.weight.detach()
        resnet.conv1 = nn.Conv2d(6, 64, kernel_size=7, stride=2, padding=3, bias=False)
        if pretrained:
            with torch.no_grad():
                resnet.conv1.weight.copy_(torch.cat([w3, w3], 1) / 2)
        self.encoder = resnet
        self.decoder = PoseDecoder(channels[-1])
        if init_translation is not None:
            if len(init_translation) != 3:
                raise ValueError(f"PoseNet: init_translation needs 3 values (t_x, t_y, t_z), got {init_translation}")
            with torch.no_grad():  # the decoder's output is 0.01 * conv: undo the scale
                self.decoder.pose2.bias[3:] = torch.as_tensor(init_translation, dtype=torch.float32) / 0.01
        if weights_path is not None:
            self.load_weights(weights_path, strict=strict_load, trust_pickled_weights=trust_pickled_weights)

    @staticmethod
    def _is_release_layout(sd: dict[str, Tensor]) -> bool:
        return any(_RELEASE_POSE_KEY.match(k) for k in sd)

    @staticmethod
    def _convert_release(sd: dict[str, Tensor]) -> Conversion:
        """Release keys -> ours: ``net.<i>`` -> decoder modules, frame 0 of ``pose2``."""
        out: dict[str, Tensor] = {}
        ignored: dict[str, str] = {}
        adapted: list[str] = []
        for k, v in sd.items():
            if k.startswith("encoder.fc."):
                ignored[k] = "the ImageNet classifier of Monodepth2's ResnetEncoder, unused by the pose network"
                continue
            m = _RELEASE_POSE_KEY.match(k)
            if m is None or int(m[1]) >= len(_RELEASE_POSE_ORDER):
                out[k] = v
                continue
            name = f"decoder.{_RELEASE_POSE_ORDER[int(m[1])]}.{m[2]}"
            if name.startswith("decoder.pose2.") and v.shape[0] != 6:
                if v.shape[0] % 6 != 0:
                    raise ValueError(f"pose.pth: {k} has {v.shape[0]} output channels, not a multiple of 6 "
                                     "(6 per predicted frame: axis-angle, translation)")
                v = v[:6].clone()  # frame index 0 of view(-1, frames, 1, 6)
                adapted.append(name)
            out[name] = v
        return Conversion(out, ignored, adapted)

    def load_weights(self, path: WeightsPath, strict: bool | None = None,
                     trust_pickled_weights: bool = False) -> LoadReport:
        """Load a checkpoint file, or a release folder (``pose_encoder.pth`` + ``pose.pth``) / a list
        of its files; see :mod:`dcpi.models.weights` (``trust_pickled_weights``: read a file that
        weights_only=True refuses as a full pickle)."""
        self.load_report = load_weights(
            self, path, strict=strict, release_files=self.release_files, convert=self._convert_release,
            is_release_layout=self._is_release_layout, prefixes=("", "encoder."), adapt=_adapt_conv1,
            what="PoseNet", trust_pickled_weights=trust_pickled_weights,
        )
        return self.load_report

    def forward(self, img_a: Tensor, img_b: Tensor) -> Tensor:
        """Raw pose vector (B,6) for the pair (a, b) in temporal order; means ``T_{a->b}``."""
        if img_a.shape != img_b.shape or img_a.dim() != 4 or img_a.shape[1] != 3:
            raise ValueError(f"PoseNet expects two (B,3,H,W) images of equal shape, got "
                             f"{tuple(img_a.shape)} and {tuple(img_b.shape)}")
        x = (torch.cat([img_a, img_b], 1) - 0.45) / 0.225
        e = self.encoder
        x = e.relu(e.bn1(e.conv1(x)))
        x = e.layer4(e.layer3(e.layer2(e.layer1(e.maxpool(x)))))
        return self.decoder(x)

    def pose(self, img_target: Tensor, img_source: Tensor, frame_id: int) -> Tensor:
        """``T_{t->s}`` (B,4,4): maps target-camera coordinates to source-camera coordinates."""
        from dcpi.geometry import invert_pose, pose_vec2mat

        if frame_id > 0:
            return pose_vec2mat(self(img_target, img_source))
        if frame_id < 0:
            return invert_pose(pose_vec2mat(self(img_source, img_target)))
        raise ValueError("frame_id must be non-zero (the offset of the source frame from the target)")
