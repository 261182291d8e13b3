"""Conventions every command shares (docs/cli.md): ``-h``, one meaning of ``--json``,
shell completion. Commands are found by walking the application, so a new command is
held to them from its first day."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

from cli.app import app


def _commands(group, path=()):
    yield path, group
    if hasattr(group, "commands"):  # a group (typer may bring its own click)
        for name, sub in sorted(group.commands.items()):
            yield from _commands(sub, (*path, name))


ROOT = typer.main.get_command(app)
COMMANDS = list(_commands(ROOT))


@pytest.mark.parametrize("path", [p for p, _ in COMMANDS], ids=lambda p: " ".join(p) or "root")
def test_every_command_takes_dash_h(path):
    res = CliRunner().invoke(app, [*path, "-h"])
    assert res.exit_code == 0, res.output
    assert res.output.startswith("Usage:")


def test_json_is_a_flag_printing_to_stdout_on_every_command():
    with_json = []
    for path, cmd in COMMANDS:
        for p in cmd.params:
            if "--json" in getattr(p, "opts", ()):
                with_json.append(" ".join(path))
                assert getattr(p, "is_flag", False), (
                    f"{' '.join(path)}: --json must be a flag (write files with --out)"
                )
    assert len(with_json) >= 4  # config show, control analyze, store list, schedule …


def test_shell_completion_script_is_offered():
    """In a process of its own: the completion machinery reads the process's environment
    and typer's global state, which other tests in a worker may have touched."""
    import subprocess
    import sys
    from pathlib import Path

    exe = Path(sys.executable).with_name("morfeo-calib")
    # the shell named on the command line, not detected from the parent process (which
    # is `sh` under make): typer's documented switch for that
    env = {"PATH": str(exe.parent), "HOME": str(Path.home()), "LANG": "C.UTF-8",
           "_TYPER_COMPLETE_TEST_DISABLE_SHELL_DETECTION": "1"}  # fmt: skip
    res = subprocess.run([str(exe), "--show-completion", "bash"], capture_output=True,
                         text=True, env=env, timeout=120)  # fmt: skip
    assert res.returncode == 0, res.stdout + res.stderr
    assert "complete" in res.stdout
