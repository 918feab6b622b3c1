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
