"""dcpi.data.sampling: the resumable training loader (order and augmentation keyed by (seed, epoch, index))."""
from __future__ import annotations

import pytest
import torch

from dcpi.data import SyntheticDataModule
from dcpi.data.sampling import EpochSampler, ResumableLoader


@pytest.fixture(scope="module")
def resumable_root(tmp_path_factory):
    # not the session's tiny set (3 training snippets): the order tests need >= 8 training
    # samples (2 scenes of 6 frames) for permutations that differ by seed and epoch
    from dcpi.data import synthetic

    out = tmp_path_factory.mktemp("resumable") / "set"
    synthetic.generate(out, scenes=2, val_scenes=0, test_scenes=0, frames=6, height=16, width=48, progress=False)
    return out


def _train_loader(root, seed=3, batch_size=2, num_workers=0):
    dm = SyntheticDataModule(str(root), batch_size=batch_size, num_workers=num_workers, seed=seed)
    dm.setup("fit")
    return dm.train_dataloader()


def _epoch(loader, epoch, n=None):
    loader.sampler.set_epoch(epoch)  # as Lightning does at every epoch start
    out = []
    for b in loader:
        out.append(b)
        if n is not None and len(out) == n:
            break
    return out


def _same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x["index"], y["index"])
        assert torch.equal(x["frames_aug"], y["frames_aug"]) and torch.equal(x["frames"], y["frames"])
        assert torch.equal(x["flipped"], y["flipped"])
        assert torch.equal(x["K"], y["K"])


def test_train_loader_is_keyed_by_seed_and_epoch(resumable_root):
    a, b, c = _train_loader(resumable_root, 3), _train_loader(resumable_root, 3), _train_loader(resumable_root, 4)
    n = len(a.dataset)
    assert n >= 8 and len(a) == n // 2
    e0, e1 = _epoch(a, 0), _epoch(a, 1)
    _same(_epoch(b, 1), e1)  # another loader, same (seed, epoch): the same batches
    _same(_epoch(b, 0), e0)  # and in any epoch order
    order = lambda bs: torch.cat([x["index"] for x in bs]).tolist()
    assert sorted(order(e0)) == sorted(order(e1)) == list(range(n))  # each epoch is a permutation
    assert order(e0) != order(e1) and order(_epoch(c, 0)) != order(e0)
    # the augmentation of one sample is drawn per (seed, epoch, index): the flips and jitter
    # differ across epochs (with flip_p = jitter_p = 0.5, 8 samples cannot all draw the same)
    aug = lambda bs: {int(i): x for b in bs for i, x in zip(b["index"], b["frames_aug"], strict=True)}
    a0, a1 = aug(e0), aug(e1)
    assert any(not torch.equal(a0[i], a1[i]) for i in a0)
    # and the global RNG is untouched by the loader
    torch.manual_seed(123)
    want = torch.rand(3)
    torch.manual_seed(123)
    _epoch(a, 2)
    assert torch.equal(torch.rand(3), want)


def test_train_loader_resumes_mid_epoch_exactly(resumable_root):
    ref = _train_loader(resumable_root)
    want = _epoch(ref, 0) + _epoch(ref, 1)
    run = _train_loader(resumable_root)
    got = _epoch(run, 0) + _epoch(run, 1, n=2)
    state = run.state_dict()
    assert state["epoch"] == 1 and state["batches"] == 2 and state["seed"] == 3
    # a new process: another seed on its command line, the checkpoint's seed wins
    resumed = _train_loader(resumable_root, seed=99)
    resumed.load_state_dict(state)
    rest = _epoch(resumed, 1)
    assert len(rest) == len(want) - len(got)
    _same(got + rest, want)
    assert resumed.state_dict()["batches"] == len(ref)  # counts the skipped batches too
    _same(_epoch(resumed, 2), _epoch(ref, 2))  # the skip was once only


def test_train_loader_state_at_epoch_end_skips_nothing_in_the_next_epoch(resumable_root):
    ref = _train_loader(resumable_root)
    _epoch(ref, 0)
    state = ref.state_dict()
    assert state == {**state, "epoch": 0, "batches": len(ref)}
    resumed = _train_loader(resumable_root)
    resumed.load_state_dict(state)
    _same(_epoch(resumed, 1), _epoch(ref, 1))
    # an untouched loader's state (a checkpoint before the first step) is a no-op
    fresh = _train_loader(resumable_root)
    resumed = _train_loader(resumable_root)
    resumed.load_state_dict(fresh.state_dict())
    _same(_epoch(resumed, 0), _epoch(fresh, 0))


def test_train_loader_resume_errors(resumable_root):
    run = _train_loader(resumable_root)
    _epoch(run, 0, n=1)
    state = run.state_dict()
    other = _train_loader(resumable_root, batch_size=4)
    other.load_state_dict(state)
    with pytest.raises(ValueError, match="batch size 4 x 1 .* written with batch size 2 x 1"):
        _epoch(other, 0)
    # in another epoch the mid-epoch position does not matter: no error
    other = _train_loader(resumable_root, batch_size=4)
    other.load_state_dict(state)
    assert len(_epoch(other, 1)) == len(other)
    with pytest.raises(KeyError, match="no 'batches'"):
        run.load_state_dict({"seed": 0, "epoch": 0})


@pytest.mark.slow
def test_train_loader_workers_draw_what_the_main_process_draws(resumable_root):
    main = _epoch(_train_loader(resumable_root, num_workers=0), 1)
    _same(_epoch(_train_loader(resumable_root, num_workers=2), 1), main)


def test_train_loader_seed_sources_and_order_mixing(resumable_root, monkeypatch):
    monkeypatch.setenv("PL_GLOBAL_SEED", "11")
    assert _train_loader(resumable_root, seed=None).sampler.seed == 11  # seed_everything's
    assert _train_loader(resumable_root, seed=5).sampler.seed == 5  # the DataModule's own wins
    monkeypatch.delenv("PL_GLOBAL_SEED")
    assert _train_loader(resumable_root, seed=None).sampler.seed == 0
    # torch's DistributedSampler seeds its shuffle with seed + epoch, so (s, e + 1) == (s + 1, e);
    # ours mixes them
    assert _keys(resumable_root, 3, 1) != _keys(resumable_root, 4, 0)
    # two replicas split one epoch: disjoint halves that together cover it (padded by repetition)
    ds = _train_loader(resumable_root).dataset.ds
    r0, r1 = EpochSampler(ds, 3, num_replicas=2, rank=0), EpochSampler(ds, 3, num_replicas=2, rank=1)
    k0, k1 = [i for _, i in r0], [i for _, i in r1]
    assert len(k0) == len(k1) == (len(ds) + 1) // 2
    assert set(k0) | set(k1) == set(range(len(ds)))
    if len(ds) % 2 == 0:
        assert not set(k0) & set(k1)


def _keys(root, seed, epoch):
    s = _train_loader(root, seed=seed).sampler
    s.set_epoch(epoch)
    return [i for _, i in s]


def test_train_loader_rebuilt_by_lightning_with_its_own_sampler(resumable_root):
    """overfit_batches: Lightning rebuilds the loader with a SequentialSampler; the rebuilt loader
    hands out the samples in order and keeps no position (restoring a state is a no-op)."""
    import lightning as L
    from torch.utils.data import SequentialSampler

    dl = _train_loader(resumable_root)

    class Record(L.LightningModule):
        def __init__(self) -> None:
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(()))
            self.seen: list[int] = []

        def training_step(self, batch, batch_idx):
            self.seen += batch["index"].tolist()
            return (self.w - 1) ** 2

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    m = Record()
    trainer = L.Trainer(overfit_batches=len(dl), max_epochs=1, limit_val_batches=0, logger=False, accelerator="cpu",
                        devices=1, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False)
    trainer.fit(m, train_dataloaders=dl)
    seq = trainer.train_dataloader
    assert isinstance(seq, ResumableLoader) and isinstance(seq.sampler, SequentialSampler)
    assert m.seen == list(range(len(dl) * 2))
    assert seq.state_dict()["batches"] == 0
    seq.load_state_dict(dl.state_dict())  # no position to restore: a no-op
    assert seq.state_dict() == {"seed": 3, "epoch": None, "batches": 0}


def test_keyed_augment_leaves_the_cuda_generators_alone(resumable_root, monkeypatch):
    called = []
    monkeypatch.setattr(torch.cuda, "manual_seed_all", lambda *a: called.append(a))
    monkeypatch.setattr(torch.cuda, "manual_seed", lambda *a: called.append(a))
    _epoch(_train_loader(resumable_root), 0, n=1)
    assert called == []
