"""One filter per flight: the smoothers' priors are the flight's PF (MPF) estimator's run.

Each estimator keeps its own random stream (gravfg.estimators.smoother.priors), so no
estimator's output depends on which others run or in what order.
"""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest
import xarray as xr

from gravfg.estimators import smoother
from gravfg.estimators.mpf import run_mpf
from gravfg.estimators.pf import run_pf
from gravfg.estimators.registry import run_estimators
from gravfg.estimators.smoother import priors
from gravfg.runs import runner
from gravfg.streams import flight_streams

#: Measured times of the machine, not results of the computation.
_TIMINGS = ("update_ms", "marginalise_ms", "wall_s")


@pytest.fixture(scope="module")
def flight(paper, db):
    """120 s of the paper's flight (two priors), 200 particles: scenario, sensor data, map."""
    s = paper.with_overrides({"route.duration_s": 120.0, "pf.particles": 200, "mpf.particles": 200})
    _, data = runner.simulate_flight(s, 0, db)
    return s, data, db


def _fresh() -> None:
    """Forget the cached filter run and priors: each flight below starts from nothing."""
    priors._LAST_RUN.clear()
    priors._LAST_PRIORS.clear()


def _run(flight, names: list[str]) -> dict:
    s, data, db = flight
    _fresh()
    return {k: e for k, (e, _) in run_estimators(s, data, names, db).items()}


def _assert_same(a, b) -> None:
    for f in ("t", "lla", "cov_ne", "dgz_dz"):
        assert np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True), f
    assert set(a.extra) == set(b.extra)
    for k in a.extra:
        if k not in _TIMINGS:
            assert np.array_equal(a.extra[k], b.extra[k], equal_nan=True), k


def test_no_estimator_depends_on_which_others_run_or_their_order(flight):
    """isam2 alone, after the PF and before it; batch alone and after both: the same arrays.
    The PF's estimate, whether it collected the smoothers' clouds or not, is bit for bit
    the plain PF's on the flight's ``pf`` stream."""
    s, data, db = flight
    plain_pf = run_pf(s, data, db, flight_streams(s.seed, 0)["pf"])
    alone = _run(flight, ["isam2"])["isam2"]
    after = _run(flight, ["pf", "isam2"])
    before = _run(flight, ["isam2", "pf"])
    both = _run(flight, ["pf", "isam2", "batch"])
    batch = _run(flight, ["batch"])["batch"]
    pf_alone = _run(flight, ["pf"])["pf"]
    for run in (after, before, both):
        _assert_same(run["isam2"], alone)
        _assert_same(run["pf"], plain_pf)
    _assert_same(pf_alone, plain_pf)
    _assert_same(both["batch"], batch)


def _fail(*a, **kw):
    """A batch solve that fails: the smoother then returns its PF's solution."""
    raise smoother.SmootherError("solver failed on purpose")


def test_the_smoothers_priors_are_the_flights_pf_run(flight, monkeypatch):
    """In a flight of the PF and both smoothers the filter runs once, and its estimate is the
    PF estimator's: a smoother whose solver fails falls back to exactly the PF's solution."""
    s, data, db = flight
    calls = []
    run = priors.PRIOR_SOURCES["pf"]

    def counted(*a, **kw):
        calls.append(kw)
        return run(*a, **kw)

    monkeypatch.setitem(priors.PRIOR_SOURCES, "pf", counted)
    monkeypatch.setattr(smoother, "solve_batch", _fail)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = _run(flight, ["pf", "isam2", "batch"])
    assert len(calls) == 1
    assert np.array_equal(out["batch"].lla, out["pf"].lla)
    assert np.array_equal(out["batch"].cov_ne, out["pf"].cov_ne)
    # the smoother alone runs the same filter itself
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        alone = _run(flight, ["batch"])["batch"]
    assert len(calls) == 2
    assert np.array_equal(alone.lla, out["pf"].lla)


def test_mpf_priors_are_the_flights_mpf_run(flight, monkeypatch):
    """Under ``smoother.prior_source = "mpf"`` the priors are the flight's MPF estimator's run
    (on the ``mpf`` stream), which stays bit for bit the plain MPF's; the PF runs apart."""
    s, data, db = flight
    s = s.with_overrides({"smoother.prior_source": "mpf"})
    plain = run_mpf(s, data, db, flight_streams(s.seed, 0)["mpf"])
    monkeypatch.setattr(smoother, "solve_batch", _fail)
    _fresh()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = {k: e for k, (e, _) in run_estimators(s, data, ["mpf", "batch"], db).items()}
    _assert_same(out["mpf"], plain)
    assert np.array_equal(out["batch"].lla, plain.lla)


def test_direct_callers_keep_the_smoothers_own_stream(flight):
    """``run_batch(scenario, data, database, rng)`` without ``filter_rng``: the filter on the
    first child of ``split_rng(rng)``, as the priors always were for direct callers; with
    ``filter_rng`` the given stream, which is not advanced."""
    s, data, db = flight
    rng = np.random.default_rng(3)
    _fresh()
    own = priors.pf_priors(s, data, db, rng)
    ref = run_pf(s, data, db, priors.split_rng(rng)[0])
    assert np.array_equal(own.estimate.lla, ref.lla)
    f = flight_streams(s.seed, 0)["pf"]
    state = repr(f.bit_generator.state)
    given = priors.pf_priors(s, data, db, rng, filter_rng=f)
    assert repr(f.bit_generator.state) == state
    assert np.array_equal(given.estimate.lla, run_pf(s, data, db, f).lla)
    with pytest.raises(TypeError, match="filter_rng = 7: expected a numpy.random.Generator"):
        smoother.run_batch(s, data, db, rng, filter_rng=7)


def test_gravfg_run_gives_each_estimator_its_result_alone(flight, tmp_path):
    """``gravfg run --estimators pf,isam2`` (one PF run serves both): each estimator's errors
    are those of a flight where it runs alone."""
    s, _, db = flight
    out = tmp_path / "run"
    argv = ["run", "liverpool_toulouse", "--estimators", "pf,isam2", "--flights", "1",
            "--quiet", "--workers", "1", "--out", str(out), "--set", "route.duration_s=120",
            "--set", "pf.particles=200"]  # fmt: skip
    r = subprocess.run([sys.executable, "-m", "gravfg.cli", *argv], capture_output=True,
                       text=True, timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr
    both = xr.open_dataset(out / "flights.nc")
    for name in ("isam2", "pf"):
        _fresh()
        one = runner.run_flight(s, 0, [name], db)
        keys = [k for k in one.data_vars
                if k.startswith(f"{name}_") and not k.endswith(_TIMINGS)]  # fmt: skip
        assert keys
        for k in keys:
            assert np.array_equal(both[k].values[0], one[k].values, equal_nan=True), k
