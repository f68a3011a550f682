"""Sweeps: parsing, one resumable job, shared draws across points, figures."""

import json

import numpy as np
import pytest

from gravfg import cli
from gravfg.analysis import metrics
from gravfg.config import ScenarioError
from gravfg.runs.sweep import parse_sweep


def test_parse_sweep():
    g = parse_sweep(
        ["gradiometer.phase_noise_rad=0,1e-3,0.005", "pf.resampling=systematic,residual"]
    )
    assert g == {
        "gradiometer.phase_noise_rad": [0, 1e-3, 0.005],
        "pf.resampling": ["systematic", "residual"],
    }
    for bad in (["pf.particles"], ["pf.particles=1,,2"], ["particles=1,2"], []):
        with pytest.raises(ScenarioError):
            parse_sweep(bad)


def test_sweep_runs_resumes_and_shares_draws(tmp_path, capsys):
    out = tmp_path / "sw"
    argv = [
        "sweep",
        "--set",
        "gradiometer.phase_noise_rad=0,0.01",
        "--fix",
        "route.duration_s=120",
        "--flights",
        "2",
        "--estimators",
        "ins,pf",
        "--workers",
        "1",
        "--quiet",
        "--out",
        str(out),
    ]
    assert cli.main(argv) == 0
    s = json.loads((out / "sweep.json").read_text())
    assert [p["point"] for p in s["points"]] == [
        {"gradiometer.phase_noise_rad": 0},
        {"gradiometer.phase_noise_rad": 0.01},
    ]
    ins = [p["estimators"]["ins"]["route_mean_m"] for p in s["points"]]
    assert ins[0] == ins[1]  # the IMU draws do not depend on the gradiometer's phase noise
    pf0, pf1 = (p["estimators"]["pf"]["route_mean_m"] for p in s["points"])
    assert pf0 != pf1
    assert (out / "figures" / "sweep_gradiometer_phase_noise_rad.png").exists()
    f = out / "points" / "gradiometer.phase_noise_rad=0" / "flights" / "flight_0000.nc"
    mtime = f.stat().st_mtime_ns
    assert cli.main(argv) == 0  # resume: nothing recomputed
    assert f.stat().st_mtime_ns == mtime
    bad = [
        "sweep",
        "--set",
        "gradiometer.phase_noise_rad=0,-1",
        "--flights",
        "1",
        "--quiet",
        "--out",
        str(tmp_path / "x"),
    ]
    assert cli.main(bad) == 2
    assert "phase_noise_rad" in capsys.readouterr().err


def test_pooled_stats_against_numpy():
    rng = np.random.default_rng(0)
    e = np.abs(rng.normal(size=(5, 100)))
    e[1, 3] = np.nan
    s = metrics.pooled_stats(e)
    flat = e[np.isfinite(e)]
    assert s["mean"] == pytest.approx(flat.mean())
    assert s["rms"] == pytest.approx(np.sqrt((flat**2).mean()))
    assert s["p95"] == pytest.approx(np.percentile(flat, 95))
    assert s["final_mean"] == pytest.approx(e[:, -1].mean())


def test_nees_is_chi2_for_consistent_errors():
    """Errors drawn from the reported covariance give mean NEES = dof (2 % at 20,000 draws)
    and 95 % of per-run averages inside the chi-square band."""
    rng = np.random.default_rng(1)
    P = np.array([[400.0, 120.0], [120.0, 100.0]])
    L = np.linalg.cholesky(P)
    err = rng.standard_normal((20000, 2)) @ L.T
    n = metrics.nees(err, np.broadcast_to(P, (20000, 2, 2)))
    assert n.mean() == pytest.approx(2.0, rel=0.02)
    lo, hi = metrics.nees_band(2, 10)
    avg = n.reshape(2000, 10).mean(axis=1)
    assert 0.93 < np.mean((avg > lo) & (avg < hi)) < 0.97
