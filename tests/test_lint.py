"""ruff and mypy over the tree, with the settings in pyproject.toml, as part of the test command."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_tool(*args: str) -> subprocess.CompletedProcess[str]:
    """``python -m <args>`` from the repository root, with this interpreter (the test venv's tools)."""
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=900)


def test_ruff_finds_nothing():
    done = run_tool("ruff", "check", "--no-cache", "--output-format", "concise", ".")
    assert done.returncode == 0, f"ruff check found:\n{done.stdout}{done.stderr}"


def test_mypy_finds_nothing():
    # the targets and the strictness per module are pyproject.toml's [tool.mypy]; its
    # incremental cache stays in .mypy_cache, so a second run takes seconds
    done = run_tool("mypy")
    assert done.returncode == 0, f"mypy found:\n{done.stdout}{done.stderr}"
