"""One convention across every `spf` command: the output flag, switches, defaults shown, missing inputs.

Walks the real CLI (typer's command tree, and `--help` as rendered) rather than a list kept by hand, so a
new command is held to it too.
"""
from __future__ import annotations

import re
from collections import defaultdict

import pytest
import typer
from typer.testing import CliRunner

from services.cli import app
from services.exit_codes import ExitCode

pytestmark = pytest.mark.quick

# The words an output flag once had; the output path is --out/-o, the file or folder the command's help names.
RETIRED_OUTPUT_FLAGS = {"--run-dir", "--logdir", "--log-dir", "--json", "--output", "--dest"}
# Commands that read files, called with one that does not exist (the rest of each line: what they need besides).
READERS = [["inspect"], ["replay"], ["learn-offline"], ["eval"], ["eval", "--checkpoint"], ["recover"], ["reproduce"],
           ["video"], ["video", "--checkpoint"], ["plot", "curves"], ["plot", "recovered", "--checkpoint"],
           ["plot", "dtft", "--checkpoint"], ["export", "tensorboard", "-o", "tb", "--"],
           ["export", "csv", "-o", "csv", "--"], ["sweep", "report"], ["sweep", "status"]]


def commands(cmd=None, path=()):
    cmd = cmd or typer.main.get_command(app)
    if hasattr(cmd, "commands"):
        for name, sub in cmd.commands.items():
            yield from commands(sub, (*path, name))
    else:
        yield path, cmd


def options(cmd):
    return [p for p in cmd.params if type(p).__name__ == "TyperOption"]


def test_the_output_path_is_out_or_o_everywhere_and_retired_names_are_gone():
    for path, cmd in commands():
        for p in options(cmd):
            names = set(p.opts + p.secondary_opts)
            assert not names & RETIRED_OUTPUT_FLAGS, (path, names)
            if "--out" in names or "-o" in names:
                assert {"--out", "-o"} <= names, (path, names)


def test_each_flag_is_a_switch_everywhere_or_takes_a_value_everywhere():
    kinds = defaultdict(set)
    for path, cmd in commands():
        for p in options(cmd):
            for name in p.opts:
                kinds[name].add(bool(p.is_flag))
    assert {name for name, k in kinds.items() if len(k) > 1} == set()


def rendered_help(path) -> str:
    result = CliRunner().invoke(app, [*path, "--help"], env={"COLUMNS": "400", "TERM": "dumb"})
    assert result.exit_code == 0, result.output
    return result.output


@pytest.mark.parametrize("path", [path for path, _ in commands()], ids=" ".join)
def test_help_shows_every_default_and_no_placeholder_on_a_switch(path):
    cmd = dict(commands())[path]
    text = rendered_help(path)
    assert "<bool>" not in text
    lines = text.splitlines()
    for p in options(cmd):
        if p.is_flag or p.required or p.default in (None, [], ()) or p.hidden:
            continue
        line = next((l for l in lines if re.search(rf"{re.escape(p.opts[0])}\b", l)), "")
        block = "\n".join(lines[lines.index(line):lines.index(line) + 4]) if line else ""
        assert "[default:" in block, (path, p.opts[0], block)


@pytest.mark.parametrize("reader", READERS, ids=" ".join)
def test_a_missing_input_exits_unreadable_input_naming_it(reader, tmp_path):
    missing = str(tmp_path / "nowhere" / "run.mcap")
    result = CliRunner().invoke(app, [*reader, missing])
    assert result.exit_code == ExitCode.UNREADABLE_INPUT, (reader, result.exit_code, result.output)
    assert "does not exist" in result.output or "not a readable recording" in result.output
