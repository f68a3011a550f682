"""Monte Carlo at scale: airtight resume, corrupt-file detection, streamed combine, progress.

Every run here flies a short route (``route.duration_s``) with the unaided INS (and the PF
where a database matters), so the module runs in seconds.
"""

import json

import netCDF4
import numpy as np
import pytest
import xarray as xr

from gravfg import config
from gravfg.analysis import summary as summary_mod
from gravfg.runs import executors, montecarlo, runner, store
from gravfg.runs.store import RunDirError

EST = ["ins"]


@pytest.fixture(scope="module")
def short(paper):
    return paper.with_overrides({"route.duration_s": 120.0})


def _run(s, out, flights=3, est=EST, **kw):
    kw.setdefault("workers", 1)
    with montecarlo.run(s, flights, est, out, progress=False, **kw) as res:
        return res.load(), summary_mod.summarise(res, s, est)


def _values(ds):
    """Every per-epoch variable (wall times excluded: they are measurements)."""
    return {k: ds[k].values for k in ds.data_vars if not k.endswith("wall_s")}


def _same(a, b):
    va, vb = _values(a), _values(b)
    assert va.keys() == vb.keys()
    for k in va:
        np.testing.assert_array_equal(va[k], vb[k], err_msg=k)


def _no_walls(summary):
    s = json.loads(json.dumps(summary))
    for e in s["estimators"].values():
        e.pop("wall_s_per_flight")
    return s


def test_checksum_survives_the_round_trip(short, tmp_path):
    """A flight's checksum, computed in memory before writing, matches the file read back."""
    ds, walls = executors.compute_flight(
        executors.FlightSpec(config.to_toml(short), short.source, ("ins", "ellipse_fit")),
        0,
    )
    path = tmp_path / "flight_0000.nc"
    checksum = store.write_flight(ds, walls, path)
    assert store.check_flight(path, 0, ["ins", "ellipse_fit"]) == (checksum, None)
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file was renamed, not left


def test_resume_recomputes_only_what_is_missing_or_bad(short, tmp_path, capsys):
    """Missing, truncated, silently corrupted and half-written files are each detected,
    reported and recomputed; good files are not touched; the summary (walls aside) and
    the data equal an uninterrupted run's, and a re-run of a finished directory reproduces
    the summary exactly, walls included."""
    ref, ref_sum = _run(short, tmp_path / "ref", flights=4)
    out = tmp_path / "run"
    _run(short, out, flights=4)
    f = [out / "flights" / f"flight_{i:04d}.nc" for i in range(4)]
    mtime0 = f[0].stat().st_mtime_ns
    f[1].unlink()  # lost
    f[2].write_bytes(f[2].read_bytes()[:5000])  # truncated
    with netCDF4.Dataset(f[3], "a") as nc:  # silently corrupted: one value changed in place
        nc["ins_radial_error_m"][10] = 1.0
    (out / "flights" / ".flight_0001.nc.999.1.tmp").write_bytes(b"partial")  # killed writer
    lines = []
    res, summary = _run(short, out, flights=4, log=lines.append)
    assert f[0].stat().st_mtime_ns == mtime0
    assert any("flight 2" in s and "truncated" in s for s in lines), lines
    assert any("flight 3" in s and "corrupt" in s and "checksum" in s for s in lines), lines
    assert (out / "flights" / "flight_0003.nc.corrupt").exists()  # kept aside, not deleted
    assert not list((out / "flights").glob(".*.tmp"))
    assert sum("done in" in s for s in lines) == 3
    _same(res, ref)
    assert _no_walls(summary) == _no_walls(ref_sum)
    # a finished directory: nothing recomputed, flights.nc kept, same summary to the byte
    nc_mtime = (out / "flights.nc").stat().st_mtime_ns
    lines.clear()
    _, again = _run(short, out, flights=4, log=lines.append)
    assert lines == [] and (out / "flights.nc").stat().st_mtime_ns == nc_mtime
    assert json.dumps(again) == json.dumps(summary)


def test_refuses_another_run_unless_overwrite(short, tmp_path, monkeypatch):
    """A directory of another scenario, estimator set or gravfg version is refused with a
    message naming what differs; --overwrite discards the old flights."""
    out = tmp_path / "run"
    _run(short, out, flights=2)
    with pytest.raises(RunDirError, match="scenario differ"):
        _run(short.with_overrides({"altimeter.noise_m": 2.0}), out, flights=2)
    with pytest.raises(RunDirError, match="estimators differ"):
        _run(short, out, flights=2, est=["ins", "ellipse_fit"])
    monkeypatch.setattr(montecarlo, "__version__", "99.0")
    with pytest.raises(RunDirError, match="gravfg_version differ"):
        _run(short, out, flights=2)
    _run(short, out, flights=1, overwrite=True)
    assert sorted(p.name for p in (out / "flights").iterdir()) == ["flight_0000.nc"]
    assert json.loads((out / "run.json").read_text())["gravfg_version"] == "99.0"


def test_flight_files_know_their_run(short, tmp_path):
    """Each flight file carries its run's key: one from another scenario is recognised even
    when run.json is gone, reported and recomputed (never mixed into the summary)."""
    out, other = tmp_path / "run", tmp_path / "other"
    ref, _ = _run(short, out, flights=2)
    _run(short.with_overrides({"altimeter.noise_m": 3.0}), other, flights=2)
    (out / "run.json").unlink()
    (other / "flights" / "flight_0001.nc").replace(out / "flights" / "flight_0001.nc")
    lines = []
    res, _ = _run(short, out, flights=2, log=lines.append)
    assert any("flight 1" in s and "different run" in s for s in lines), lines
    _same(res, ref)


def test_one_run_per_directory(short, tmp_path):
    """While a run holds a directory, a second run into it is refused (not interleaved)."""
    out = tmp_path / "run"
    out.mkdir()
    held = store._lock(out)
    try:
        with pytest.raises(RunDirError, match="another gravfg run"):
            _run(short, out, flights=1)
    finally:
        held.close()
    _run(short, out, flights=1)  # released: fine


def test_streamed_combine_equals_concat(short, tmp_path):
    """flights.nc, written one flight at a time, holds what stacking the files would."""
    out = tmp_path / "run"
    res, _ = _run(short, out, flights=3, est=["ins", "ellipse_fit"])
    parts = [
        xr.open_dataset(out / "flights" / f"flight_{i:04d}.nc", decode_timedelta=False).load()
        for i in range(3)
    ]
    stacked = xr.concat([p.drop_attrs() for p in parts], dim="flight")
    for k in stacked.data_vars:
        np.testing.assert_array_equal(res[k].values, stacked[k].values, err_msg=k)
        assert res[k].dims == ("flight", "time") and res[k].dtype == stacked[k].dtype
    for e in ("ins", "ellipse_fit", "flight"):
        walls = [p.attrs[f"{e}_wall_s"] for p in parts]
        np.testing.assert_array_equal(res[f"{e}_wall_s"].values, walls)


def test_run_flight_reports_simulated_time(short):
    """run_flight's progress callback walks sensors -> each estimator -> done, and the PF
    reports its simulated time from inside its loop."""
    from gravfg.maps import default_database

    s = short.with_overrides({"route.duration_s": 200.0})
    seen = []
    runner.run_flight(s, 0, ["ins", "pf"], default_database(), progress=lambda *a: seen.append(a))
    stages = [st for st, _ in seen]
    assert stages[0] == "sensors" and stages[-1] == "done" and seen[-1][1] == 200.0
    assert stages.index("ins") < stages.index("pf")
    inner = [t for st, t in seen if st == "pf" and t > 0]
    assert inner and inner == sorted(inner) and max(inner) < 200.0


def test_isam2_progress_moves_inside_the_online_solver(short):
    """The online smoother reports the keyframe time it has reached (every 10 keyframes), so
    the flight's bar moves instead of freezing for the minute of online smoothing;
    without it, ``run_isam2`` took no ``progress`` and the bar sat at the stage start."""
    from gravfg.maps import default_database

    s = short.with_overrides({"route.duration_s": 120.0})
    seen = []
    runner.run_flight(s, 0, ["isam2"], default_database(), progress=lambda *a: seen.append(a))
    # its passes in order: the PF it runs for its priors, the IMU chain, the solve
    passes = [st for st, _ in seen if st.startswith("isam2:")]
    firsts = sorted(set(passes), key=passes.index)
    assert firsts == ["isam2:PF", "isam2:chain", "isam2:solve"], firsts
    for name in firsts:
        inner = [t for st, t in seen if st == name]
        assert inner == sorted(inner), name
    solve = [t for st, t in seen if st == "isam2:solve"]
    assert len(solve) >= 3 and solve[-1] >= 119.0  # the last keyframe, whole seconds


def test_flight_bar_is_weighted_by_measured_wall_time(monkeypatch):
    """The flight bar's position is its stages' expected wall time done: the first flight's
    from the table, the next flights' from what the finished ones measured, so the ETA of a
    flight whose online smoother costs 20 x its INS is not the simulated time left."""
    from gravfg.runs import progress as pr
    from gravfg.runs.executors import Task

    clock = [0.0]
    monkeypatch.setattr(pr.time, "perf_counter", lambda: clock[0])
    bars = pr.FlightBars(True, 2, 0, ["sensors", "ins", "isam2"], 3600.0)
    a, b = Task(spec=None, index=0, path="a"), Task(spec=None, index=1, path="b")
    table = pr.STAGE_COST_S_PER_H
    first = table["sensors"] + table["ins"] + table["isam2"]
    bars.flight(a, "sensors", 0.0)
    assert bars.slots[a].total == pytest.approx(first)
    clock[0] = 2.0
    bars.flight(a, "ins", 0.0)
    clock[0] = 3.0
    bars.flight(a, "isam2:PF", 1800.0)  # half of the PF pass
    want = table["sensors"] + table["ins"] + 0.5 * table["isam2"] * pr.PHASE_SHARE["isam2"]["PF"]
    assert bars.slots[a].n == pytest.approx(want)
    clock[0] = 4.0
    bars.flight(a, "isam2:chain", 0.0)
    clock[0] = 10.0
    bars.flight(a, "isam2:solve", 3600.0)
    clock[0] = 30.0
    bars.done(a)
    # flight b is weighted by a's walls: sensors 2, ins 1, PF 1, chain 6, solve 20 s
    bars.flight(b, "sensors", 0.0)
    assert bars.slots[b].total == pytest.approx(30.0)
    bars.flight(b, "isam2:solve", 1800.0)
    assert bars.slots[b].n == pytest.approx(2 + 1 + 1 + 6 + 10)
    bars.done(b)
    bars.close()


def test_progress_bars_and_log_lines(short, tmp_path, capsys):
    """With progress on, the flights bar and a per-flight simulated-time bar are drawn and
    one log line per flight carries its wall times and an ETA; with it off, nothing is drawn
    (the CLI's --quiet, or stderr not a terminal)."""
    lines = []
    with montecarlo.run(
        short, 2, ["ins"], tmp_path / "r", workers=1, progress=True, log=lines.append
    ):
        pass
    err = capsys.readouterr().err
    assert "flights" in err and "simulated" in err and "2/2" in err
    assert len(lines) == 2 and all("done in" in s and "ETA" in s and "ins" in s for s in lines)
    with montecarlo.run(short, 3, ["ins"], tmp_path / "r", workers=1, progress=False):
        pass
    assert capsys.readouterr().err == ""


def test_montecarlo_defaults_are_not_part_of_the_run(short, tmp_path):
    """Changing a scenario's [montecarlo] defaults (flight count, estimator list) changes no
    flight, so a finished directory resumes instead of being refused or recomputed."""
    out = tmp_path / "run"
    ref, _ = _run(short, out, flights=2)
    mtimes = [p.stat().st_mtime_ns for p in sorted((out / "flights").iterdir())]
    other = short.with_overrides({"montecarlo.flights": 50, "montecarlo.estimators": ["ins", "pf"]})
    res, _ = _run(other, out, flights=2)
    assert [p.stat().st_mtime_ns for p in sorted((out / "flights").iterdir())] == mtimes
    _same(res, ref)


def test_combine_keeps_variables_a_flight_lacks(short, tmp_path):
    """A flight file may lack a variable the others have (an estimator output that a flight
    did not produce): the combined
    file holds the union, NaN where a flight lacks it (never dropping it for every flight)."""
    out = tmp_path / "run"
    ref, _ = _run(short, out, flights=2)
    f0 = out / "flights" / "flight_0000.nc"
    with xr.open_dataset(f0) as d:
        old = d.load().drop_vars("ins_nees" if "ins_nees" in d else "ins_east_error_m")
    gone = next(n for n in ref.data_vars if n.startswith("ins_") and n not in old)
    old.to_netcdf(f0)
    ds = store.combine(out, 2).load()
    assert np.isnan(ds[gone].values[0]).all()
    np.testing.assert_array_equal(ds[gone].values[1], ref[gone].values[1])
