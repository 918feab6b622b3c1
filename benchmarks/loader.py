"""Data-loading throughput: dcpi's pipeline vs. a PIL-LANCZOS (Monodepth2-style) pipeline.

Both produce, per sample, 3 frames (target, -1, +1) of 375x1242 JPEGs resized to 192x640,
un-augmented and colour-jittered tensors, a random horizontal flip (p = 0.5), colour jitter
(p = 0.5, one parameter set per sample) and K at 4 scales.

* ``dcpi``: :class:`dcpi.data.FolderDataset` (cv2.imread, antialiased bilinear resize on uint8
  through torch's channels-last path, one float conversion, tensor jitter with an OpenCV hue step).
* ``pil``: PIL open -> convert RGB -> flip -> resize LANCZOS -> ToTensor, jitter on the PIL
  image (torchvision functional), K at 4 scales with numpy -- the same work.
* ``pil-4scales`` (reference only): Monodepth2's full pipeline, which also builds the images at
  4 scales (chained LANCZOS resizes) and converts every scale twice.

Single process, one thread for torch and OpenCV (as in a DataLoader worker). Run:
``python benchmarks/loader.py [--samples 60] [--repeats 3]``.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from PIL import Image
from torchvision.transforms import functional as TVF

from dcpi.data import FolderDataset
from dcpi.data.transforms import sample_aug

H, W, SRC_H, SRC_W, NUM_SCALES = 192, 640, 375, 1242, 4
K_NORM = np.array([[0.58, 0, 0.5, 0], [0, 1.92, 0.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]], np.float32)


def make_set(root: Path, frames: int, seed: int = 0) -> None:
    """A one-scene folder-format set of textured 375x1242 JPEGs (quality 95)."""
    rng = np.random.default_rng(seed)
    d = root / "training" / "scene"
    d.mkdir(parents=True)
    np.savetxt(d / "cam.txt", [[721.5, 0, 609.6], [0, 721.5, 172.9], [0, 0, 1]])
    base = rng.integers(0, 256, size=(SRC_H // 8 + 1, SRC_W // 8 + 1, 3), dtype=np.uint8)
    for i in range(frames):
        noise = rng.integers(-20, 21, size=(SRC_H, SRC_W, 3))
        img = cv2.resize(np.roll(base, i, axis=1), (SRC_W, SRC_H), interpolation=cv2.INTER_CUBIC)
        img = np.clip(img.astype(np.int32) + noise, 0, 255).astype(np.uint8)
        cv2.imwrite(str(d / f"{i:06d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    (root / "train.txt").write_text("scene\n")


def _pil_jitter(img: Image.Image, j) -> Image.Image:
    for op in j.order:
        if op == 0:
            img = TVF.adjust_brightness(img, j.brightness)
        elif op == 1:
            img = TVF.adjust_contrast(img, j.contrast)
        elif op == 2:
            img = TVF.adjust_saturation(img, j.saturation)
        else:
            img = TVF.adjust_hue(img, j.hue)
    return img


class PILPipeline:
    """The same sample as FolderDataset, built the Monodepth2 way with PIL."""

    def __init__(self, ds: FolderDataset, all_scales: bool = False):
        self.samples = ds.samples
        self.all_scales = all_scales

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        d, names, _ = self.samples[i]
        aug = sample_aug(0.5, 0.5)
        out = {}
        for k, n in enumerate(names):
            with open(d / n, "rb") as f:
                img = Image.open(f).convert("RGB")
            if aug.flip:
                img = img.transpose(Image.FLIP_LEFT_RIGHT)
            scales = [img.resize((W, H), Image.LANCZOS)]
            if self.all_scales:
                for s in range(1, NUM_SCALES):
                    scales.append(scales[-1].resize((W // 2**s, H // 2**s), Image.LANCZOS))
            for s, im in enumerate(scales):
                out[("color", k, s)] = TVF.to_tensor(im)
                out[("color_aug", k, s)] = TVF.to_tensor(_pil_jitter(im, aug.jitter) if aug.jitter else im)
        for s in range(NUM_SCALES):
            K = K_NORM.copy()
            K[0, :] *= W // 2**s
            K[1, :] *= H // 2**s
            out[("K", s)] = torch.from_numpy(K)
            out[("inv_K", s)] = torch.from_numpy(np.linalg.pinv(K))
        return out


def rate(ds, n: int, repeats: int) -> float:
    """Best-of-``repeats`` samples/s over ``n`` samples (cycling through the dataset)."""
    best = 0.0
    ds[0]  # warm-up (imports, caches)
    for _ in range(repeats):
        t = time.perf_counter()
        for i in range(n):
            ds[i % len(ds)]
        best = max(best, n / (time.perf_counter() - t))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=60, help="samples per timed run")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per pipeline (best is kept)")
    ap.add_argument("--frames", type=int, default=24, help="JPEGs in the generated scene")
    ap.add_argument("--no-4scales", action="store_true", help="skip the 4-scale Monodepth2 reference")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        make_set(Path(tmp), args.frames)
        ds = FolderDataset(tmp, "train", H, W, frame_ids=[0, -1, 1], num_scales=NUM_SCALES, flip_p=0.5, jitter_p=0.5)
        s = ds[0]
        assert s["frames"].shape == (3, 3, H, W) and s["K_scales"].shape == (NUM_SCALES, 3, 3)
        ours = rate(ds, args.samples, args.repeats)
        pil = rate(PILPipeline(ds), args.samples, args.repeats)
        print(f"input {SRC_W}x{SRC_H} JPEG -> {W}x{H}, 3 frames, K at {NUM_SCALES} scales, flip/jitter p=0.5, 1 thread")
        print(f"dcpi (cv2 decode, AA resize u8):  {ours:7.2f} samples/s")
        print(f"PIL LANCZOS (same work):          {pil:7.2f} samples/s")
        print(f"ratio dcpi / PIL:                 {ours / pil:7.2f}x")
        if not args.no_4scales:
            pil4 = rate(PILPipeline(ds, all_scales=True), args.samples, args.repeats)
            print(f"PIL LANCZOS, 4 image scales (Monodepth2 reference): {pil4:7.2f} samples/s "
                  f"(dcpi is {ours / pil4:.2f}x)")


if __name__ == "__main__":
    main()
