"""Prediction on user media: an image, a folder of images, or a video file.

``plan_outputs`` checks everything before a model is built: the input exists and is readable
as a path, the output folder can really be written (a probe file is written and deleted), no
output would replace an input, and no file already in the output folder would be replaced
(unless ``overwrite``). Hidden files of an input folder (``.name``, macOS ``._name`` resource
files) are skipped, and counted.

``MediaDataModule`` reads the input (OpenCV; photos with their EXIF orientation applied, as
photo viewers show them), resizes every frame to the network's input size (antialiased) and
batches them; ``DepthWriter`` resizes each predicted depth back to the frame's own size and
writes ``<name>.npy`` (float32 depth) and ``<name>.png`` (magma-colourised inverse depth), plus
an mp4 of the colourised depth for a video input. The written size is the input's, except that
its longer side is capped at ``max_output_side`` (default 4096 px, aspect ratio kept): an
8000x6000 photo gets a 4096x3072 depth map (48 MB of float32) instead of 192 MB interpolated
from the network's few pixels. Each input size is stated once (input -> network -> depth), with
a warning naming the file when the network input changes its aspect ratio by more than 5 %.
A video's decoded frames are counted against its header's frame count; a shortfall (a
truncated file) is a warning naming it.

``predict_onnx`` runs the same reader and writer with the DepthNet exported to ONNX and run by
ONNX Runtime instead of Lightning's eager predict loop (``predict --backend onnx``; the optional
``onnx`` and ``onnxruntime`` packages, ``pip install -e ".[export]"``).
"""
from __future__ import annotations

import logging
import re
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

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

#: the default cap on the longer side of a written depth map (``predict --max_output_side``)
MAX_OUTPUT_SIDE = 4096
#: relative change of the aspect ratio (W/H) from an input to the network input above which
#: predict warns that the image is distorted
ASPECT_TOLERANCE = 0.05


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


def output_size(h: int, w: int, max_side: int = MAX_OUTPUT_SIDE) -> tuple[int, int]:
    """The (H, W) a depth map is written at for an input of ``h`` x ``w``: the input's own size,
    scaled down with its aspect ratio kept so that the longer side is at most ``max_side``
    (0: no cap). The network sees far fewer pixels than a large photo has; more output pixels
    would only be interpolated."""
    if max_side and max(h, w) > max_side:
        s = max_side / max(h, w)
        return max(1, round(h * s)), max(1, round(w * s))
    return h, w


def _report_resize(name: str, h: int, w: int, height: int, width: int, out_hw: tuple[int, int],
                   max_side: int, once: str = "") -> None:
    """State how an input is resized (input -> network -> written depth) and warn, naming the
    input, when it is smaller than the network input or when its aspect ratio changes by more
    than :data:`ASPECT_TOLERANCE`; ``once`` ends the aspect warning (a folder reports each input
    size once)."""
    oh, ow = out_hw
    capped = f" (longer side capped at --max_output_side {max_side})" if (oh, ow) != (h, w) else ""
    print(f"{name}: {h}x{w} (HxW) -> network input {height}x{width} -> depth {oh}x{ow}{capped}")
    _warn_if_small(name, h, w, height, width)
    src, net = w / h, width / height
    change = net / src - 1.0
    if abs(change) > ASPECT_TOLERANCE:
        log.warning("%s: its aspect ratio %.2f (W/H, %dx%d) is changed by %+.0f%% to the network input's %.2f "
                    "(%dx%d): the image is distorted and the depth computed from the distorted image (then resized "
                    "back to %dx%d); crop the input to about %.2f (W/H) to avoid it%s", name, src, h, w,
                    100 * change, net, height, width, oh, ow, net, once)


class ImageFilesDataset(Dataset):
    """Images read with OpenCV (EXIF orientation applied) and resized to the network input;
    ``names`` are the output names (default: the file stems). Depth is written at
    :func:`output_size` of each image (``max_output_side``); each input size is reported once."""

    def __init__(self, files: list[Path], height: int, width: int, names: list[str] | None = None,
                 max_output_side: int = MAX_OUTPUT_SIDE) -> None:
        self.files, self.height, self.width = files, height, width
        self.names = list(names) if names is not None else [f.stem for f in files]
        self.max_output_side = max_output_side
        self._reported: set[tuple[int, int]] = set()

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> dict[str, Any]:
        path = self.files[i]
        from dcpi.data.io import DatasetError, read_image

        try:  # the datasets' reader: a truncated JPEG is an error, not a half-grey picture
            bgr = read_image(path, bgr=True, exif_orientation=True)  # as a photo viewer shows it
        except DatasetError as e:
            raise MediaError(f"cannot read image {path}: {e}") from e
        h, w = bgr.shape[:2]
        out_hw = output_size(h, w, self.max_output_side)
        if (h, w) not in self._reported:
            self._reported.add((h, w))
            once = " (one warning per input size)" if len(self.files) > 1 else ""
            _report_resize(str(path), h, w, self.height, self.width, out_hw, self.max_output_side, once)
        return {"image": _to_tensor(bgr, self.height, self.width), "name": self.names[i],
                "orig_size": torch.tensor((h, w)), "out_size": torch.tensor(out_hw), "index": i}


class VideoDataset(IterableDataset):
    """The frames of a video, in order. ``expected``: the frame count of its header
    (``CAP_PROP_FRAME_COUNT``; None when the container gives none); ``decoded``: the frames read
    so far. Reading fewer frames than the header announces (a truncated file) is a warning
    naming the file."""

    def __init__(self, path: Path, height: int, width: int, max_output_side: int = MAX_OUTPUT_SIDE) -> None:
        self.path, self.height, self.width = path, height, width
        self.max_output_side = max_output_side
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise MediaError(f"cannot open video {path}")
        self.fps = cap.get(cv2.CAP_PROP_FPS) or 10.0
        count = cap.get(cv2.CAP_PROP_FRAME_COUNT)
        self.expected: int | None = int(count) if count and count > 0 else None
        self.decoded = 0
        cap.release()

    def __iter__(self) -> Iterator[dict[str, Any]]:
        cap = cv2.VideoCapture(str(self.path))
        i = 0
        self.decoded = 0
        try:
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                h, w = bgr.shape[:2]
                out_hw = output_size(h, w, self.max_output_side)
                if i == 0:
                    _report_resize(f"video {self.path}", h, w, self.height, self.width, out_hw, self.max_output_side)
                i += 1
                self.decoded = i
                yield {"image": _to_tensor(bgr, self.height, self.width), "name": f"{self.path.stem}_{i - 1:06d}",
                       "orig_size": torch.tensor((h, w)), "out_size": torch.tensor(out_hw), "index": i - 1}
        finally:
            cap.release()
        if i == 0:
            raise MediaError(f"video {self.path} has no readable frame")
        if self.expected is not None and i < self.expected:
            log.warning("video %s: decoded %d of the %d frames its header announces (CAP_PROP_FRAME_COUNT): the "
                        "file is truncated or damaged; depth was written for the first %d frames only",
                        self.path, i, self.expected, i)

    def frames_summary(self) -> str:
        """``"7 of 20 frames of clip.avi decoded"`` (or ``"20 frames ..."`` without a header count)."""
        of = f"{self.decoded} of {self.expected}" if self.expected is not None else f"{self.decoded}"
        return f"{of} frames of {self.path} decoded"


def _is_hidden(f: Path) -> bool:
    """A hidden file: its name starts with '.' (also macOS AppleDouble ``._name`` resource files,
    which carry an image's extension but hold no image)."""
    return f.name.startswith(".")


def folder_images(folder: Path) -> tuple[list[Path], list[Path]]:
    """The image files of ``folder`` (by extension), sorted by name, without the hidden ones;
    and the hidden image-named files that were skipped."""
    found = [f for f in Path(folder).iterdir() if f.is_file() and f.suffix.lower() in IMAGE_EXTS]
    return sorted(f for f in found if not _is_hidden(f)), sorted(f for f in found if _is_hidden(f))


def resolve_input(input: str | Path) -> tuple[str, list[Path]]:
    """Check a prediction input without reading any pixel: ``("video", [file])`` or
    ``("images", sorted image files)`` (of a folder: without its hidden files, see
    :func:`folder_images`). Raises :class:`MediaError` naming the path."""
    p = Path(input)
    if not p.exists():
        raise MediaError(f"prediction input {p} does not exist")
    if p.is_dir():
        files, hidden = folder_images(p)
        if not files:
            skipped = f"; {len(hidden)} hidden file(s) skipped, e.g. {hidden[0].name}" if hidden else ""
            raise MediaError(f"folder {p} holds no image ({', '.join(sorted(IMAGE_EXTS))}){skipped}")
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


def check_writable(folder: str | Path) -> None:
    """Raise :class:`MediaError` naming ``folder`` unless predict can write into it: the folder
    (and its missing parents) is created and a temporary file written and deleted in it, then
    the folders this made are removed again. A real write, since permissions alone do not tell
    (root, read-only mounts, a parent that is a file, a name too long)."""
    folder = Path(folder)
    made: list[Path] = []
    try:
        q = folder
        while not q.exists() and q != q.parent:
            made.append(q)
            q = q.parent
        if not q.is_dir():
            raise MediaError(f"cannot write into the output folder {folder}: {q} is a file, not a folder")
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".dcpi-write-probe-"):
            pass
    except OSError as e:
        raise MediaError(f"cannot write into the output folder {folder}: {e.strerror or e}") from None
    finally:
        for d in made:  # the deepest first; only the (empty) folders made here
            try:
                d.rmdir()
            except OSError:
                break


def _existing_outputs(out: Path, kind: str, files: list[Path], names: list[str], save_npy: bool,
                      save_png: bool, video: bool) -> list[Path]:
    """The files already in ``out`` that predict would write (a video's frames: every
    ``<stem>_NNNNNN.npy|png`` there, whatever the frame count)."""
    if not out.is_dir():
        return []
    exts = [ext for ext, on in ((".npy", save_npy), (".png", save_png)) if on]
    if kind == "video":
        stem = files[0].stem
        frame = re.compile(re.escape(stem) + r"_\d{6}\.\w+", re.I)
        found = [f for f in out.iterdir() if f.is_file() and frame.fullmatch(f.name) and f.suffix.lower() in exts]
        mp4 = out / f"{stem}_depth.mp4"
        return sorted(found) + ([mp4] if video and mp4.exists() else [])
    return [out / f"{n}{ext}" for n in names for ext in exts if (out / f"{n}{ext}").exists()]


def plan_outputs(input: str | Path, output_dir: str | Path, save_npy: bool = True, save_png: bool = True,
                 video: bool = True, overwrite: bool = False) -> tuple[str, list[Path], list[str]]:
    """Validate the input and the output folder before any model is loaded.

    Returns ``(kind, files, names)``. Raises :class:`MediaError` when the output is a file,
    when any output would replace an input file (even with ``overwrite``), when the output
    folder cannot be written (:func:`check_writable`), or, unless ``overwrite``, when a file
    predict would write is already there (all of them are listed). Prints how many hidden files
    of an input folder are skipped."""
    kind, files = resolve_input(input)
    out = Path(output_dir)
    try:
        is_file = out.exists() and not out.is_dir()
    except OSError as e:  # e.g. a name too long
        raise MediaError(f"cannot write into the output folder {out}: {e.strerror or e}") from None
    if is_file:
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
    check_writable(out)
    if not overwrite:
        existing = _existing_outputs(out, kind, files, names, save_npy, save_png, video)
        if existing:
            shown = ", ".join(f.name for f in existing[:10]) + (f" and {len(existing) - 10} more"
                                                                 if len(existing) > 10 else "")
            raise MediaError(f"--output {out} already holds {len(existing)} file(s) that predict would replace: "
                             f"{shown}; give --overwrite to replace them, or choose another --output folder")
    if kind == "images" and Path(input).is_dir():
        hidden = folder_images(Path(input))[1]
        if hidden:
            shown = ", ".join(f.name for f in hidden[:5]) + (" ..." if len(hidden) > 5 else "")
            print(f"{input}: skipped {len(hidden)} hidden file(s) (names starting with '.', such as macOS '._' "
                  f"resource files): {shown}")
    return kind, files, names


class MediaDataModule(L.LightningDataModule):
    """Predict-only DataModule for an image, a folder of images or a video.

    Args:
        input: path of an image, a folder (its images, sorted by name, hidden files skipped) or a
            video file.
        height, width: the network's input size (multiples of 32).
        batch_size, num_workers: loader settings (a video is read sequentially).
        max_output_side: cap on the longer side of the written depth maps (:func:`output_size`;
            0: the input's own size).
    """

    def __init__(self, input: str, height: int = 192, width: int = 640, batch_size: int = 8, num_workers: int = 0,
                 max_output_side: int = MAX_OUTPUT_SIDE) -> None:
        super().__init__()
        self.input = Path(input)
        self.height, self.width = height, width
        self.batch_size, self.num_workers = batch_size, num_workers
        self.max_output_side = max_output_side
        self.is_video = False
        self.fps = 10.0

    def setup(self, stage: str | None = None) -> None:
        kind, files = resolve_input(self.input)
        if kind == "video":
            self.dataset = VideoDataset(files[0], self.height, self.width, self.max_output_side)
            self.is_video, self.fps = True, self.dataset.fps
        else:
            self.dataset = ImageFilesDataset(files, self.height, self.width, names=output_names(files),
                                             max_output_side=self.max_output_side)

    def predict_dataloader(self) -> DataLoader:
        workers = 0 if self.is_video else self.num_workers
        return DataLoader(self.dataset, batch_size=self.batch_size, num_workers=workers, shuffle=False)


def colorize_depth(depth: np.ndarray) -> np.ndarray:
    """Magma-colourised inverse depth (BGR uint8), normalised to its 95th percentile."""
    disp = 1.0 / np.maximum(depth, 1e-6)
    lo, hi = float(disp.min()), float(np.percentile(disp, 95))
    return colorize(disp, None, lo, hi)  # the package's one colour map


class DepthWriter(BasePredictionWriter):
    """Writes each predicted depth, at the batch's ``out_size`` (:func:`output_size`; the input
    frame's own size ``orig_size`` when absent), as .npy and a magma PNG.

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
            h, w = (int(v) for v in batch.get("out_size", batch["orig_size"])[b])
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
