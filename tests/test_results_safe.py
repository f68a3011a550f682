"""Results are never lost or silently misdescribed.

Each refusal: exit code 2, a message naming the path and what to do, no traceback, and the
files the user did not ask to change are byte-identical afterwards.
"""

import hashlib
import json

from gravfg import cli
from gravfg.runs import outputs, store

SHORT = ["--set", "route.duration_s=60", "--quiet"]


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _hashes(root):
    return {str(p.relative_to(root)): _sha(p) for p in sorted(root.rglob("*")) if p.is_file()}


def _run(out, *extra):
    argv = ["run", "liverpool_toulouse", "--estimators", "ins", "--flights", "1"]
    return cli.main([*argv, "--workers", "1", *SHORT, "--out", str(out), *extra])


def _refused(capsys, rc, *names):
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    for n in names:
        assert str(n) in err, err
    return err


def test_simulate_refuses_an_existing_log(tmp_path, capsys):
    log = tmp_path / "recorded.nc"
    log.write_bytes(b"a recorded flight")
    before = _sha(log)
    rc = cli.main(["simulate", "liverpool_toulouse", *SHORT, "--out", str(log)])
    _refused(capsys, rc, log, "--overwrite")
    assert _sha(log) == before
    # the CSV variant: an existing table next to a new header is refused too
    table = tmp_path / "rec.imu.csv"
    table.write_text("time\n")
    rc = cli.main(["simulate", "liverpool_toulouse", *SHORT, "--out", str(tmp_path / "rec.toml")])
    _refused(capsys, rc, table)
    assert table.read_text() == "time\n" and not (tmp_path / "rec.toml").exists()
    # an explicit --overwrite replaces it
    argv = ["simulate", "liverpool_toulouse", *SHORT, "--out", str(log), "--overwrite"]
    assert cli.main(argv) == 0
    assert _sha(log) != before


def test_smooth_refuses_a_used_directory(tmp_path, capsys):
    log = tmp_path / "f.nc"
    assert cli.main(["simulate", "liverpool_toulouse", *SHORT, "--out", str(log)]) == 0
    out = tmp_path / "smoothed"
    smooth = ["smooth", str(log), "--estimators", "ins", "--quiet", "--out", str(out)]
    assert cli.main(smooth) == 0
    before = _hashes(out)
    _refused(capsys, cli.main(smooth), out, "--overwrite")
    assert _hashes(out) == before
    assert cli.main([*smooth, "--overwrite"]) == 0
    # a gravfg run directory is never smoothed into, --overwrite or not
    run = tmp_path / "run"
    assert _run(run) == 0
    held = _hashes(run)
    rc = cli.main(["smooth", str(log), "--estimators", "ins", "--quiet", "--out", str(run),
                   "--overwrite"])  # fmt: skip
    _refused(capsys, rc, run / "run.json")
    assert _hashes(run) == held
    # nor does a run or a sweep write into a smoothing's directory
    held = _hashes(out)
    _refused(capsys, _run(out), out / "log_report.json", "another --out")
    sweep = ["sweep", "--set", "gradiometer.phase_noise_rad=0.001", "--fix", "route.duration_s=60"]
    rc = cli.main([*sweep, "--estimators", "ins", "--flights", "1", "--quiet", "--out", str(out)])
    _refused(capsys, rc, out / "log_report.json")
    assert _hashes(out) == held


def test_sweep_refuses_a_run_directory_and_run_a_sweep_directory(tmp_path, capsys):
    run = tmp_path / "run"
    assert _run(run) == 0
    held = _hashes(run)
    sweep = ["sweep", "liverpool_toulouse", "--set", "gradiometer.phase_noise_rad=0.001,0.002"]
    sweep += ["--fix", "route.duration_s=60", "--flights", "1", "--estimators", "ins"]
    sweep += ["--workers", "1", "--quiet"]
    _refused(capsys, cli.main([*sweep, "--out", str(run)]), run / "run.json", "another --out")
    assert _hashes(run) == held  # report.md not replaced
    assert _run(run) == 0 and "up to date" not in capsys.readouterr().err

    sw = tmp_path / "sweep"
    assert cli.main([*sweep, "--out", str(sw)]) == 0
    held = _hashes(sw)
    _refused(capsys, _run(sw), sw / "sweep.json", "another --out")
    _refused(capsys, _run(sw, "--overwrite"), sw / "sweep.json")
    assert _hashes(sw) == held and not (sw / "run.json").exists()


def test_run_and_sweep_refuse_a_sensitivity_directory(tmp_path, capsys):
    """A sensitivity directory (sensitivity.json, rows/) is not a run's or a sweep's: before,
    store.refuse_foreign_dir did not know it and run would have written over its report."""
    sens = tmp_path / "sens"
    (sens / "rows").mkdir(parents=True)
    (sens / "sensitivity.json").write_text("{}")
    (sens / "report.md").write_text("the sensitivity table\n")
    held = _hashes(sens)
    _refused(capsys, _run(sens), sens / "sensitivity.json", "another --out")
    sweep = ["sweep", "liverpool_toulouse", "--set", "gradiometer.phase_noise_rad=0.001,0.002"]
    sweep += ["--fix", "route.duration_s=60", "--flights", "1", "--estimators", "ins"]
    sweep += ["--workers", "1", "--quiet", "--out", str(sens)]
    _refused(capsys, cli.main(sweep), sens / "sensitivity.json")
    assert _hashes(sens) == held


def test_lock_is_held_while_the_outputs_are_written(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    seen = []
    original = outputs.write_outputs

    def probe(where, *args, **kwargs):
        try:  # a second run trying the directory now
            store._lock(where).close()
            seen.append("free")
        except store.RunDirError:
            seen.append("held")
        return original(where, *args, **kwargs)

    monkeypatch.setattr(outputs, "write_outputs", probe)
    assert _run(out) == 0
    assert seen == ["held"]
    # and summary.json is written while it is held too
    written = []
    real = store.write_text_atomic

    def probe_write(path, text):
        try:
            store._lock(out).close()
            written.append((path.name, "free"))
        except store.RunDirError:
            written.append((path.name, "held"))
        real(path, text)

    monkeypatch.setattr(store, "write_text_atomic", probe_write)
    (out / "summary.json").unlink()
    assert _run(out) == 0
    assert ("summary.json", "held") in written and all(w == "held" for _, w in written)


def test_garbage_summary_is_recomputed_not_trusted(tmp_path, capsys):
    out = tmp_path / "run"
    assert _run(out) == 0
    flights = _sha(out / "flights" / "flight_0000.nc")
    good = json.loads((out / "summary.json").read_text())
    (out / "summary.json").write_text("{not json")
    capsys.readouterr()
    assert _run(out) == 0
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert (
        json.loads((out / "summary.json").read_text())["estimators"].keys()
        == good["estimators"].keys()
    )
    assert _sha(out / "flights" / "flight_0000.nc") == flights
    # a report replaced by another command is not "up to date" either
    loud = ["run", "liverpool_toulouse", "--estimators", "ins", "--flights", "1", "--workers"]
    loud += ["1", "--set", "route.duration_s=60", "--out", str(out)]
    (out / "report.md").write_text("something else\n")
    assert cli.main(loud) == 0
    assert "up to date" not in capsys.readouterr().err
    assert (out / "report.md").read_text() != "something else\n"
    # an untouched directory is up to date (nothing rewritten)
    summary = _sha(out / "summary.json")
    assert cli.main(loud) == 0
    assert "up to date" in capsys.readouterr().err and _sha(out / "summary.json") == summary


def test_corrupt_run_json_is_reported_as_corrupt_with_a_safe_remedy(tmp_path, capsys):
    out = tmp_path / "run"
    assert _run(out) == 0
    meta = out / "run.json"
    meta.write_text('{"gravfg_version": "0.')  # truncated
    flight = out / "flights" / "flight_0000.nc"
    held = _hashes(out / "flights") | {"run.json": _sha(meta)}
    for extra in ([], ["--overwrite"]):
        err = _refused(capsys, _run(out, *extra), meta, "corrupt", "mv ")
        assert "different run" not in err and "or --overwrite" not in err
        assert _hashes(out / "flights") | {"run.json": _sha(meta)} == held
    # the advice works: move it aside, run again, the flight is kept (not recomputed)
    mtime = flight.stat().st_mtime_ns
    meta.rename(meta.with_name("run.json.corrupt"))
    assert _run(out) == 0
    assert flight.stat().st_mtime_ns == mtime and _sha(flight) == held["flight_0000.nc"]
    # gravfg report says the same of a corrupt run.json
    meta.write_text("[]")
    _refused(capsys, cli.main(["report", str(out)]), meta, "corrupt")


def test_summary_names_the_flights_held_and_missing(tmp_path, capsys):
    out = tmp_path / "run"
    assert _run(out, "--flights", "3") == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["flights"] == 3 and s["flight_indices"] == [0, 1, 2] and s["missing_flights"] == []
    (out / "flights" / "flight_0002.nc").unlink()
    assert cli.main(["report", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["flights"] == 2 and s["flight_indices"] == [0, 1] and s["missing_flights"] == [2]
    assert "[2]" in capsys.readouterr().err
    # a run then sees a summary not of its flights: recomputes flight 2 and the outputs
    assert _run(out, "--flights", "3") == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["flight_indices"] == [0, 1, 2] and s["missing_flights"] == []


def test_a_second_process_is_kept_out_while_outputs_are_written(tmp_path, capsys):
    """Two processes: while the first writes summary.json and report.md, a second run of the
    same directory is refused (exit 2), and the first's outputs come out complete."""
    import subprocess
    import sys
    import time

    out, marker = tmp_path / "run", tmp_path / "writing"
    code = f"""
import pathlib, sys, time
from gravfg import cli
from gravfg.runs import outputs
real = outputs.write_outputs
def slow(*a, **k):
    pathlib.Path({str(marker)!r}).touch()
    time.sleep(4)
    return real(*a, **k)
outputs.write_outputs = slow
sys.exit(cli.main(sys.argv[1:]))
"""
    argv = ["run", "liverpool_toulouse", "--estimators", "ins", "--flights", "1"]
    argv += ["--workers", "1", *SHORT, "--out", str(out)]
    first = subprocess.Popen([sys.executable, "-c", code, *argv], stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not marker.exists():
            assert first.poll() is None, first.stderr.read().decode()
            assert time.monotonic() < deadline
            time.sleep(0.05)
        _refused(capsys, cli.main(argv), out, "another gravfg run")
    finally:
        rc = first.wait(timeout=120)
    assert rc == 0, first.stderr.read().decode()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["flight_indices"] == [0] and (out / "report.md").exists()


def test_run_json_written_before_a_key_existed_resumes(tmp_path, capsys):
    """A run.json without a key the schema gained later (e.g. map_error.commission_rms_mGal)
    holds that key's default, the behaviour before it existed: the run resumes (no flight
    recomputed) instead of being "a different run"; asking for another value is still one."""
    import json

    out = tmp_path / "run"
    assert _run(out) == 0
    meta = json.loads((out / "run.json").read_text())
    del meta["scenario"]["map_error"]["commission_rms_mGal"]
    del meta["scenario"]["world"]
    (out / "run.json").write_text(json.dumps(meta))
    flights = {p.name: p.stat().st_mtime_ns for p in (out / "flights").iterdir()}
    capsys.readouterr()
    assert _run(out) == 0, capsys.readouterr().err
    assert {p.name: p.stat().st_mtime_ns for p in (out / "flights").iterdir()} == flights
    rc = _run(out, "--set", "map_error.commission_rms_mGal=5")
    _refused(capsys, rc, "map_error.commission_rms_mGal: 3.0 -> 5.0", "different run")


def test_flights_written_before_a_key_existed_are_kept(tmp_path, capsys):
    """The flight files of a run carry its run key (a digest of the full scenario): when the
    schema gains a key at its default, the same run's key changes. run.json records the key
    its flights were written with, so a resumed run keeps them (before: every flight was
    "from a different run" and recomputed); a flight of another run is still refused."""
    import json

    import xarray as xr

    out = tmp_path / "run"
    assert _run(out) == 0
    meta = json.loads((out / "run.json").read_text())
    old_key = "0" * 64  # as if written by the gravfg before the key existed
    del meta["scenario"]["map_error"]["commission_rms_mGal"]
    meta["run_key"] = old_key
    (out / "run.json").write_text(json.dumps(meta))
    f = out / "flights" / "flight_0000.nc"
    with xr.open_dataset(f) as ds:
        ds = ds.load()
    ds.attrs["run_key"] = old_key
    from gravfg.runs.store import flight_checksum

    ds.attrs["checksum"] = flight_checksum(ds)
    ds.to_netcdf(f)
    mtime = f.stat().st_mtime_ns
    capsys.readouterr()
    assert _run(out) == 0
    err = capsys.readouterr().err
    assert "recomputing" not in err and f.stat().st_mtime_ns == mtime, err
    meta = json.loads((out / "run.json").read_text())
    assert meta["accepted_run_keys"] == [old_key] and meta["run_key"] != old_key
    assert _run(out) == 0 and f.stat().st_mtime_ns == mtime  # and again, from the new run.json
