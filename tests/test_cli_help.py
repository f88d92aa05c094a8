"""Every ``endo`` command's ``--help`` ends with one example, and that example parses as the command's own
arguments."""

from __future__ import annotations

import shlex
from typing import Any

import pytest
from typer.main import get_command
from typer.testing import CliRunner

from cli.main import app


def _leaves(group: Any, path: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Any]]:
    out = []
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):  # a group (typer ships its own click)
            out += _leaves(cmd, path + (name,))
        else:
            out.append((path + (name,), cmd))
    return out


LEAVES = _leaves(get_command(app))


def test_every_pipeline_command_is_covered():
    names = {" ".join(path) for path, _ in LEAVES}
    assert {"simulate", "calib intrinsics", "calib handeye", "build-dataset", "dataset validate", "dataset info",
            "train", "eval", "demo"} <= names


@pytest.mark.parametrize("path,cmd", LEAVES, ids=[" ".join(p) for p, _ in LEAVES])
def test_help_ends_with_an_example_that_parses(path, cmd):
    result = CliRunner().invoke(app, [*path, "--help"], terminal_width=100)
    assert result.exit_code == 0, result.output
    assert cmd.epilog and cmd.epilog.startswith("Example: endo ")
    # The help text, re-wrapped or not, ends with the example.
    assert " ".join(result.output.split()).endswith(" ".join(cmd.epilog.split())), result.output
    example = shlex.split(cmd.epilog.removeprefix("Example: "))
    assert example[:1 + len(path)] == ["endo", *path]
    # The example's arguments satisfy the command's parser (required options given, types right).
    ctx = cmd.make_context(" ".join(example[:1 + len(path)]), example[1 + len(path):])
    assert ctx.params
