"""dcpi.data.base: the intrinsics rule every dataset applies, and one augmentation draw per snippet."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from dcpi.data import FolderDataset
from tests.datatrees import FH, FOLDER_K, FW, texture, write_lines


def _K(fx, fy, cx, cy) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


#: published intrinsics at the native size (H, W) of each camera
REAL_CAMERAS = {
    "kitti_2011_09_26": (_K(721.5377, 721.5377, 609.5593, 172.854), (375, 1242)),
    "kitti_2011_09_30": (_K(707.0912, 707.0912, 601.8873, 183.1104), (370, 1226)),
    "kitti_2011_10_03": (_K(718.856, 718.856, 607.1928, 185.2157), (376, 1241)),
    "ddad_camera_01": (_K(2181.5, 2181.5, 928.0, 615.9), (1216, 1936)),
    "nuscenes_cam_front": (_K(1266.417, 1266.417, 816.267, 491.507), (900, 1600)),
    "waymo_front": (_K(2055.6, 2055.6, 939.7, 641.1), (1280, 1920)),
    "cityscapes": (_K(2262.52, 2265.30, 1096.98, 513.137), (1024, 2048)),
    "nyu_v2": (_K(518.86, 519.47, 325.58, 253.74), (480, 640)),
}


@pytest.mark.parametrize("name", sorted(REAL_CAMERAS))
def test_the_intrinsics_rule_passes_real_cameras_and_catches_unscaled_k(name):
    from dcpi.data.base import intrinsics_problem

    K, (h, w) = REAL_CAMERAS[name]
    assert intrinsics_problem(K, (h, w)) is None
    for th, tw in ((192, 640), (384, 640), (288, 512), (320, 480), (128, 416)):  # resized, K scaled along
        Ks = K.copy()
        Ks[0] *= tw / w
        Ks[1] *= th / h
        assert intrinsics_problem(Ks, (th, tw)) is None, (th, tw)
    cropped = K.copy()
    cropped[1, 2] -= h // 3  # the top third cut off (a crop on one side moves cy only)
    assert intrinsics_problem(cropped, (h - h // 3, w)) is None
    for s in (2.0, 0.5):  # the images stored at 2x / 0.5x, K not rescaled
        why = intrinsics_problem(K, (round(h * s), round(w * s)))
        assert why is not None and "without rescaling K" in why, (s, why)
    normalised = np.array([[K[0, 0] / w, 0, 0.5], [0, K[1, 1] / h, 0.5], [0, 0, 1]])
    assert "normalised" in intrinsics_problem(normalised, (h, w))


def test_color_jitter_same_parameters_on_every_frame_and_frames_untouched(tmp_path):
    root = tmp_path / "f"
    d = root / "training" / "s"
    d.mkdir(parents=True)
    np.savetxt(d / "cam.txt", FOLDER_K)
    cv2.imwrite(str(d / "000000.png"), texture(np.random.default_rng(1), FH, FW))
    for i in range(1, 4):  # byte-identical frames
        (d / f"{i:06d}.png").write_bytes((d / "000000.png").read_bytes())
    write_lines(root / "train.txt", ["s"])
    plain = FolderDataset(str(root), "train", FH, FW, augment=False)
    jit = FolderDataset(str(root), "train", FH, FW, flip_p=0.0, jitter_p=1.0)
    torch.manual_seed(0)
    for i in range(len(jit)):
        s, p = jit[i], plain[i]
        assert torch.equal(s["frames"], p["frames"])  # frames stay un-augmented
        assert not torch.allclose(s["frames_aug"], s["frames"])
        assert torch.equal(s["frames_aug"][0], s["frames_aug"][1]) and torch.equal(s["frames_aug"][0], s["frames_aug"][2])
