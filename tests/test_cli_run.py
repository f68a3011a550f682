"""End to end: `gravfg run` writes summary.json (docs/architecture.md), flights.nc, report.md."""

import json

import xarray as xr

from gravfg import cli


def _run(tmp_path, *extra):
    out = tmp_path / "run"
    argv = [
        "run",
        "liverpool_toulouse",
        "--estimators",
        "ins",
        "--flights",
        "2",
        "--quiet",
        "--workers",
        "1",
        "--set",
        "route.duration_s=600",
        "--out",
        str(out),
        *extra,
    ]
    assert cli.main(argv) == 0
    return out


def test_run_writes_outputs(tmp_path):
    out = _run(tmp_path)
    s = json.loads((out / "summary.json").read_text())
    assert s["scenario"] == "liverpool_toulouse" and s["flights"] == 2 and s["seed"] == 1
    assert s["duration_s"] == 600.0
    r = s["estimators"]["ins"]["radial_error_m"]
    assert set(r) == {"mean", "rms", "median", "p95", "max", "final_mean"}
    assert 0 < r["mean"] <= r["rms"] <= r["max"] and r["median"] <= r["p95"] <= r["max"]
    assert s["estimators"]["ins"]["wall_s_per_flight"] > 0
    ds = xr.open_dataset(out / "flights.nc")
    assert ds["ins_radial_error_m"].dims == ("flight", "time")
    assert ds.sizes["time"] == 601
    assert "radial_error.png" in (out / "report.md").read_text()
    assert (out / "figures" / "radial_error.png").stat().st_size > 1000


def test_resume_and_refuse(tmp_path, capsys):
    out = _run(tmp_path)
    f0 = out / "flights" / "flight_0000.nc"
    mtime = f0.stat().st_mtime_ns
    first = json.loads((out / "summary.json").read_text())
    _run(tmp_path)  # resume: nothing recomputed, same summary
    assert f0.stat().st_mtime_ns == mtime
    again = json.loads((out / "summary.json").read_text())
    first["estimators"]["ins"].pop("wall_s_per_flight")
    again["estimators"]["ins"].pop("wall_s_per_flight")
    assert first == again
    # a truncated flight file is recomputed
    (out / "flights" / "flight_0001.nc").write_bytes(b"garbage")
    _run(tmp_path)
    assert xr.open_dataset(out / "flights" / "flight_0001.nc").sizes["time"] == 601
    # a different scenario in the same directory is refused
    argv = [
        "run",
        "--estimators",
        "ins",
        "--flights",
        "1",
        "--quiet",
        "--out",
        str(out),
        "--set",
        "route.duration_s=300",
    ]
    assert cli.main(argv) == 2
    assert "different run" in capsys.readouterr().err


def test_same_seed_same_result(tmp_path):
    a = xr.open_dataset(_run(tmp_path / "a") / "flights.nc")
    b = xr.open_dataset(_run(tmp_path / "b") / "flights.nc")
    assert (a["ins_radial_error_m"].values == b["ins_radial_error_m"].values).all()


def test_bad_cli_input(capsys):
    assert cli.main(["run", "--estimators", "ins,kalman", "--flights", "1"]) == 2
    assert "kalman" in capsys.readouterr().err
    assert cli.main(["run", "--flights", "0", "--estimators", "ins"]) == 2


def test_report_rebuilds_from_flight_files(tmp_path):
    out = _run(tmp_path)
    before = json.loads((out / "summary.json").read_text())
    (out / "report.md").unlink()
    assert cli.main(["report", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text()) == before
    assert (out / "report.md").exists()
    assert cli.main(["report", str(tmp_path / "nothing")]) == 2
    # a summary.json from before the convergence figures: rebuilt with them
    assert before["estimators"]["ins"]["converged_fraction"] == 1.0  # 600 s of INS drift
    old = json.loads(json.dumps(before))
    for entry in old["estimators"].values():
        for k in ("converged_fraction", "time_to_converge_s", "time_to_converge_p90_s"):
            entry.pop(k)
    (out / "summary.json").write_text(json.dumps(old))
    assert cli.main(["report", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text()) == before


def test_summary_has_bound_and_multiples(tmp_path):
    """With map-aided estimators the summary carries the PCRB (``bound_m``) ordered as bounds
    must be, the fixed-lag ratio for iSAM2 only, and the report shows them (that the values
    are the run's own bound: tests/test_properties.py)."""
    out = tmp_path / "run"
    argv = ["run", "liverpool_toulouse", "--estimators", "ins,pf,isam2", "--flights", "1",
            "--quiet", "--workers", "1", "--set", "route.duration_s=300",
            "--out", str(out)]  # fmt: skip
    assert cli.main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    b = s["bound_m"]
    assert b["fixed_lag_s"] == 60.0
    assert 0 < b["smoothing"] <= b["fixed_lag"] <= b["filtering"]
    for name, entry in s["estimators"].items():
        assert ("rms_over_fixed_lag_bound" in entry) == (name == "isam2")
    report = (out / "report.md").read_text()
    assert "RMS / fixed-lag bound" in report and "fixed-lag smoothing (60 s" in report
