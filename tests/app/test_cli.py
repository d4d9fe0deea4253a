"""The clear-study entry point: one-line errors with exit code 2, never a traceback."""

import subprocess
import sys

import pytest

from app.cli import COMMANDS, main


def test_no_arguments_prints_help_and_exits_2(capsys):
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().err


def test_unknown_command_is_one_line_exit_2(capsys):
    assert main(["no-such-command"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "no-such-command" in err


def test_help_exits_0(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "clear-study" in out


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_registered_command_exists_and_has_help(name, capsys):
    assert main([name, "--help"]) == 0
    assert name in capsys.readouterr().out


def test_bad_option_is_one_line_not_a_traceback():
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "simulate", "--no-such-option"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
