"""The data check: read every file a run would read and report every problem at once.

:func:`check_data` builds the datasets of a DataModule for the given stages (index building
already reads the split files / scene lists, ``cam.txt`` and calibration files and looks for
every frame), then loads every sample the way the loaders do (images decoded, GT depth, masks,
flow, poses and per-image intrinsics read and validated), in parallel threads (decoding and
file reads release the GIL). Nothing stops at the first problem: each sample that fails gives a
:class:`DataProblem`, and so does each data warning (NaN GT, nominal intrinsics). Problems are
de-duplicated (a bad frame belongs to several snippets) and returned in dataset order.

Warnings of the index (the run goes on; see :mod:`dcpi.data.folder`): duplicate lines of a split
file or scene list (the file and both line numbers; the duplicate is dropped), scenes with fewer
frames than a snippet spans (left out). Warnings of the samples: intrinsics that do not fit their
images (:func:`dcpi.data.base.intrinsics_problem`: a scene stored at another size than its
``cam.txt`` was written for), once per K file and image size. Errors of the index: split-file or
scene-list entries outside the dataset's folder (``../elsewhere``, absolute paths), a
``data_root`` that is missing or a file.

``python cli.py check --config CFG`` prints them; a DataModule built with ``check=True`` runs the
check in ``setup`` and raises one :class:`~dcpi.data.io.DatasetError` listing every error.
"""
from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Protocol

from .base import SequenceDataset, lenient_index
from .io import DatasetError, collect_data_warnings, listing

log = logging.getLogger(__name__)

__all__ = ["DataProblem", "check_data", "check_dataset", "raise_problems", "STAGE_SPLITS"]

class CheckedDataModule(Protocol):
    """What :func:`check_data` reads of a DataModule (:class:`dcpi.data.loaders.DataModuleBase` has
    it all; the loaders module runs the check, so this one does not import it)."""

    data_root: str
    val_off_reason: str | None
    test_batch_size: int
    train_set: SequenceDataset | None  # the sets setup built (None before)
    val_set: SequenceDataset | None
    test_set: SequenceDataset | None

    def prepare_data(self) -> None: ...

    def make_dataset(self, split: str) -> SequenceDataset | None: ...


#: The dataset splits each Lightning stage reads.
STAGE_SPLITS = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",), "predict": ("test",)}


@dataclass(frozen=True)
class DataProblem:
    """One problem: the file (or folder) concerned and what is wrong with it.

    ``severity`` is ``"error"`` (a run would stop there) or ``"warning"`` (a run goes on, e.g.
    NaN GT pixels counted as invalid, or validation switched off)."""

    path: str
    problem: str
    severity: str = "error"

    def __str__(self) -> str:
        text = self.problem if self.path and self.path in self.problem else f"{self.path}: {self.problem}"
        return text if self.severity == "error" else f"warning: {text}"


def _from_error(e: DatasetError, fallback: str, split: str) -> list[DataProblem]:
    if e.problems:
        return [DataProblem(p, m) for p, m in e.problems]
    return [DataProblem(e.path or fallback, str(e))]


def _check_sample(ds: SequenceDataset, index: int) -> tuple[list[DataProblem], tuple | None]:
    paths = ds.sample_paths(index)
    where = paths[0] if paths else f"sample {index}"
    out: list[DataProblem] = []
    gt_hw = None
    with collect_data_warnings() as msgs:
        try:
            if ds.split == "test":
                item = ds._load_test(index)
                gt_hw = tuple(item.depth_gt.shape[-2:])
            else:
                item = ds._load_train(index)
                ds.check_frame_sizes(item)
            ds.check_intrinsics(item, once=False)  # a data warning (collected below) if K does not fit
        except DatasetError as e:
            out += _from_error(e, where, ds.split)
        except Exception as e:  # anything a loader raises is a problem of this sample
            out.append(DataProblem(where, f"{ds.describe(index)}: {type(e).__name__}: {e}"))
    out += [DataProblem(p or where, m, "warning") for p, m in msgs]
    return out, gt_hw


def check_dataset(ds: SequenceDataset, num_workers: int = 2, batch_size: int = 1) -> list[DataProblem]:
    """Load every sample of ``ds`` (a :class:`~dcpi.data.base.SequenceDataset`) in
    ``num_workers`` threads; the problems in dataset order. For a test set read in batches of
    ``batch_size``, GT maps of several sizes in one batch are a problem too."""
    n = len(ds)
    workers = max(1, int(num_workers))
    if workers == 1:
        results = [_check_sample(ds, i) for i in range(n)]
    else:
        with ThreadPoolExecutor(workers, thread_name_prefix="dcpi-check") as pool:
            results = list(pool.map(lambda i: _check_sample(ds, i), range(n), chunksize=max(1, min(64, n // (4 * workers) or 1))))
    problems = [p for r, _ in results for p in r]
    if ds.split == "test" and batch_size > 1:
        for start in range(0, n, batch_size):
            shapes = {i: results[i][1] for i in range(start, min(n, start + batch_size)) if results[i][1] is not None}
            if len(set(shapes.values())) > 1:
                rows = [f"{ds.describe(i)}: {h}x{w}" for i, (h, w) in shapes.items()]
                problems.append(DataProblem(ds.sample_paths(start)[-1] if ds.sample_paths(start) else "",
                                            listing(f"GT maps of different sizes in test batch {start // batch_size} "
                                                    f"(test_batch_size {batch_size}; use 1)", rows)))
    return problems


def _dedupe(problems: Iterable[DataProblem]) -> list[DataProblem]:
    seen, out = set(), []
    for p in problems:
        key = (p.path, p.problem, p.severity)
        if key not in seen:
            seen.add(key)
            out.append(p)
    return out


def check_data(datamodule: CheckedDataModule, stages: Sequence[str] = ("fit", "test"), num_workers: int = 2) -> list[DataProblem]:
    """Every problem with the files ``datamodule`` would read in ``stages`` (``"fit"``:
    train + val, ``"validate"``: val, ``"test"`` / ``"predict"``: test), as a list of
    :class:`DataProblem` (empty: all good). Reads in ``num_workers`` threads.

    Datasets the DataModule has already built are used as they are; the others are built here
    (not stored on the DataModule) with a lenient index: a scene, date or split line that cannot
    be indexed is reported and left out, and the rest is still checked. ``prepare_data`` runs first
    (the synthetic set is generated when a run would generate it).
    """
    for s in stages:
        if s not in STAGE_SPLITS:
            raise ValueError(f"check_data: unknown stage {s!r}; expected one of {sorted(STAGE_SPLITS)}")
    splits: list[str] = []
    for s in stages:
        splits += [sp for sp in STAGE_SPLITS[s] if sp not in splits]
    root = str(datamodule.data_root)
    problems: list[DataProblem] = []
    try:
        datamodule.prepare_data()
    except DatasetError as e:
        return _from_error(e, root, "")
    for split in splits:
        ds = getattr(datamodule, f"{split}_set")
        failed = False
        if ds is None:
            # a lenient index: bad scenes, dates or lines are recorded and left out, the rest is checked
            with lenient_index() as index_problems, collect_data_warnings() as msgs:
                try:
                    ds = datamodule.make_dataset(split)
                except DatasetError as e:
                    problems += _from_error(e, root, split)
                    failed = True
                except (ValueError, OSError) as e:
                    problems.append(DataProblem(root, f"{split} set: {type(e).__name__}: {e}"))
                    failed = True
            problems += [DataProblem(p, m) for p, m in index_problems]
            problems += [DataProblem(p or root, m, "warning") for p, m in msgs]
        if ds is None:
            if split == "val" and not failed:
                reason = datamodule.val_off_reason or "no validation set"
                problems.append(DataProblem(root, f"{reason}: validation is switched off", "warning"))
            continue
        bs = datamodule.test_batch_size if split == "test" else 1
        problems += check_dataset(ds, num_workers, bs)
    return _dedupe(problems)


def raise_problems(problems: Sequence[DataProblem], what: str = "the data", limit: int = 50) -> None:
    """Log the warnings; raise one DatasetError listing every error (if any)."""
    warns = [p for p in problems if p.severity != "error"]
    errors = [p for p in problems if p.severity == "error"]
    for p in warns[:limit]:
        log.warning("data check: %s", p)
    if len(warns) > limit:
        log.warning("data check: ... and %d more warnings", len(warns) - limit)
    if errors:
        raise DatasetError(
            listing(f"data check of {what}: {len(errors)} problem(s)", [str(p) for p in errors], limit),
            errors[0].path, [(p.path, p.problem) for p in errors],
        )
