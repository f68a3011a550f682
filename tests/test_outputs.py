"""One summary schema for run, smooth and sweep; the true gradient under a map error; one rule.

Each test here failed on the tree before the restructure (6c4d303), where the report computed
the bound, `compare` read the "true" gradient from the navigation map and the "needs a map"
rule had six spellings.
"""

from __future__ import annotations

import ast
import dataclasses
import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from gravfg import config
from gravfg.estimators.registry import NEEDS_MAP, needs_map
from gravfg.logs import flight_groups, read_log, write_log
from gravfg.logs.smooth import smooth
from gravfg.runs import montecarlo, outputs, runner
from gravfg.sim.maperror import truth_field

SHORT = {"route.duration_s": 120, "pf.particles": 50}
FLIGHT = 0


@pytest.fixture(scope="module")
def short():
    return config.load("liverpool_toulouse", SHORT)


def _log(tmp_path, scen, truth, data):
    p = tmp_path / "flight.nc"
    write_log(p, flight_groups(scen, data, flight_index=FLIGHT, truth=truth))
    return read_log(p)


def test_gradient_truth_is_the_field_the_shots_measured(tmp_path, db):
    """Under [map_error] the true gradient (truth_dgz_E and the reference of every
    *_dgz_error_E) is the world's field the shots were simulated on, in run and smooth alike;
    the gradiometer's own bias stays in the estimators' errors (it is not gravity)."""
    s = config.load(
        "liverpool_toulouse",
        {**SHORT, "map_error.kind": "random_field", "map_error.amplitude_E": 5.0,
         "map_error.gradiometer_bias_E": 2.0},
    )  # fmt: skip
    truth, data = runner.simulate_flight(s, FLIGHT, db)
    lat, lon, h = truth.lla.T
    world = truth_field(s, db, truth, instrument=False).evaluate(lat, lon, h).dgz_dz / 1e-9
    measured = truth_field(s, db, truth).evaluate(lat, lon, h).dgz_dz / 1e-9
    nav = db.evaluate(lat, lon, h).dgz_dz / 1e-9
    assert np.abs(world - nav).max() > 0.5  # the world differs from the map
    np.testing.assert_allclose(measured - world, 2.0, atol=1e-9)  # the bias is the instrument's
    est = ["ins", "ellipse_fit"]
    ds = runner.run_flight(s, FLIGHT, est, db)
    np.testing.assert_allclose(ds["truth_dgz_E"].values, world, rtol=0, atol=1e-6)
    # the ellipse fit sees the world plus its bias: its mean error is the 2 E bias, not the
    # (larger, varying) map error
    err = ds["ellipse_fit_dgz_error_E"].values
    assert abs(np.nanmean(err) - 2.0) < 1.0
    res = smooth(_log(tmp_path, s, truth, data), est, db).results.isel(flight=0)
    np.testing.assert_allclose(res["truth_dgz_E"].values, world, rtol=0, atol=1e-6)
    for e in est:
        np.testing.assert_allclose(res[f"{e}_dgz_error_E"].values,
                                   ds[f"{e}_dgz_error_E"].values, atol=1e-9,
                                   equal_nan=True)  # fmt: skip


def test_run_smooth_and_sweep_point_write_one_summary_schema(tmp_path, short, db):
    """summary.json of gravfg run, of gravfg smooth and of a sweep point: the same keys, with
    the bound and each estimator's RMS as a multiple of it, and the same bound values (the
    run's from the scenario's route, smooth's from the log's own truth)."""
    est = ["ins", "ellipse_fit"]
    out = tmp_path / "run"
    res = montecarlo.run(short, 1, est, out, workers=1, progress=False)
    run_summary, _ = outputs.analyse(res, short, est, db)
    truth, data = runner.simulate_flight(short, FLIGHT, db)
    sm = smooth(_log(tmp_path, short, truth, data), est, db).summary

    from gravfg.runs.sweep import run_sweep

    run_sweep(short, {"altimeter.noise_m": [1.0]}, 1, est, tmp_path / "sweep", workers=1,
              progress=False)  # fmt: skip
    point = json.loads(next((tmp_path / "sweep" / "points").glob("*/summary.json")).read_text())

    def keys(s):
        return sorted(s), {e: sorted(v) for e, v in s["estimators"].items()}

    assert keys(sm) == keys(run_summary) == keys(point)
    for s in (run_summary, sm, point):
        b = s["bound_m"]
        assert set(b) == {"filtering", "smoothing"}
        assert b["filtering"] == pytest.approx(run_summary["bound_m"]["filtering"], rel=1e-9)
        assert b["smoothing"] < b["filtering"]
        for entry in s["estimators"].values():
            rms = entry["radial_error_m"]["rms"]
            assert entry["rms_over_filtering_bound"] == pytest.approx(rms / b["filtering"])
            assert entry["rms_over_smoothing_bound"] == pytest.approx(rms / b["smoothing"])
    sweep = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert sweep["points"][0]["bound_m"] == point["bound_m"]


def test_ins_only_runs_have_no_bound(tmp_path, short):
    """Without an estimator that uses the map there is no bound (and no map is loaded)."""
    res = montecarlo.run(short, 1, ["ins"], tmp_path / "run", workers=1, progress=False)
    summary, bound = outputs.analyse(res, short, ["ins"], outputs.map_database(short, ["ins"]))
    assert bound is None and "bound_m" not in summary


def test_smoothers_on_a_log_with_missing_altimeter_readings_warn_of_nothing(tmp_path, short, db):
    """The smoothers skip missing altimeter readings (no factor): no stale warning that they
    fall back to the PF, and indeed no fallback."""
    truth, data = runner.simulate_flight(short, FLIGHT, db)
    alt = np.array(data.alt_h, float)
    alt[[10, 50]] = np.nan
    log = _log(tmp_path, short, truth, dataclasses.replace(data, alt_h=alt))
    assert np.isnan(log.data.alt_h).sum() == 2
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = smooth(log, ["batch"], db)
    msgs = [str(w.message) for w in caught]
    assert not [m for m in msgs if "altimeter" in m], msgs
    assert np.all(res.estimates["batch"][0].extra["fallback"] == 0)


def test_needs_a_map_is_one_rule_spelled_once():
    """needs_map is the only spelling of "which estimators need the database": no comparison
    with ["ins"] and no set difference with {"ins"} anywhere in the package."""
    assert not needs_map([]) and not needs_map(["ins"]) and not needs_map(("ins",))
    assert all(needs_map(["ins", e]) for e in NEEDS_MAP)
    assert NEEDS_MAP == set(config.ESTIMATORS) - {"ins"}
    root = Path(config.__file__).parent
    bad = []
    for path in root.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            text = ast.unparse(node) if isinstance(node, (ast.Compare, ast.BinOp)) else ""
            if "['ins']" in text or "{'ins'}" in text:
                bad.append(f"{path.relative_to(root)}:{node.lineno}: {text}")
    assert not bad, bad
