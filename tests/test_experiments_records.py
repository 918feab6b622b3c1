"""dcpi.experiments.records: cache keys, the data's fingerprint, atomic records, budgets."""
import json

import pytest

from dcpi.experiments.records import Budget, config_key, data_fingerprint, epochs_for, load_done, write_json


def test_config_key_ignores_key_order_and_covers_every_value():
    cfg = {"a": 1, "b": {"c": [1, 2], "d": None}}
    assert config_key(cfg) == config_key({"b": {"d": None, "c": [1, 2]}, "a": 1})
    assert len({config_key(cfg), config_key({**cfg, "a": 2}), config_key({"a": 1, "b": {"c": [2, 1], "d": None}}),
                config_key({"a": 1, "b": {"c": [1, 2], "d": 0}})}) == 4


def test_data_fingerprint_follows_meta_json_and_names_a_missing_one(tmp_path):
    with pytest.raises(FileNotFoundError, match="meta.json"):
        data_fingerprint(tmp_path)
    (tmp_path / "meta.json").write_text(json.dumps({"scenes": 8}))
    fp = data_fingerprint(tmp_path)
    assert fp == data_fingerprint(tmp_path)
    (tmp_path / "meta.json").write_text(json.dumps({"scenes": 32}))
    assert data_fingerprint(tmp_path) != fp


def test_a_record_is_reused_only_under_its_key(tmp_path):
    path = tmp_path / "sub" / "row.json"
    assert load_done(path, "k") is None
    write_json(path, {"key": "k", "value": 1.5})
    assert not list(path.parent.glob("*.tmp"))  # written through a temporary file, then renamed
    assert load_done(path, "k") == {"key": "k", "value": 1.5}
    assert load_done(path, "other") is None
    path.write_text("{half")
    with pytest.raises(ValueError, match="row.json"):
        load_done(path, "k")


def test_epochs_for_rounds_up():
    assert [epochs_for(s, 4) for s in (1, 4, 5, 8, 9)] == [1, 1, 2, 2, 3]


def test_budget():
    assert not Budget(None).exhausted() and Budget(None).remaining() is None
    assert Budget(0).exhausted() and Budget(0).remaining() == 0.0
    b = Budget(60)
    assert not b.exhausted() and 59 < b.remaining() <= 60
