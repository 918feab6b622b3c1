"""Every command's ``--help`` lists every one of its options with its type and default (issue 37,
item 3): Lightning's subcommands and the commands of dcpi.commands alike."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from dcpi import cli

ROOT = Path(__file__).resolve().parents[1]

#: each command's own options, as the README and docs/usage.md spell them
OWN_OPTIONS = {
    "predict": ["--input", "--output", "--stack", "--batch_size", "--no_video", "--overwrite", "--max_output_side",
                "--backend", "--ckpt_path"],
    "export": ["--output", "--format", "--height", "--width", "--batch_size", "--dynamic_batch", "--ckpt_path"],
    "export-gt": ["--out", "--data-root", "--split-file", "--split"],
    "check": ["--num_workers"],
    "score": ["--pred", "--gt", "--protocol", "--kind", "--scaling", "--fixed-scale", "--min-depth", "--max-depth",
              "--region-scaling", "--out-dir", "--format"],
    "fit": ["--ckpt_path", "--test_after_fit", "--trainer.max_epochs"],
    "validate": ["--ckpt_path", "--verbose"],
    "test": ["--ckpt_path", "--verbose"],
}
#: Lightning's subcommands (their usage line is LightningCLI's)
LIGHTNING = ("fit", "validate", "test")
#: the commands that read a config: their help lists the config's options too
CONFIG_COMMANDS = ("fit", "validate", "test", "predict", "export", "export-gt", "check")


def option_blocks(text: str) -> dict[str, str]:
    """``{--option: its help text}`` of an argparse/jsonargparse help page."""
    blocks: dict[str, str] = {}
    name = None
    for line in text.splitlines():
        m = re.match(r"^  (?:-\w \S+, )?(--[\w.-]+)", line)
        if m:
            name = m.group(1)
            blocks[name] = line
        elif name is not None and line.startswith("    "):
            blocks[name] += " " + line.strip()
        else:
            name = None
    return blocks


def help_of(name: str, capsys) -> str:
    with pytest.raises(SystemExit) as e:
        cli.main([name, "--help"])
    assert e.value.code == 0
    return capsys.readouterr().out


def test_option_blocks_reads_a_help_page():
    text = ("options:\n  -c CONFIG, --config CONFIG  a file\n  --a A    first (type: int,\n                        default: 1)\n"
            "  --b B  x\nother\n    y\n")
    assert option_blocks(text) == {"--config": "  -c CONFIG, --config CONFIG  a file",
                                   "--a": "  --a A    first (type: int, default: 1)", "--b": "  --b B  x"}


@pytest.mark.parametrize("name", list(OWN_OPTIONS))
def test_help_lists_every_option_with_type_and_default(name, capsys):
    text = help_of(name, capsys)
    usage = f"usage: dcpi [options] {name} " if name in LIGHTNING else f"usage: dcpi {name} "
    assert text.startswith(usage), text[:200]
    blocks = option_blocks(text)
    for opt in OWN_OPTIONS[name]:
        assert opt in blocks, f"{name} --help does not list {opt}"
        block = " ".join(blocks[opt].split())
        assert "type:" in block, block
        assert "default:" in block or "required" in block, block
    if name in CONFIG_COMMANDS:
        for opt in ("--config", "--model", "--data", "--trainer.accelerator"):
            assert opt in blocks, f"{name} --help does not list {opt}"
    # every option of the page states its type, except jsonargparse's own: a config file (of the
    # whole command or of one key), the help of a subclass, --print_config
    own = r"Path to a configuration file|Show the help for the given subclass|Print the configuration"
    untyped = [o for o, b in blocks.items() if "type:" not in b and not re.search(own, " ".join(b.split()))]
    assert not untyped, f"{name} --help: options without a type: {untyped[:10]}"


def test_top_level_help_lists_every_command(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in OWN_OPTIONS:
        assert re.search(rf"^  {re.escape(name)}\s", out, re.M), name


def test_an_unknown_command_is_an_error_that_lists_the_commands(capsys):
    assert cli.main(["exprot", "--config", "x.yaml"]) == 2
    err = capsys.readouterr().err
    assert "error: unknown command 'exprot'" in err and "  export " in err


def test_python_cli_py_export_help_lists_its_options():
    """The entry point users type, in its own process."""
    p = subprocess.run([sys.executable, str(ROOT / "cli.py"), "export", "--help"], capture_output=True, text=True,
                       timeout=300, cwd=str(ROOT))
    assert p.returncode == 0, p.stderr[-2000:]
    blocks = option_blocks(p.stdout)
    for opt in OWN_OPTIONS["export"]:
        assert opt in blocks, opt
    assert "Literal['onnx', 'pt']" in " ".join(blocks["--format"].split())
