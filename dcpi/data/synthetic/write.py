"""Writing the synthetic set to disk (the on-disk format is in the package docstring)."""
from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

from .constants import (
    CAMERA_HEIGHT,
    DEFAULT_EXT,
    DEFAULT_FRAMES,
    DEFAULT_HEIGHT,
    DEFAULT_SCENES,
    DEFAULT_SEED,
    DEFAULT_TEST_SCENES,
    DEFAULT_VAL_SCENES,
    DEFAULT_WIDTH,
    DEFAULT_WORKERS,
    DYNAMIC_THRESHOLD_PX,
    FPS,
    GENERATOR_VERSION,
    INCOMPLETE_MARKER,
    JPEG_QUALITY,
    PNG_COMPRESSION,
    SKY_DEPTH,
    PathLike,
)
from .render import render_frame
from .scene import make_scene


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------
def _imwrite(path: Path, img: np.ndarray, ext: str) -> None:
    if ext == "jpg":
        params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
    else:
        params = [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION]
    if not cv2.imwrite(str(path), img, params):
        raise OSError(f"cannot write {path}")


def _to_u8(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8), cv2.COLOR_RGB2BGR)


def _mask(m: np.ndarray) -> np.ndarray:
    return m.astype(np.uint8) * 255


def _savetxt(path: Path, a: np.ndarray) -> None:
    np.savetxt(path, a)


def _write_scene(job: tuple) -> list[dict]:
    """Render one scene and write it; returns per-frame summaries. Runs in worker processes."""
    out, seed, split, index, frames, height, width, ext, test_offset, contrast, queue = job
    out = Path(out)
    scene = make_scene(seed, split, index, frames, texture_contrast=contrast)
    K = scene.K(height, width)
    summaries = []
    if split != "test":
        root = out / "training" / scene.name
        for sub in ("depth", "flow", "pose", "moving", "dynamic", "sky", "textureless", "instance"):
            (root / sub).mkdir(parents=True, exist_ok=True)
        _savetxt(root / "cam.txt", K)
    for i in range(frames):
        fr = render_frame(scene, i, height, width)
        img = _to_u8(fr["image"])
        if split != "test":
            _imwrite(root / f"{i:06d}.{ext}", img, ext)
            np.save(root / "depth" / f"{i:06d}.npy", fr["depth"])
            if i < frames - 1:
                np.save(root / "flow" / f"{i:06d}.npy", fr["flow"])
                _savetxt(root / "pose" / f"{i:06d}.txt", fr["T"])
            for k in ("moving", "dynamic", "sky", "textureless"):
                _imwrite(root / k / f"{i:06d}.png", _mask(fr[k]), "png")
            _imwrite(root / "instance" / f"{i:06d}.png", fr["instance"], "png")
        else:
            j = test_offset + i
            t = out / "testing"
            _imwrite(t / "color" / f"{j:06d}.{ext}", img, ext)
            np.save(t / "depth" / f"{j:06d}.npy", fr["depth"])
            _imwrite(t / "mask" / f"{j:06d}.png", _mask(fr["moving"]), "png")
            _imwrite(t / "sky" / f"{j:06d}.png", _mask(fr["sky"]), "png")
            _savetxt(t / "cam" / f"{j:06d}.txt", K)
        summaries.append({"moving": float(fr["moving"].mean()), "dynamic": float(fr["dynamic"].mean()),
                          "textureless": float(fr["textureless"].mean()), "sky": float(fr["sky"].mean())})
        if queue is not None:
            queue.put(1)
    return summaries


#: what a set is generated for (``meta.json``'s ``purpose``): training and testing depth (the
#: default), or supervised flow pretraining (``dcpi.flow``), which must not share scenes with the
#: depth set its prior serves
PURPOSES = ("depth", "flow")


def _params(scenes, frames, height, width, seed, ext, test_scenes, val_scenes, texture_contrast=1.0,
            purpose="depth") -> dict:
    p = {"generator": "dcpi.data.synthetic", "version": GENERATOR_VERSION, "seed": int(seed),
         "scenes": int(scenes), "val_scenes": int(val_scenes), "test_scenes": int(test_scenes),
         "frames": int(frames), "height": int(height), "width": int(width), "ext": ext}
    if texture_contrast != 1.0:  # sets of the default contrast keep their meta.json as before
        p["texture_contrast"] = float(texture_contrast)
    if purpose != "depth":  # so do depth sets (the default purpose)
        p["purpose"] = purpose
    return p


def is_generated(out: PathLike, scenes: int = DEFAULT_SCENES, frames: int = DEFAULT_FRAMES,
                 height: int = DEFAULT_HEIGHT, width: int = DEFAULT_WIDTH, seed: int = DEFAULT_SEED,
                 ext: str = DEFAULT_EXT, test_scenes: int = DEFAULT_TEST_SCENES,
                 val_scenes: int = DEFAULT_VAL_SCENES, texture_contrast: float = 1.0, purpose: str = "depth") -> bool:
    """Whether ``out/meta.json`` records a complete set generated with these parameters."""
    try:
        meta = json.loads((Path(out) / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    want = _params(scenes, frames, height, width, seed, ext, test_scenes, val_scenes)
    return isinstance(meta, dict) and not meta_mismatches(meta, **want, texture_contrast=texture_contrast,
                                                          purpose=purpose)


#: what a ``meta.json`` that lacks a field records for it (sets made before the field existed)
META_DEFAULTS = {"texture_contrast": 1.0, "purpose": "depth"}


def meta_mismatches(meta: dict, **wanted) -> dict[str, tuple[object, object]]:
    """``{field: (recorded, wanted)}`` for every field of ``wanted`` that the ``meta.json`` dict
    ``meta`` records otherwise. A field it lacks counts as :data:`META_DEFAULTS`' value, else as
    None (so it differs from any wanted value). Shared by :func:`is_generated` (every parameter) and
    ``SyntheticDataModule`` (the parameters its config gives)."""
    have = {k: meta.get(k, META_DEFAULTS.get(k)) for k in wanted}
    return {k: (have[k], v) for k, v in wanted.items() if have[k] != v}


def generate(out: PathLike, scenes: int = DEFAULT_SCENES, frames: int = DEFAULT_FRAMES,
             height: int = DEFAULT_HEIGHT, width: int = DEFAULT_WIDTH, seed: int = DEFAULT_SEED,
             ext: str = DEFAULT_EXT, test_scenes: int = DEFAULT_TEST_SCENES,
             val_scenes: int = DEFAULT_VAL_SCENES, progress: bool = True,
             workers: int = DEFAULT_WORKERS, texture_contrast: float = 1.0, purpose: str = "depth") -> Path:
    """Generate the dataset under ``out`` (see the module docstring for the format); returns
    ``Path(out)``.

    ``scenes`` is the number of *training* scenes; ``val_scenes`` more go to ``val.txt`` and
    ``test_scenes`` more to ``testing/``.  A previous output of this generator in ``out``
    (recognised by its ``meta.json``) is replaced; ``meta.json`` is written last.  ``workers``
    > 1 renders scenes in that many processes (the files are identical either way).
    ``texture_contrast`` multiplies the amplitude of every textured surface (road, walls,
    vehicles; uniform surfaces stay uniform): the same scenes, motion and GT, with more
    photometric signal (docs/results.md, section 3). ``purpose`` ("depth" or "flow", see
    :data:`PURPOSES`) is recorded in ``meta.json`` (a depth set's ``meta.json`` omits it); it
    changes no file but that one: a flow set's scenes differ from a depth set's by their ``seed``.
    """
    if purpose not in PURPOSES:
        raise ValueError(f"generate: purpose must be one of {PURPOSES}, got {purpose!r}")
    if not texture_contrast > 0:
        raise ValueError(f"generate: texture_contrast must be > 0, got {texture_contrast}")
    ext = ext.lower().lstrip(".")
    if ext not in ("jpg", "png"):
        raise ValueError(f"generate: ext must be 'jpg' or 'png', got {ext!r}")
    if frames < 2 or height < 8 or width < 8 or scenes < 0 or val_scenes < 0 or test_scenes < 0:
        raise ValueError(f"generate: bad sizes scenes={scenes} val={val_scenes} test={test_scenes} "
                         f"frames={frames} size={height}x{width} (need frames >= 2, sizes >= 8)")
    out = Path(out)
    meta_path, marker = out / "meta.json", out / INCOMPLETE_MARKER
    ours = marker.exists()
    if meta_path.exists():
        try:
            ours = ours or json.loads(meta_path.read_text()).get("generator") == "dcpi.data.synthetic"
        except (OSError, ValueError, AttributeError):
            pass
    if ours:  # a previous (possibly interrupted) output of this generator: replace it
        meta_path.unlink(missing_ok=True)
        for p in ("training", "testing"):
            shutil.rmtree(out / p, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text("generation in progress or interrupted; meta.json is written last\n")
    if test_scenes:
        for sub in ("color", "depth", "mask", "sky", "cam"):
            (out / "testing" / sub).mkdir(parents=True, exist_ok=True)
    jobs = []
    for split, count in (("train", scenes), ("val", val_scenes), ("test", test_scenes)):
        for k in range(count):
            off = k * frames if split == "test" else 0
            jobs.append([str(out), int(seed), split, k, int(frames), int(height), int(width), ext, off,
                         float(texture_contrast), None])
    names = {s: [f"{s}_{k:03d}" for k in range(n)] for s, n in (("train", scenes), ("val", val_scenes),
                                                                ("test", test_scenes))}
    total = len(jobs) * frames
    bar = None
    if progress:
        bar = progress_counter(total)
    summaries: list = []
    if workers > 1 and len(jobs) > 1:
        import multiprocessing as mp
        import queue as queue_mod

        ctx = mp.get_context("spawn")
        with ctx.Manager() as man:
            q = man.Queue()
            for j in jobs:
                j[-1] = q
            with ctx.Pool(min(workers, len(jobs))) as pool:
                res = pool.map_async(_write_scene, [tuple(j) for j in jobs], chunksize=1)
                while not res.ready():  # a failing worker ends the wait (res.get() re-raises)
                    try:
                        q.get(timeout=0.2)
                        if bar is not None:
                            bar.update(1)
                    except queue_mod.Empty:
                        pass
                summaries = res.get()
                if bar is not None:
                    bar.update(total - bar.n)
    else:
        for j in jobs:
            summaries.append(_write_scene(tuple(j[:-1]) + (None,)) if bar is None else _write_scene_bar(j, bar))
    if bar is not None:
        bar.close()
    (out / "train.txt").write_text("".join(n + "\n" for n in names["train"]))
    (out / "val.txt").write_text("".join(n + "\n" for n in names["val"]))
    meta = _params(scenes, frames, height, width, seed, ext, test_scenes, val_scenes, texture_contrast, purpose)
    stats = {}
    for j, s in zip(jobs, summaries, strict=True):
        name = f"{j[2]}_{j[3]:03d}"
        scene = make_scene(seed, j[2], j[3], frames)
        stats[name] = dict(scene.info, K=scene.K(height, width).round(6).tolist(),
                           moving_frames=sum(x["moving"] > 0 for x in s),
                           max_textureless=round(max(x["textureless"] for x in s), 4),
                           mean_dynamic=round(float(np.mean([x["dynamic"] for x in s])), 4))
    meta.update({
        "train": names["train"], "val": names["val"], "test": names["test"],
        "test_frames": [f"{n} {i}" for n in names["test"] for i in range(frames)],  # testing/ order
        "jpeg_quality": JPEG_QUALITY, "sky_depth": SKY_DEPTH, "camera_height": CAMERA_HEIGHT, "fps": FPS,
        "dynamic_threshold_px": DYNAMIC_THRESHOLD_PX,
        "flow": "float32 (2,H,W), frame i -> i+1, channel 0 = u (column), p_{i+1} = p_i + F",
        "pose": "4x4 T, X_{i+1} = R X_i + t (camera-i to camera-(i+1) coordinates)",
        "depth": "float32 (H,W) z-depth in metres; sky = sky_depth",
        "masks": {"moving": "on a moving vehicle", "dynamic": "moving and |F_gt - F_rigid| > 0.5 px",
                  "sky": "sky", "textureless": "on a uniform-colour surface",
                  "instance": "uint16 object id, 0 sky, 1 ground", "testing/mask": "moving"},
        "scene_stats": stats,
    })
    tmp = out / "meta.json.tmp"
    tmp.write_text(json.dumps(meta, indent=1) + "\n")
    os.replace(tmp, meta_path)
    marker.unlink()
    return out


class LineCounter:
    """Progress for a log file: one line per tenth of the work (``synthetic: 304/1520 frames
    (20%)``) instead of a bar's hundreds of ``\\r`` updates on one line. It has the part of
    tqdm's interface the generator uses (``update``, ``n``, ``close``)."""

    def __init__(self, total: int, stream=None, desc: str = "synthetic", parts: int = 10) -> None:
        self.total, self.n, self.desc, self.parts = int(total), 0, desc, parts
        self._stream, self._shown = stream, 0

    def update(self, k: int = 1) -> None:
        self.n = min(self.total, self.n + int(k))
        part = self.n * self.parts // max(self.total, 1)
        if part > self._shown:
            self._shown = part
            stream = self._stream or sys.stderr
            print(f"{self.desc}: {self.n}/{self.total} frames ({100 * self.n // max(self.total, 1)}%)",
                  file=stream, flush=True)

    def close(self) -> None:
        pass


def progress_counter(total: int, stream=None):
    """tqdm's bar on a terminal, :class:`LineCounter` lines when the output is redirected."""
    stream = stream or sys.stderr
    isatty = getattr(stream, "isatty", None)
    if isatty is not None and isatty():
        from tqdm import tqdm

        return tqdm(total=total, desc="synthetic", unit="frame", leave=False, file=stream)
    return LineCounter(total, stream)


def _write_scene_bar(job: list, bar) -> list[dict]:
    class _Q:
        def put(self, _):
            bar.update(1)

    return _write_scene(tuple(job[:-1]) + (_Q(),))


def ensure_generated(out: PathLike, **kwargs) -> Path:
    """:func:`generate` unless ``out`` already holds a complete set with the same parameters."""
    keys = ("scenes", "frames", "height", "width", "seed", "ext", "test_scenes", "val_scenes", "texture_contrast",
            "purpose")
    if is_generated(out, **{k: kwargs[k] for k in keys if k in kwargs}):
        return Path(out)
    return generate(out, **kwargs)
