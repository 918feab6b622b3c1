"""Configs state only what differs from the code's defaults (one source of truth, issue #16)."""
import importlib
import inspect
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "configs").rglob("*.yaml"))


def _class(path: str):
    mod, _, name = path.rpartition(".")
    return getattr(importlib.import_module(mod), name)


def _restated(node, where: str, cls=None) -> list[str]:
    """Every init argument under ``node`` (a class_path/init_args dict, or a bare init_args dict of
    ``cls``) whose value equals the constructor's default."""
    out = []
    if not isinstance(node, dict):
        return out
    if "class_path" in node:
        cls = _class(node["class_path"])
        node = node.get("init_args") or {}
    if cls is None:
        return out
    params = inspect.signature(cls.__init__).parameters
    for key, value in node.items():
        p = params.get(key)
        if isinstance(value, dict) and ("class_path" in value or "init_args" in value):
            out += _restated(value, f"{where}.{key}")
        elif p is not None and p.default is not inspect.Parameter.empty and value == p.default and \
                type(value) is type(p.default):
            out.append(f"{where}.{key}: {value!r}")
    return out


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda p: str(p.relative_to(ROOT)))
def test_config_does_not_restate_a_code_default(cfg):
    from dcpi.module import DCPIDepth

    doc = yaml.safe_load(cfg.read_text()) or {}
    model = doc.get("model") or {}
    found = _restated(model, "model", None if "class_path" in model else DCPIDepth)
    data = doc.get("data")
    if isinstance(data, dict) and "class_path" in data:
        found += _restated(data, "data")
    assert not found, f"{cfg.name} restates defaults of the code (drop them): {found}"


def test_the_check_can_fail(tmp_path):
    from dcpi.module import DCPIDepth

    assert _restated({"cpg_weight": 0.01, "lr": 3e-4}, "model", DCPIDepth) == ["model.cpg_weight: 0.01"]
