"""Where GT flow pairs are on disk: the synthetic set, KITTI Flow 2015, MPI-Sintel, FlyingChairs.

Each lister returns :class:`FlowPair` records (files only; :mod:`dcpi.flow.data` reads them). In
every pair ``img_t`` is the first frame and ``img_s`` the second, and the flow file holds
``F_{t->s}`` (``p_s = p_t + F(p_t)``):

* **synthetic** (``dcpi.data.synthetic``): ``training/<scene>/%06d.<ext>`` frames i and i+1,
  ``flow/%06d.npy`` of frame i (every pixel valid), ``dynamic/%06d.png`` (moving and off the rigid
  flow by > 0.5 px), ``sky/%06d.png`` (left out unless ``include_sky``: the sky's colour depends on
  the ray direction only, so it does not move with its 150 m GT flow);
* **KITTI Flow 2015**: ``training/image_2/%06d_10.png`` -> ``%06d_11.png``, ``flow_occ`` (or
  ``flow_noc``) ``/%06d_10.png``, ``obj_map/%06d_10.png`` when present as the dynamic region
  (KITTI's foreground);
* **MPI-Sintel**: ``training/<pass>/<scene>/frame_%04d.png`` k -> k+1, ``training/flow/<scene>/frame_%04d.flo``;
* **FlyingChairs**: ``data/%05d_img1.ppm`` -> ``%05d_img2.ppm``, ``%05d_flow.flo``, the split file
  ``FlyingChairs_train_val.txt`` (one line per pair: 1 = train, 2 = validation).

:func:`check_disjoint` refuses a synthetic flow set that shares scenes with the depth set it is
evaluated against.
"""
from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from dcpi.data.io import DatasetError, check_dir, list_dir, listing

__all__ = ["FlowPair", "synthetic_pairs", "kitti_pairs", "sintel_pairs", "chairs_pairs", "read_meta",
           "scene_keys", "check_flow_purpose", "check_disjoint"]


@dataclass(frozen=True)
class FlowPair:
    """The files of one training pair (``invalid``: a mask of pixels to leave out)."""

    name: str
    img_t: Path
    img_s: Path
    flow: Path
    dynamic: Path | None = None
    invalid: Path | None = None


def _need(path: Path, what: str) -> Path:
    if not path.is_file():
        raise DatasetError(f"missing {what} {path}", path)
    return path


# ------------------------------------------------------------------------------------ synthetic
def synthetic_pairs(root: Path, scenes: Sequence[str], include_sky: bool = False) -> list[FlowPair]:
    """Every pair (i, i+1) of the synthetic set's ``training/<scene>`` folders named in ``scenes``."""
    root = Path(root)
    pairs = []
    for scene in scenes:
        d = check_dir(root / "training" / scene, f"synthetic scene {scene}")
        frames = sorted(n for n in list_dir(d) if re.fullmatch(r"\d{6}\.(jpg|png)", n))
        if not frames:
            raise DatasetError(f"no frames in {d}", d)
        by_stem = {n[:6]: n for n in frames}
        flows = sorted(n for n in list_dir(check_dir(d / "flow", "flow GT folder")) if n.endswith(".npy"))
        for f in flows:
            stem = f[:-4]
            nxt = f"{int(stem) + 1:06d}"
            if stem not in by_stem or nxt not in by_stem:
                raise DatasetError(f"flow file {d / 'flow' / f} has no frame pair {stem}, {nxt} in {d}", d / "flow" / f)
            pairs.append(FlowPair(f"{scene}/{stem}", d / by_stem[stem], d / by_stem[nxt], d / "flow" / f,
                                  _need(d / "dynamic" / f"{stem}.png", "dynamic mask"),
                                  None if include_sky else _need(d / "sky" / f"{stem}.png", "sky mask")))
    return pairs


def read_meta(root: Path) -> tuple[dict, Path]:
    """A synthetic set's ``meta.json`` (a DatasetError naming it when it is missing or not ours)."""
    p = Path(root) / "meta.json"
    try:
        meta = json.loads(p.read_text())
    except FileNotFoundError:
        raise DatasetError(f"no synthetic set at {root}: {p} is missing", p) from None
    except (OSError, ValueError) as e:
        raise DatasetError(f"cannot read {p}: {e}", p) from None
    if not isinstance(meta, dict) or meta.get("generator") != "dcpi.data.synthetic":
        raise DatasetError(f"{p} was not written by dcpi.data.synthetic", p)
    return meta, p


def scene_keys(meta: dict) -> dict[tuple, str]:
    """``{scene identity: name}`` for every scene of a set: ``("seed", seed, split, index)`` (a scene
    is drawn from ``SeedSequence([seed, split, index])``) and ``("camera", fx/W, fy/H)`` (its first
    two random draws, which two different scenes share with negligible probability)."""
    keys: dict[tuple, str] = {}
    h, w = meta.get("height"), meta.get("width")
    for split in ("train", "val", "test"):
        for name in meta.get(split) or []:
            index = int(str(name).rsplit("_", 1)[-1])
            keys[("seed", meta.get("seed"), split, index)] = name
            K = ((meta.get("scene_stats") or {}).get(name) or {}).get("K")
            if K and h and w:
                keys[("camera", round(K[0][0] / w, 5), round(K[1][1] / h, 5))] = name
    return keys


def check_flow_purpose(meta: dict, path: Path, depth_meta: Path | None = None) -> None:
    """Refuse a set whose ``meta.json`` (``path``) does not record ``purpose`` "flow"."""
    if meta.get("purpose", "depth") != "flow":
        also = f" [depth set: {depth_meta}]" if depth_meta is not None else ""
        raise DatasetError(f"{path}: this set was generated for {meta.get('purpose', 'depth')}, not for flow training; "
                           "generate a flow set with its own seed (generate(..., purpose='flow'), or "
                           f"python -m dcpi.data.synthetic --purpose flow --seed S){also}", path)


def check_disjoint(flow_root: Path, depth_root: Path) -> None:
    """Refuse (a DatasetError naming both ``meta.json`` files) a flow set that was not generated for
    flow (``purpose`` "flow"), or whose seed or scenes are the depth set's."""
    fmeta, fpath = read_meta(flow_root)
    dmeta, dpath = read_meta(depth_root)
    check_flow_purpose(fmeta, fpath, dpath)
    if fmeta.get("seed") == dmeta.get("seed"):
        raise DatasetError(f"the flow set {fpath} and the depth set {dpath} were both generated with seed "
                           f"{fmeta.get('seed')}: their scenes of the same split and index are the same scenes; "
                           "generate the flow set with another seed", fpath)
    fk, dk = scene_keys(fmeta), scene_keys(dmeta)
    shared = sorted(f"{fk[k]} = {dk[k]}" for k in set(fk) & set(dk))
    if shared:
        raise DatasetError(listing(f"the flow set {fpath} shares {len(shared)} scene(s) with the depth set {dpath}",
                                   shared), fpath)


# -------------------------------------------------------------------------------------- KITTI
def kitti_pairs(root: Path, ids: Sequence[int] | None = None, flow: str = "occ") -> list[FlowPair]:
    """KITTI Flow 2015's training pairs (``ids``: which, None: all); ``flow`` "occ" or "noc"."""
    if flow not in ("occ", "noc"):
        raise ValueError(f"KITTI flow must be 'occ' or 'noc', got {flow!r}")
    t = check_dir(Path(root) / "training", "KITTI Flow 2015 training folder")
    fdir = check_dir(t / f"flow_{flow}", "KITTI flow GT folder")
    found = sorted(int(n[:6]) for n in list_dir(fdir) if re.fullmatch(r"\d{6}_10\.png", n))
    if ids is None:
        ids = found
    missing = [i for i in ids if i not in set(found)]
    if missing:
        raise DatasetError(f"{fdir} lacks the flow of pair(s) {missing[:10]}", fdir)
    obj = t / "obj_map"
    return [FlowPair(f"{i:06d}", _need(t / "image_2" / f"{i:06d}_10.png", "KITTI image"),
                     _need(t / "image_2" / f"{i:06d}_11.png", "KITTI image"), fdir / f"{i:06d}_10.png",
                     _need(obj / f"{i:06d}_10.png", "KITTI object map") if obj.is_dir() else None)
            for i in ids]


# ------------------------------------------------------------------------------------- Sintel
def sintel_scenes(root: Path, pass_name: str = "clean") -> list[str]:
    return sorted(list_dir(check_dir(Path(root) / "training" / pass_name, f"Sintel {pass_name} pass folder")))


def sintel_pairs(root: Path, scenes: Sequence[str], pass_name: str = "clean") -> list[FlowPair]:
    """MPI-Sintel's training pairs of ``scenes`` in the ``pass_name`` ("clean" / "final") pass."""
    if pass_name not in ("clean", "final"):
        raise ValueError(f"Sintel pass must be 'clean' or 'final', got {pass_name!r}")
    t = Path(root) / "training"
    pairs = []
    for scene in scenes:
        idir = check_dir(t / pass_name / scene, f"Sintel scene {scene}")
        fdir = check_dir(t / "flow" / scene, f"Sintel flow of {scene}")
        for f in sorted(n for n in list_dir(fdir) if re.fullmatch(r"frame_\d{4}\.flo", n)):
            k = int(f[6:10])
            pairs.append(FlowPair(f"{scene}/{k:04d}", _need(idir / f"frame_{k:04d}.png", "Sintel frame"),
                                  _need(idir / f"frame_{k + 1:04d}.png", "Sintel frame"), fdir / f))
    return pairs


# -------------------------------------------------------------------------------- FlyingChairs
def chairs_pairs(root: Path, split: str, split_file: Path | None = None) -> list[FlowPair]:
    """FlyingChairs' ``split`` ("train" / "val") pairs, by its split file."""
    root = Path(root)
    data = root / "data" if (root / "data").is_dir() else root
    flows = sorted(n for n in list_dir(check_dir(data, "FlyingChairs data folder")) if n.endswith("_flow.flo"))
    sf = Path(split_file) if split_file is not None else root / "FlyingChairs_train_val.txt"
    if not sf.is_file():
        raise DatasetError(f"missing FlyingChairs split file {sf} (FlyingChairs_train_val.txt: one line per pair, "
                           "1 = train, 2 = validation)", sf)
    codes = sf.read_text().split()
    if len(codes) != len(flows) or set(codes) - {"1", "2"}:
        raise DatasetError(f"split file {sf}: {len(codes)} entries of 1/2 for {len(flows)} flow files in {data}", sf)
    want = {"train": "1", "val": "2"}[split]
    return [FlowPair(n[:-9], _need(data / f"{n[:-9]}_img1.ppm", "FlyingChairs image"),
                     _need(data / f"{n[:-9]}_img2.ppm", "FlyingChairs image"), data / n)
            for n, c in zip(flows, codes, strict=True) if c == want]
