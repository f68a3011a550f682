"""``python -m bench`` is a command like the others: ``--help`` helps, a typo is refused."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _bench(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "bench", *args], cwd=ROOT, capture_output=True, text=True,
        timeout=60,
    )  # fmt: skip


def test_help_prints_usage_and_runs_nothing():
    """``--help`` used to start the whole benchmark (about 10 minutes)."""
    out = _bench("--help")
    assert out.returncode == 0 and "usage: python -m bench" in out.stdout
    assert "| figure |" not in out.stdout


def test_unknown_option_is_refused():
    out = _bench("--quik")
    assert out.returncode == 2 and "unrecognized arguments: --quik" in out.stderr
    assert "Traceback" not in out.stderr
