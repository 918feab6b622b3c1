"""Prediction on user media: an image, a folder of images, or a video file.

``MediaDataModule`` reads the input (OpenCV), resizes every frame to the network's input size
(antialiased) and batches them; ``DepthWriter`` resizes each predicted depth back to the frame's
own size and writes ``<name>.npy`` (float32 depth) and ``<name>.png`` (magma-colourised inverse
depth), plus an mp4 of the colourised depth for a video input.

``predict_onnx`` runs the same reader and writer with the DepthNet exported to ONNX and run by
ONNX Runtime instead of Lightning's eager predict loop (``predict --backend onnx``; the optional
``onnx`` and ``onnxruntime`` packages, ``pip install -e ".[export]"``).
"""
from __future__ import annotations

import logging
import tempfile
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Iterator, Optional, Sequence

import cv2
import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter
from torch.utils.data import DataLoader, Dataset, IterableDataset

from dcpi.eval.report import colorize

log = logging.getLogger(__name__)

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v"}


class MediaError(ValueError):
    """Unreadable or unsupported prediction input (the message names the file)."""


def _to_tensor(bgr: np.ndarray, height: int, width: int) -> torch.Tensor:
    """(3,H,W) float in [0,1], resized exactly as the datasets resize (``resize_image``:
    antialiased bilinear on uint8) so that a prediction sees what training and test saw."""
    from dcpi.data.transforms import images_to_tensor, resize_image

    return images_to_tensor([resize_image(bgr, height, width)], bgr=True)[0]


def _warn_if_small(name: str, h: int, w: int, height: int, width: int) -> None:
    if h < height or w < width:
        log.warning("%s is %dx%d (HxW), smaller than the network input %dx%d: it is upscaled, and the depth is "
                    "computed from interpolated pixels", name, h, w, height, width)


class ImageFilesDataset(Dataset):
    """Images read with OpenCV and resized to the network input; ``names`` are the output names
    (default: the file stems)."""

    def __init__(self, files: list[Path], height: int, width: int, names: Optional[list[str]] = None) -> None:
        self.files, self.height, self.width = files, height, width
        self.names = list(names) if names is not None else [f.stem for f in files]
        self._warned: set[int] = set()

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> dict[str, Any]:
        path = self.files[i]
        from dcpi.data.io import DatasetError, read_image

        try:  # the datasets' reader: a truncated JPEG is an error, not a half-grey picture
            bgr = read_image(path, bgr=True)
        except DatasetError as e:
            raise MediaError(f"cannot read image {path}: {e}") from e
        if i not in self._warned:
            self._warned.add(i)
            _warn_if_small(str(path), bgr.shape[0], bgr.shape[1], self.height, self.width)
        return {"image": _to_tensor(bgr, self.height, self.width), "name": self.names[i],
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
                if i == 0:
                    _warn_if_small(f"video {self.path}", bgr.shape[0], bgr.shape[1], self.height, self.width)
                yield {"image": _to_tensor(bgr, self.height, self.width), "name": f"{self.path.stem}_{i:06d}",
                       "orig_size": torch.tensor(bgr.shape[:2]), "index": i}
                i += 1
        finally:
            cap.release()
        if i == 0:
            raise MediaError(f"video {self.path} has no readable frame")


def resolve_input(input: str | Path) -> tuple[str, list[Path]]:
    """Check a prediction input without reading any pixel: ``("video", [file])`` or
    ``("images", sorted image files)``. Raises :class:`MediaError` naming the path."""
    p = Path(input)
    if not p.exists():
        raise MediaError(f"prediction input {p} does not exist")
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_EXTS)
        if not files:
            raise MediaError(f"folder {p} holds no image ({', '.join(sorted(IMAGE_EXTS))})")
        return "images", files
    if p.suffix.lower() in IMAGE_EXTS:
        return "images", [p]
    if p.suffix.lower() in VIDEO_EXTS:
        cap = cv2.VideoCapture(str(p))
        ok = cap.isOpened()
        cap.release()
        if not ok:
            raise MediaError(f"cannot open video {p}")
        return "video", [p]
    raise MediaError(f"unsupported prediction input {p}: expected an image ({', '.join(sorted(IMAGE_EXTS))}), "
                     f"a folder of images or a video ({', '.join(sorted(VIDEO_EXTS))})")


def output_names(files: list[Path]) -> list[str]:
    """One output name per input image: its stem, or ``<stem>_<ext>`` for the files whose stems
    collide (``frame.jpg`` and ``frame.png`` -> ``frame_jpg``, ``frame_png``), so that no two
    inputs share an output file. Comparison ignores case (case-insensitive file systems)."""
    counts: dict[str, int] = {}
    for f in files:
        counts[f.stem.lower()] = counts.get(f.stem.lower(), 0) + 1
    names = [f"{f.stem}_{f.suffix.lstrip('.')}" if counts[f.stem.lower()] > 1 else f.stem for f in files]
    seen: dict[str, int] = {}
    out = []
    for n in names:  # still equal (frame.JPG, frame.jpg): number them
        k = n.lower()
        seen[k] = seen.get(k, 0) + 1
        out.append(n if seen[k] == 1 else f"{n}_{seen[k]}")
    return out


def plan_outputs(input: str | Path, output_dir: str | Path, save_npy: bool = True, save_png: bool = True,
                 video: bool = True) -> tuple[str, list[Path], list[str]]:
    """Validate the input and the output folder before any model is loaded.

    Returns ``(kind, files, names)``. Raises :class:`MediaError` when the output is a file, or
    when any output would replace an input file."""
    kind, files = resolve_input(input)
    out = Path(output_dir)
    if out.exists() and not out.is_dir():
        raise MediaError(f"--output {out} is a file; predict writes its depth maps into a folder")
    if kind == "video":
        names = []
        planned = [out / f"{files[0].stem}_depth.mp4"] if video else []
    else:
        names = output_names(files)
        planned = [out / f"{n}{ext}" for n in names for ext, on in ((".npy", save_npy), (".png", save_png)) if on]
    inputs = {f.resolve() for f in files}
    for path in planned:
        if path.resolve() in inputs:
            raise MediaError(f"the output {path} would overwrite the input {path}; choose an --output folder "
                             f"other than the input's")
    return kind, files, names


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
        kind, files = resolve_input(self.input)
        if kind == "video":
            self.dataset = VideoDataset(files[0], self.height, self.width)
            self.is_video, self.fps = True, self.dataset.fps
        else:
            self.dataset = ImageFilesDataset(files, self.height, self.width, names=output_names(files))

    def predict_dataloader(self) -> DataLoader:
        workers = 0 if self.is_video else self.num_workers
        return DataLoader(self.dataset, batch_size=self.batch_size, num_workers=workers, shuffle=False)


def colorize_depth(depth: np.ndarray) -> np.ndarray:
    """Magma-colourised inverse depth (BGR uint8), normalised to its 95th percentile."""
    disp = 1.0 / np.maximum(depth, 1e-6)
    lo, hi = float(disp.min()), float(np.percentile(disp, 95))
    return colorize(disp, None, lo, hi)  # the package's one colour map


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


class StackWriter(BasePredictionWriter):
    """Collects the predicted depth of every sample and writes one float32 ``(N,H,W)`` ``.npy``
    in dataset order (the array ``cli.py score --kind depth`` reads).

    Used by ``cli.py predict`` on a DataModule's test set (``--stack PATH``)."""

    def __init__(self, path: str) -> None:
        super().__init__(write_interval="batch")
        self.path = Path(path)
        self._parts: list[tuple[int, np.ndarray]] = []

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx, dataloader_idx=0):
        depth = prediction.detach().float().cpu().numpy()
        if depth.ndim == 4:
            depth = depth[:, 0]
        idx = batch.get("index") if isinstance(batch, dict) else None
        for b in range(depth.shape[0]):
            i = int(idx[b]) if idx is not None else len(self._parts)
            self._parts.append((i, depth[b].astype(np.float32)))

    def on_predict_end(self, trainer, pl_module) -> None:
        if not self._parts or trainer.fast_dev_run:
            return
        self._parts.sort(key=lambda t: t[0])
        arr = np.stack([d for _, d in self._parts])
        self.path.parent.mkdir(parents=True, exist_ok=True)
        np.save(self.path, arr)
        print(f"wrote {self.path}: depth (N,H,W) = {tuple(arr.shape)} float32, in test-set order")


def require_onnx_backend() -> None:
    """Raise :class:`dcpi.export.MissingDependency` (one line, the pip command) unless both
    ``onnx`` (the export) and ``onnxruntime`` (the run) are installed: ``predict --backend onnx``
    calls it before anything is built."""
    from dcpi.export import require

    require("onnxruntime")
    require("onnx")


def predict_onnx(model, datamodule: MediaDataModule, writer: DepthWriter, onnx_path: str | Path | None = None,
                 providers: Sequence[str] = ("CPUExecutionProvider",)) -> int:
    """``predict --backend onnx``: export ``model.depth_net`` (a :class:`dcpi.module.DCPIDepth`'s,
    weights already loaded) to ONNX at the DataModule's input size with a dynamic batch, run it
    with ONNX Runtime on every batch of ``datamodule`` and hand the depth
    (``disp_to_depth(disparity, model.min_depth, model.max_depth)``, as ``DCPIDepth.forward``) to
    ``writer`` exactly as Lightning's predict loop would. ``onnx_path``: keep the exported model
    there (default: a temporary file). Returns the number of frames written."""
    require_onnx_backend()
    import onnxruntime as ort

    from dcpi.export import export_onnx
    from dcpi.geometry import disp_to_depth

    datamodule.setup("predict")
    ctx = SimpleNamespace(datamodule=datamodule, fast_dev_run=False)  # what the writer reads of a Trainer
    with tempfile.TemporaryDirectory() as tmp:
        path = export_onnx(model.depth_net, onnx_path or Path(tmp) / "depth.onnx", datamodule.height,
                           datamodule.width, dynamic_batch=True)
        sess = ort.InferenceSession(str(path), providers=list(providers))
        for i, batch in enumerate(datamodule.predict_dataloader()):
            disp = torch.from_numpy(sess.run(None, {"image": batch["image"].numpy()})[0])
            depth = disp_to_depth(disp, model.min_depth, model.max_depth)[1]
            writer.write_on_batch_end(ctx, model, depth, None, batch, i)
        writer.on_predict_end(ctx, model)
    return writer.count
