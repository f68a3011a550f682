"""``gravfg report`` over damaged run directories, and run directories that keep the user's files.

A report uses every flight file on disk that a resumed ``gravfg run`` would keep, and names
each one it leaves out (absent, damaged, edited, of another run); ``run``, ``sweep`` and
``sensitivity`` refuse an ``--out`` whose files are the user's own. Every command goes through
``python -m gravfg.cli`` in a fresh process, as a user types it.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from dataclasses import replace
from types import SimpleNamespace

import netCDF4
import pytest

from gravfg import cli, config
from gravfg.runs import montecarlo
from gravfg.runs.executors import FlightSpec, compute_flight
from gravfg.runs.store import write_flight

SHORT = {"route.duration_s": 60.0}
FAST = ["--estimators", "ins", "--workers", "1", "--quiet"]
SWEEP = ["sweep", *FAST, "--flights", "2", "--fix", "route.duration_s=60"]
SWEEP += ["--set", "altimeter.noise_m=1,2"]


def _gravfg(*argv, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "gravfg.cli", *map(str, argv)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=cwd,
    )


def _in_process(capsys, *argv) -> SimpleNamespace:
    """``gravfg argv`` through :func:`gravfg.cli.main` in this process, as :func:`_gravfg` gives.

    The same entry point, arguments and output as the console script; for the cases whose
    fresh-process twin is tested beside them, as a fresh process pays for loading the land
    mask of the report's track again (seconds) each time.
    """
    capsys.readouterr()
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return SimpleNamespace(returncode=code, stdout=out, stderr=err)


def _refused(proc, *words: str) -> str:
    """Exit code 2 with one ``gravfg: error:`` line naming every one of ``words``."""
    err = proc.stderr
    assert proc.returncode == 2, err
    assert "Traceback" not in err
    assert err.startswith("gravfg: error:") and err.count("\n") == 1, err
    for w in words:
        assert w in err, (w, err)
    return err


def _summary(d) -> dict:
    return json.loads((d / "summary.json").read_text())


def _flight(d, i):
    return d / "flights" / f"flight_{i:04d}.nc"


@pytest.fixture(scope="module")
def short():
    return config.load("liverpool_toulouse", SHORT)


@pytest.fixture(scope="module")
def finished(short, tmp_path_factory):
    """A finished run of 4 INS flights (its directory: copy it before changing anything)."""
    out = tmp_path_factory.mktemp("finished") / "run"
    montecarlo.run(short, 4, ["ins"], out, workers=1, progress=False).close()
    return out


@pytest.fixture
def run_dir(finished, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(finished, d)
    return d


@pytest.fixture(scope="module")
def foreign(short, tmp_path_factory):
    """Flight files gravfg wrote for other runs: flight 2 of seed 2, flight 3 with ellipse_fit."""
    root = tmp_path_factory.mktemp("foreign")
    seeded = root / "seed2"
    montecarlo.run(short.with_overrides({"seed": 2}), 3, ["ins"], seeded, workers=1).close()
    s = replace(short, montecarlo=config.MonteCarlo())
    spec = FlightSpec(config.to_toml(s), s.source, ("ins", "ellipse_fit"))
    ds, walls = compute_flight(spec, 3)
    write_flight(ds, walls, root / "flight_0003.nc")
    return {2: _flight(seeded, 2), 3: root / "flight_0003.nc"}


# --- a gap drops no flight -----------------------------------------------------------------


@pytest.mark.parametrize("gap", [0, 2, 3], ids=["start", "middle", "end"])
def test_report_over_a_gap_keeps_every_flight_on_disk(run_dir, gap, capsys):
    """A run of 4 flights with one file removed: the report used to stop at the gap (flight 2
    removed: flights 0 and 1 summarised, 2 and 3 said missing, with flight 3 on disk; flight 0
    removed: "no flight files"). Now every other flight is summarised and the gap alone named."""
    _flight(run_dir, gap).unlink()
    proc = _gravfg("report", run_dir) if gap == 2 else _in_process(capsys, "report", run_dir)
    assert proc.returncode == 0, proc.stderr
    kept = [i for i in range(4) if i != gap]
    s = _summary(run_dir)
    assert s["flight_indices"] == kept and s["missing_flights"] == [gap]
    assert s["flights"] == 3
    assert f"flights [{gap}] of the 4 asked for are missing" in proc.stderr
    assert "(3 flights)" in proc.stdout
    with netCDF4.Dataset(run_dir / "flights.nc") as nc:
        assert list(nc["flight"][:]) == kept


# --- damaged, edited and foreign flight files -----------------------------------------------


@pytest.mark.parametrize("damage", ["random", "truncated"])
def test_a_damaged_flight_file_is_named_and_left_out(run_dir, damage, capsys):
    """Random bytes (or the first 5000 bytes of the file) as flight 1: the report used to stop
    with a traceback (random) or with "check that the path exists ... choose another --out"
    (truncated). Now the file is named as damaged, treated as missing, and the report made of
    the other flights, exit code 0 as for any missing flight."""
    f = _flight(run_dir, 1)
    if damage == "random":
        f.write_bytes(bytes(range(256)) * 37)
    else:
        f.write_bytes(f.read_bytes()[:5000])
    here = damage == "truncated"  # its fresh-process twin: random
    proc = _in_process(capsys, "report", run_dir) if here else _gravfg("report", run_dir)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert f"{f}: damaged" in proc.stderr
    assert "choose another --out" not in proc.stderr
    s = _summary(run_dir)
    assert s["flight_indices"] == [0, 2, 3] and s["missing_flights"] == [1]
    assert f.exists()  # named, not moved: the next run sets it aside and recomputes it


def test_report_refuses_edited_and_foreign_flights_as_run_would(run_dir, foreign, capsys):
    """Flight 1 with an edited error (707 km, so its checksum no longer matches), flight 2 of
    another seed and flight 3 of another estimator set: the report used to summarise all of
    them (an RMS of hundreds of km), where ``gravfg run`` recomputes them. Now it applies
    run's checks and names each file left out and why."""
    with netCDF4.Dataset(_flight(run_dir, 1), "a") as nc:
        nc["ins_radial_error_m"][10] = 707e3
    for i, src in foreign.items():
        shutil.copyfile(src, _flight(run_dir, i))
    proc = _in_process(capsys, "report", run_dir)
    assert proc.returncode == 0, proc.stderr
    err = proc.stderr
    assert f"{_flight(run_dir, 1)}: corrupt (checksum" in err, err
    for i in (2, 3):
        assert f"{_flight(run_dir, i)}: from a different run" in err, err
    s = _summary(run_dir)
    assert s["flight_indices"] == [0] and s["missing_flights"] == [1, 2, 3]
    assert s["estimators"]["ins"]["radial_error_m"]["max"] < 100.0


def test_report_of_no_usable_flight_is_refused(run_dir, capsys):
    """Every flight file damaged: exit 2 naming the directory, after a line per file."""
    for i in range(4):
        _flight(run_dir, i).write_bytes(b"\x89HDF garbage")
    proc = _in_process(capsys, "report", run_dir)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.splitlines()
    assert all(f"{_flight(run_dir, i)}: damaged" in lines[i] for i in range(4)), lines
    assert lines[4].startswith("gravfg: error:") and "no usable flight file (4 refused" in lines[4]
    assert len(lines) == 5 and not (run_dir / "summary.json").exists()


# --- sweeps ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sweep_done(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "sw"
    assert cli.main([*SWEEP, "--out", str(out)]) == 0
    return out


@pytest.fixture
def sweep_dir(sweep_done, tmp_path):
    d = tmp_path / "sw"
    shutil.copytree(sweep_done, d)
    return d


def test_sweep_report_names_a_damaged_point_flight(sweep_dir, capsys):
    """Random bytes as a sweep point's flight: a traceback, now that file named and left out,
    the point's row saying which flight it lacks."""
    f = _flight(sweep_dir / "points" / "altimeter.noise_m=2", 0)
    f.write_bytes(bytes(range(256)) * 37)
    proc = _in_process(capsys, "report", sweep_dir)
    assert proc.returncode == 0, proc.stderr
    assert f"{f}: damaged" in proc.stderr
    points = json.loads((sweep_dir / "sweep.json").read_text())["points"]
    rows = {r["point"]["altimeter.noise_m"]: r for r in points}
    assert rows[2]["missing_flights"] == [0] and rows[1]["missing_flights"] == []
    assert len(rows[2]["estimators"]["ins"]["route_mean_m"]) == 1
    assert "(1 of 2 flights)" in (sweep_dir / "report.md").read_text()


def test_sweep_report_refuses_a_truncated_sweep_json(sweep_dir):
    """A truncated sweep.json: a JSONDecodeError traceback, now one line saying so and how to
    rewrite it; no point is touched."""
    p = sweep_dir / "sweep.json"
    p.write_text(p.read_text()[:40])
    _refused(_gravfg("report", sweep_dir), f"{p}: corrupt", "not readable JSON", "gravfg sweep")


def test_sweep_with_changed_settings_says_what_works(sweep_dir):
    """Another --fix into a finished sweep: the refusal suggested --overwrite, which gravfg
    sweep does not accept. Now it says what does work for a sweep."""
    err = _refused(
        _gravfg(*SWEEP, "--fix", "altimeter.bias_m=1", "--out", sweep_dir), "different run"
    )
    assert "--overwrite" not in err
    assert "delete" in err and "gravfg sweep" in err


def test_sweep_refuses_a_changed_point_before_computing_any(sweep_dir, capsys):
    """A grid grown by a point in front, into a sweep whose second point holds another run:
    every point is checked before any flight, so the new first point computes nothing."""
    (second,) = [p for p in (sweep_dir / "points").iterdir() if p.name.endswith("2")]
    meta = json.loads((second / "run.json").read_text())
    meta["scenario"]["altimeter"]["bias_m"] = 7.0
    (second / "run.json").write_text(json.dumps(meta))
    before = sorted(p.name for p in (sweep_dir / "points").iterdir())
    argv = [a if a != "altimeter.noise_m=1,2" else "altimeter.noise_m=0.5,1,2" for a in SWEEP]
    proc = _in_process(capsys, *argv, "--out", str(sweep_dir))
    _refused(proc, str(second / "run.json"), "different run")
    assert sorted(p.name for p in (sweep_dir / "points").iterdir()) == before


# --- sensitivity ----------------------------------------------------------------------------


def _scenario_file(tmp_path, name, overrides):
    s = config.load("liverpool_toulouse").with_overrides(
        {"name": name, **SHORT, "pf.particles": 20, **overrides}
    )
    p = tmp_path / f"{name}.toml"
    p.write_text(config.to_toml(s))
    return p


@pytest.fixture(scope="module")
def sens_pair(tmp_path_factory):
    root = tmp_path_factory.mktemp("pair")
    real = {"map_error.kind": "random_field", "pf.map_error": "white"}
    return _scenario_file(root, "base", {}), _scenario_file(root, "real", real)


def _sens_argv(pair, out, *extra):
    base, real = pair
    argv = ["sensitivity", real, "--baseline", base, "--flights", "1", "--workers", "1"]
    return [*argv, "--quiet", "--out", out, *extra]


@pytest.fixture(scope="module")
def sens_after(sens_pair, tmp_path_factory):
    """``gravfg sensitivity --models after``: a KeyError 'cells' traceback, now a table."""
    out = tmp_path_factory.mktemp("sens") / "after"
    proc = _gravfg(*_sens_argv(sens_pair, out, "--models", "after", "--estimators", "ins,pf"))
    return out, proc


def test_sensitivity_models_after_alone_makes_its_table(sens_after):
    out, proc = sens_after
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    s = json.loads((out / "sensitivity.json").read_text())
    ran = {r["row"]: r for r in s["rows"] if r["same_as"] is None}
    assert list(ran) == ["paper", "map"]
    for r in ran.values():  # pf with the realistic settings; the INS, blind to them, once
        assert set(r["cells_after"]) == {"pf"} and set(r["cells"]) == {"ins"}
    rep = (out / "report.md").read_text()
    assert "| row | ins (1 flight) | pf after (1 flight) |" in rep, rep
    assert "not run yet" not in rep
    assert "Models: `after` alone" in rep


def test_sensitivity_report_of_models_after_and_a_damaged_row(sens_after, tmp_path):
    """``gravfg report`` of that directory (the same KeyError), and with random bytes as a
    row's flight (a traceback): now the table, the damaged file named and its cell empty."""
    d = tmp_path / "after"
    shutil.copytree(sens_after[0], d)
    f = _flight(d / "after" / "map" / "pf", 0)
    f.write_bytes(bytes(range(256)) * 37)
    proc = _gravfg("report", d)
    assert proc.returncode == 0, proc.stderr
    assert f"{f}: damaged" in proc.stderr
    rows = {r["row"]: r for r in json.loads((d / "sensitivity.json").read_text())["rows"]}
    assert rows["map"]["cells_after"] == {} and set(rows["paper"]["cells_after"]) == {"pf"}
    assert "| map | " in (d / "report.md").read_text()


def test_sensitivity_of_estimators_without_a_position_is_refused(sens_pair, tmp_path):
    """--estimators ellipse_fit used to fly every row for an empty table; now refused up
    front, naming the estimators the table reports, nothing created."""
    out = tmp_path / "s"
    _refused(
        _gravfg(*_sens_argv(sens_pair, out, "--estimators", "ellipse_fit")),
        "ellipse_fit estimates no position",
        "ins, pf, mpf, isam2, batch",
    )
    assert not out.exists()


def test_sensitivity_with_changed_settings_says_what_works(sens_pair, sens_after, tmp_path):
    """Another --set into a sensitivity directory: the refusal suggested --overwrite, which
    gravfg sensitivity does not accept."""
    out = tmp_path / "after"
    shutil.copytree(sens_after[0], out)
    argv = _sens_argv(sens_pair, out, "--models", "after", "--estimators", "ins", "--set", "seed=5")
    held = {n: (out / n).read_bytes() for n in ("sensitivity.json", "report.md")}
    err = _refused(_gravfg(*argv), "different run", "gravfg sensitivity")
    assert "--overwrite" not in err and "delete" in err
    # refused before its plan was written: the table and report are the earlier run's
    assert {n: (out / n).read_bytes() for n in held} == held


# --- the user's own files -------------------------------------------------------------------


def _users_dir(tmp_path, name):
    d = tmp_path / "mine"
    p = d / name
    p.parent.mkdir(parents=True)
    p.write_bytes(b"the user's own\n")
    return d, p


@pytest.mark.parametrize("name", ["report.md", "summary.json", "flights.nc", "figures/a.png"])
def test_run_keeps_the_users_files(tmp_path, name):
    """--out a directory of the user's files (no run.json): run replaced them without a word;
    now it refuses naming the file, and --overwrite replaces them."""
    d, p = _users_dir(tmp_path, name)
    argv = ["run", *FAST, "--flights", "1", "--set", "route.duration_s=60", "--out", d]
    _refused(_gravfg(*argv), str(p), "not a directory of gravfg run", "--overwrite")
    assert p.read_bytes() == b"the user's own\n"
    assert [x.name for x in d.iterdir()] == [p.relative_to(d).parts[0]]  # nothing made


def test_run_overwrite_replaces_the_users_files(tmp_path, capsys):
    d, p = _users_dir(tmp_path, "report.md")
    argv = ["run", *FAST, "--flights", "1", "--set", "route.duration_s=60", "--out", d]
    proc = _in_process(capsys, *argv, "--overwrite")
    assert proc.returncode == 0, proc.stderr
    assert p.read_bytes() != b"the user's own\n" and (d / "run.json").exists()


def test_sweep_keeps_the_users_files(tmp_path):
    d, p = _users_dir(tmp_path, "report.md")
    err = _refused(_gravfg(*SWEEP, "--out", d), str(p), "not a directory of gravfg sweep")
    assert "--overwrite" not in err
    assert p.read_bytes() == b"the user's own\n" and not (d / "points").exists()


def test_sensitivity_keeps_the_users_files(sens_pair, tmp_path):
    d, p = _users_dir(tmp_path, "figures/sensitivity.png")
    argv = _sens_argv(sens_pair, d, "--estimators", "ins", "--models", "before")
    err = _refused(_gravfg(*argv), str(p), "not a directory of gravfg sensitivity")
    assert "--overwrite" not in err
    assert p.read_bytes() == b"the user's own\n" and not (d / "sensitivity.json").exists()
