"""The public Python API: every advertised name resolves, importing is cheap, the README's
scripting example runs as printed."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

import gravfg

README = Path(__file__).resolve().parents[1] / "README.md"


def test_every_public_name_resolves():
    for name in gravfg.__all__:
        assert getattr(gravfg, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        gravfg.nope  # noqa: B018


def test_import_gravfg_loads_no_solver():
    """``import gravfg`` (and so the command line's start) does not load GTSAM, matplotlib or
    the simulator: the public API is loaded on first use."""
    code = (
        "import sys, gravfg; "
        "print(sorted(m for m in ('gtsam', 'matplotlib', 'gravfg.sim', 'gravfg.estimators') "
        "if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_readme_scripting_example_runs(tmp_path, monkeypatch):
    """The example under "Scripting with the Python API" runs unchanged and says what it
    promises: three estimators with RMS, NEES and the ratio to the bound, and a figure."""
    text = README.read_text()
    m = re.search(r"<!-- api-example -->\s*```python\n(.*?)```", text, re.S)
    assert m, "README.md: no python block after <!-- api-example -->"
    monkeypatch.chdir(tmp_path)
    out = subprocess.run(
        [sys.executable, "-c", m.group(1)], capture_output=True, text=True, cwd=tmp_path
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert [ln.split()[0] for ln in lines] == ["ins", "pf", "batch"]
    batch = lines[2].split()
    assert 0.1 < float(batch[-1]) < 5.0  # RMS / smoothing bound of a working smoother
    assert (tmp_path / "radial_error.png").stat().st_size > 10_000
