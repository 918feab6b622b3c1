"""Configs state only what differs from the code's defaults (one source of truth, issue #16), and
LightningCLI builds every one of them.

Every YAML file under ``configs/`` is checked, fragments included (``configs/data/``,
``configs/model/``, ``configs/trainer/``, ``configs/backbones/``): a value that equals the
default of the argument it sets fails the test. The rows of ``configs/ablation/`` are exempt:
a row of Table V states its three switches whatever the defaults are.
"""
import dataclasses
import importlib
import inspect
from pathlib import Path

import pytest
import yaml

from dcpi import cli

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "configs").rglob("*.yaml"))
#: the configs one trains or tests with (the rest are fragments or rows applied on top)
TOP = sorted((ROOT / "configs").glob("*.yaml"))


def _class(path: str):
    mod, _, name = path.rpartition(".")
    return getattr(importlib.import_module(mod), name)


def _equal(value, default) -> bool:
    return value == default and type(value) is type(default)


def _restated_fields(node: dict, where: str, dc) -> list[str]:
    defaults = {f.name: (f.default if f.default is not dataclasses.MISSING else f.default_factory())
                for f in dataclasses.fields(dc) if f.default is not dataclasses.MISSING
                or f.default_factory is not dataclasses.MISSING}
    return [f"{where}.{k}: {v!r}" for k, v in node.items() if k in defaults and _equal(v, defaults[k])]


def _restated(node, where: str, cls=None) -> list[str]:
    """Every init argument under ``node`` (a class_path/init_args dict, or a bare init_args dict of
    ``cls``) whose value equals the constructor's default, dataclass arguments field by field."""
    out = []
    if not isinstance(node, dict):
        return out
    if "class_path" in node:
        cls = _class(node["class_path"])
        node = node.get("init_args") or {}
    elif "init_args" in node and cls is not None:
        node = node["init_args"] or {}
    if cls is None:
        return out
    params = inspect.signature(cls.__init__).parameters
    for key, value in node.items():
        p = params.get(key)
        if p is None or p.default is inspect.Parameter.empty:
            if isinstance(value, dict) and "class_path" in value:
                out += _restated(value, f"{where}.{key}")
            continue
        if isinstance(value, dict) and dataclasses.is_dataclass(p.default):
            out += _restated_fields(value, f"{where}.{key}", type(p.default))
        elif isinstance(value, dict) and ("class_path" in value or "init_args" in value):
            out += _restated(value, f"{where}.{key}")
        elif _equal(value, p.default):
            out.append(f"{where}.{key}: {value!r}")
    return out


def _trainer_restated(node: dict) -> list[str]:
    import lightning as L

    params = inspect.signature(L.Trainer.__init__).parameters
    out = [f"trainer.{k}: {v!r}" for k, v in node.items() if k != "logger"
           if k in params and params[k].default is not inspect.Parameter.empty and _equal(v, params[k].default)]
    logger = node.get("logger")
    if isinstance(logger, dict):  # without class_path: the CLI's default TensorBoardLogger
        from lightning.pytorch.loggers import TensorBoardLogger

        out += _restated(logger, "trainer.logger", TensorBoardLogger)
    return out


def _nest(doc: dict) -> dict:
    """Dotted keys (``trainer.max_epochs: 30``, as the configs write what they add to a fragment)
    as nested dicts; ``config:`` (the fragment a config starts from) is dropped."""
    out: dict = {}
    for key, value in doc.items():
        if key == "config":
            continue
        *path, last = key.split(".")
        node = out
        for part in path:
            node = node.setdefault(part, {})
        if isinstance(value, dict) and isinstance(node.get(last), dict):
            node[last].update(value)
        else:
            node[last] = value
    return out


def restated_defaults(cfg: Path) -> list[str]:
    """What ``cfg`` restates. A fragment is a whole config (``trainer:``/``model:``/``data:``
    sections) or one object (``class_path`` + ``init_args``: a network, a DataModule); a section
    given as a file name is that fragment, checked on its own."""
    from dcpi.module import DCPIDepth

    doc = _nest(yaml.safe_load(cfg.read_text()) or {})
    if "class_path" in doc:
        return _restated(doc, cfg.stem)
    found = []
    model = doc.get("model")
    if isinstance(model, dict):
        found += _restated(model, "model", None if "class_path" in model else DCPIDepth)
    data = doc.get("data")
    if isinstance(data, dict) and "class_path" in data:
        found += _restated(data, "data")
    if isinstance(doc.get("trainer"), dict):
        found += _trainer_restated(doc["trainer"])
    return found


#: the rows of Table V: each states its three switches, defaults included (the next test)
ROWS = sorted((ROOT / "configs" / "ablation").glob("*.yaml"))


@pytest.mark.parametrize("cfg", [c for c in CONFIGS if c not in ROWS], ids=lambda p: str(p.relative_to(ROOT)))
def test_config_does_not_restate_a_code_default(cfg):
    found = restated_defaults(cfg)
    assert not found, f"{cfg.relative_to(ROOT)} restates defaults of the code (drop them): {found}"


@pytest.mark.parametrize("row", ROWS, ids=lambda p: p.stem)
def test_a_table_v_row_states_exactly_its_three_switches(row):
    """A row of ``configs/ablation/`` sets the CGDC / DPC / BSCA switches and nothing else, so that
    applying it on top of any dataset config changes only which losses run (paper Table V)."""
    import yaml

    doc = yaml.safe_load(row.read_text())
    assert list(doc) == ["model"] and list(doc["model"]) == ["init_args"], row.name
    assert list(doc["model"]["init_args"]) == ["loss"], row.name
    loss = doc["model"]["init_args"]["loss"]
    assert set(loss) == {"cgdc", "dpc", "bsca"} and all(isinstance(v, bool) for v in loss.values()), (row.name, loss)
    # the paper's Sect. IV-D: the CPG stream with CGDC only and with DPC only (BSCA on), full without
    # BSCA, full; the baseline has no CPG loss
    want = {"baseline": (False, False, False), "cgdc": (True, False, True), "dpc": (False, True, True),
            "no_bsca": (True, True, False), "full": (True, True, True)}
    assert (loss["cgdc"], loss["dpc"], loss["bsca"]) == want[row.stem], row.name


def test_the_table_v_rows_are_the_papers_five():
    assert sorted(p.stem for p in ROWS) == ["baseline", "cgdc", "dpc", "full", "no_bsca"]


def test_the_check_can_fail(tmp_path):
    from dcpi.module import DCPIDepth

    assert _restated({"cpg_weight": 0.01, "lr": 3e-4}, "model", DCPIDepth) == []  # not arguments any more
    assert _restated({"loss": {"cpg_weight": 0.01, "cgdc": False}, "optim": {"lr": 1e-4, "lr_min": 1e-6},
                      "schedule": {"dpc_start_fraction": 2.0 / 3.0}, "num_vis": 8}, "model", DCPIDepth) == [
        "model.loss.cpg_weight: 0.01", "model.optim.lr: 0.0001", "model.schedule.dpc_start_fraction: 0.6666666666666666",
        "model.num_vis: 8"]
    frag = tmp_path / "frag.yaml"
    frag.write_text("class_path: dcpi.models.DISFlowNet\ninit_args:\n  refine: true\n  preset: medium\n")
    assert restated_defaults(frag) == ["frag.preset: 'medium'"]
    frag.write_text("trainer:\n  devices: auto\n  max_epochs: 5\n")
    assert restated_defaults(frag) == ["trainer.devices: 'auto'"]
    frag.write_text("config: trainer/gpu.yaml\ntrainer.max_epochs: 5\ntrainer.num_nodes: 1\ndata: data/x.yaml\n")
    assert restated_defaults(frag) == ["trainer.num_nodes: 1"]


@pytest.mark.parametrize("cfg", TOP, ids=lambda p: p.name)
def test_lightningcli_parses_every_config(cfg, capsys):
    """Every top-level config (with its fragments) parses and type-checks as LightningCLI
    arguments; every ablation row does on top of the synthetic config."""
    with pytest.raises(SystemExit) as e:
        cli.main(["fit", "--config", str(cfg), "--print_config"])
    assert e.value.code in (0, None), capsys.readouterr().err
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["model"]["class_path"] == "dcpi.module.DCPIDepth"
    assert printed["data"]["class_path"].startswith("dcpi.data.")
    for net in ("depth_net", "pose_net"):
        assert printed["model"]["init_args"][net]["class_path"].startswith("dcpi.models.")


@pytest.mark.parametrize("row", sorted((ROOT / "configs" / "ablation").glob("*.yaml")), ids=lambda p: p.stem)
def test_every_ablation_row_applies_on_top_of_a_dataset_config(row, capsys):
    with pytest.raises(SystemExit):
        cli.main(["fit", "--config", str(ROOT / "configs" / "synthetic.yaml"), "--config", str(row), "--print_config"])
    loss = yaml.safe_load(capsys.readouterr().out)["model"]["init_args"]["loss"]
    want = yaml.safe_load(row.read_text())["model"]["init_args"]["loss"]
    assert {k: loss[k] for k in want} == want
