"""Repository hygiene: the CI script runs exactly the README's test command."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ci_runs_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    m = re.search(r"^TEST_CMD='(.*)'$", ci, re.M)
    assert m, ".ci/run must define TEST_CMD"
    readme = (ROOT / "README.md").read_text()
    quick = readme.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```(?:bash|sh)?\n(.*?)```", quick, re.S)
    cmds = [line.strip() for b in blocks for line in b.strip().splitlines() if line.strip()]
    assert len(cmds) == 2, f"the quick start must hold exactly two commands, found {cmds}"
    assert cmds[1] == m.group(1)


def test_split_files_are_not_copied_into_repo():
    assert not list(ROOT.glob("**/eigen_zhou/train_files.txt"))


def test_version_is_written_once_and_the_license_is_shipped():
    import tomllib

    import dcpi

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in meta["project"] and "version" in meta["project"]["dynamic"]
    assert meta["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "dcpi.__version__"}
    assert re.fullmatch(r"\d+\.\d+\.\d+", dcpi.__version__)
    assert meta["project"]["license"] == {"file": "LICENSE"}
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")


def test_no_package_file_is_over_500_lines():
    big = {str(p.relative_to(ROOT)): n for p in (ROOT / "dcpi").rglob("*.py")
           if (n := len(p.read_text().splitlines())) > 500}
    assert not big, f"split these by job: {big}"


def test_each_layer_imports_only_the_layers_above_it():
    """docs/architecture.md: geometry -> losses -> models -> data -> eval -> module. The data layer
    does not import the evaluation (its crop and rasterisation helpers live in dcpi.data)."""
    import ast

    below = {"data": ("dcpi.eval", "dcpi.module", "dcpi.cli"), "losses": ("dcpi.models", "dcpi.data", "dcpi.eval"),
             "models": ("dcpi.data", "dcpi.eval", "dcpi.module")}
    bad = []
    for layer, forbidden in below.items():
        for p in (ROOT / "dcpi" / layer).rglob("*.py"):
            for node in ast.walk(ast.parse(p.read_text())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
                bad += [f"{p.relative_to(ROOT)}: {n}" for n in names if n.startswith(forbidden)]
    assert not bad, bad


def test_one_colour_map_serves_the_package():
    """Every colourised image comes from dcpi.eval.report.colorize (issue #16): no other module of
    the package calls OpenCV's colour maps itself."""
    root = Path(__file__).resolve().parents[1] / "dcpi"
    callers = sorted(str(p.relative_to(root)) for p in root.rglob("*.py") if "applyColorMap" in p.read_text())
    assert callers == ["eval/report.py"], callers


def test_pre_commit_runs_the_linters_that_ci_runs():
    """.pre-commit-config.yaml's hooks are, in order, the commands of .ci/run's LINT_CMD."""
    import yaml

    ci = (ROOT / ".ci" / "run").read_text()
    m = re.search(r"^LINT_CMD='(.*)'$", ci, re.M)
    assert m, ".ci/run must define LINT_CMD"
    lint = [c.strip() for c in m.group(1).split("&&")]
    assert lint[0] == "ruff check ." and lint[1].startswith("mypy "), lint
    cfg = yaml.safe_load((ROOT / ".pre-commit-config.yaml").read_text())
    hooks = [h for r in cfg["repos"] for h in r["hooks"]]
    assert [h["entry"] for h in hooks] == lint
    assert all(h["language"] == "system" and h["pass_filenames"] is False for h in hooks), hooks


def test_ruff_selects_bugbear_pyupgrade_and_import_order():
    import tomllib

    lint = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["ruff"]["lint"]
    assert {"B", "UP", "I"} <= set(lint["select"]), lint["select"]
