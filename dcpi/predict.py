"""Prediction on user media: an image, a folder of images, or a video file.

``MediaDataModule`` reads the input (OpenCV), resizes every frame to the network's input size
(antialiased) and batches them; ``DepthWriter`` resizes each predicted depth back to the frame's
own size and writes ``<name>.npy`` (float32 depth) and ``<name>.png`` (magma-colourised inverse
depth), plus an mp4 of the colourised depth for a video input.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Iterator, Optional

import cv2
import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter
from torch.utils.data import DataLoader, Dataset, IterableDataset

log = logging.getLogger(__name__)

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v"}


class MediaError(ValueError):
    """Unreadable or unsupported prediction input (the message names the file)."""


def _to_tensor(bgr: np.ndarray, height: int, width: int) -> torch.Tensor:
    h, w = bgr.shape[:2]
    interp = cv2.INTER_AREA if (h > height or w > width) else cv2.INTER_LINEAR
    rgb = cv2.cvtColor(cv2.resize(bgr, (width, height), interpolation=interp), cv2.COLOR_BGR2RGB)
    return torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0)


class ImageFilesDataset(Dataset):
    def __init__(self, files: list[Path], height: int, width: int) -> None:
        self.files, self.height, self.width = files, height, width

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> dict[str, Any]:
        path = self.files[i]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise MediaError(f"cannot read image {path}")
        return {"image": _to_tensor(bgr, self.height, self.width), "name": path.stem,
                "orig_size": torch.tensor(bgr.shape[:2]), "index": i}


class VideoDataset(IterableDataset):
    def __init__(self, path: Path, height: int, width: int) -> None:
        self.path, self.height, self.width = path, height, width
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise MediaError(f"cannot open video {path}")
        self.fps = cap.get(cv2.CAP_PROP_FPS) or 10.0
        cap.release()

    def __iter__(self) -> Iterator[dict[str, Any]]:
        cap = cv2.VideoCapture(str(self.path))
        i = 0
        try:
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                yield {"image": _to_tensor(bgr, self.height, self.width), "name": f"{self.path.stem}_{i:06d}",
                       "orig_size": torch.tensor(bgr.shape[:2]), "index": i}
                i += 1
        finally:
            cap.release()
        if i == 0:
            raise MediaError(f"video {self.path} has no readable frame")


class MediaDataModule(L.LightningDataModule):
    """Predict-only DataModule for an image, a folder of images or a video.

    Args:
        input: path of an image, a folder (its images, sorted by name) or a video file.
        height, width: the network's input size (multiples of 32).
        batch_size, num_workers: loader settings (a video is read sequentially).
    """

    def __init__(self, input: str, height: int = 192, width: int = 640, batch_size: int = 8, num_workers: int = 0) -> None:
        super().__init__()
        self.input = Path(input)
        self.height, self.width = height, width
        self.batch_size, self.num_workers = batch_size, num_workers
        self.is_video = False
        self.fps = 10.0

    def setup(self, stage: Optional[str] = None) -> None:
        p = self.input
        if not p.exists():
            raise MediaError(f"prediction input {p} does not exist")
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_EXTS)
            if not files:
                raise MediaError(f"folder {p} holds no image ({', '.join(sorted(IMAGE_EXTS))})")
            self.dataset = ImageFilesDataset(files, self.height, self.width)
        elif p.suffix.lower() in IMAGE_EXTS:
            self.dataset = ImageFilesDataset([p], self.height, self.width)
        elif p.suffix.lower() in VIDEO_EXTS:
            self.dataset = VideoDataset(p, self.height, self.width)
            self.is_video, self.fps = True, self.dataset.fps
        else:
            raise MediaError(f"unsupported prediction input {p}: expected an image, a folder or a video")

    def predict_dataloader(self) -> DataLoader:
        workers = 0 if self.is_video else self.num_workers
        return DataLoader(self.dataset, batch_size=self.batch_size, num_workers=workers, shuffle=False)


def colorize_depth(depth: np.ndarray) -> np.ndarray:
    """Magma-colourised inverse depth (BGR uint8), normalised to its 95th percentile."""
    disp = 1.0 / np.maximum(depth, 1e-6)
    lo, hi = float(disp.min()), float(np.percentile(disp, 95))
    x = np.clip((disp - lo) / max(hi - lo, 1e-12), 0, 1)
    return cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)


class DepthWriter(BasePredictionWriter):
    """Writes each predicted depth, at the input frame's own size, as .npy and a magma PNG.

    Args:
        output_dir: where to write.
        save_npy, save_png: which files to write per frame.
        video: also write ``<input stem>_depth.mp4`` when the input is a video.
    """

    def __init__(self, output_dir: str, save_npy: bool = True, save_png: bool = True, video: bool = True) -> None:
        super().__init__(write_interval="batch")
        self.output_dir = Path(output_dir)
        self.save_npy, self.save_png, self.video = save_npy, save_png, video
        self._writer = None
        self.count = 0

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx, dataloader_idx=0):
        self.output_dir.mkdir(parents=True, exist_ok=True)
        depth = prediction.detach().float().cpu()
        for b in range(depth.shape[0]):
            h, w = (int(v) for v in batch["orig_size"][b])
            d = cv2.resize(depth[b, 0].numpy(), (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float32)
            name = batch["name"][b]
            if self.save_npy:
                np.save(self.output_dir / f"{name}.npy", d)
            color = colorize_depth(d)
            if self.save_png:
                cv2.imwrite(str(self.output_dir / f"{name}.png"), color)
            dm = getattr(trainer, "datamodule", None)
            if self.video and getattr(dm, "is_video", False):
                if self._writer is None:
                    path = self.output_dir / f"{dm.input.stem}_depth.mp4"
                    self._writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), dm.fps, (w, h))
                self._writer.write(color)
            self.count += 1

    def on_predict_end(self, trainer, pl_module) -> None:
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        log.info("wrote %d depth maps to %s", self.count, self.output_dir)
