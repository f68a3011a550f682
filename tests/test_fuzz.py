"""Fuzz-and-fault suite: the classes of bad input, tried systematically.

For every input below the contract is the same: ``gravfg`` exits 0 (success) or 2 (an error
line for the user), never prints a Python traceback (nor lets an exception escape
``cli.main``), and changes no file the user did not name as ``--out`` (every file under the
sandbox is hashed before and after). Three families:

1. scenario values: every key of every section of ``gravfg.config`` set to hostile values
   through ``gravfg validate --set``; a few accepted ones are then run, since validate promises
   that what it accepts runs (item 1);
2. log corruptions: one variable of one group of a short simulated log corrupted, then
   ``gravfg smooth LOG --check``, which must not touch the log;
3. every subcommand with hostile paths (``--out`` a file, a directory inside a file, spaces
   and unicode; a scenario that is a directory, missing, empty or binary; ...).

Hypothesis runs with ``database=None`` so that a found example does not poison later runs.
Cases that fail on today's code are marked ``xfail(strict=True)`` one by one, so the suite
turns red the day they are fixed (then remove the mark).
"""

import contextlib
import dataclasses
import hashlib
import io
import os
import random
import traceback
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, note, settings
from hypothesis import strategies as st

from gravfg import cli, config

FIELDS = [(sec, f.name) for sec, cls in config.SECTIONS.items() for f in dataclasses.fields(cls)]
RUN_ARGS = ["--estimators", "ins", "--flights", "1", "--workers", "1", "--quiet"]
PACKAGE_DATA = [Path(config.__file__).parent / d for d in ("scenarios", "maps/data")]


# ------------------------------------------------------------------ helpers


def _call(argv: list[str]) -> tuple[int | None, str]:
    """Run ``gravfg ARGV`` in process: (exit code, stdout + stderr, with the traceback of an
    exception that escaped ``cli.main`` appended, code None then)."""
    out, err = io.StringIO(), io.StringIO()
    code = None
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main([str(a) for a in argv])
        except BaseException:  # noqa: BLE001 - a traceback is what we look for
            err.write(traceback.format_exc())
    return code, out.getvalue() + err.getvalue()


def _last_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def _tree(root: Path) -> dict[str, str]:
    """sha256 of every file under ROOT (symlinks not followed), by relative path."""
    hashes = {}
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if d != "__pycache__"]
        for name in filenames:
            p = Path(dirpath) / name
            try:
                hashes[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
            except OSError:
                hashes[str(p.relative_to(root))] = "<unreadable>"
    return hashes


def _changed(before: dict, after: dict) -> set[str]:
    return {k for k in before.keys() | after.keys() if before.get(k) != after.get(k)}


def _allowed(path: str, outs: list[str]) -> bool:
    return any(path == o or path.startswith(o.rstrip("/") + "/") for o in outs)


def _check(argv, root: Path, outs=(), codes=(0, 2)) -> int:
    """Run ARGV with cwd ROOT; assert the contract; return the exit code."""
    before = _tree(root)
    cwd = os.getcwd()
    os.chdir(root)
    try:
        code, text = _call(argv)
    finally:
        os.chdir(cwd)
    after = _tree(root)
    shown = " ".join(map(str, argv))
    assert "Traceback" not in text, f"gravfg {shown}: {_last_line(text)}\n{text[-3000:]}"
    assert code in codes, f"gravfg {shown}: exit {code}\n{text[-2000:]}"
    bad = {p for p in _changed(before, after) if not _allowed(p, list(outs))}
    assert not bad, f"gravfg {shown} changed files it was not asked to: {sorted(bad)}"
    return code


@pytest.fixture(scope="module", autouse=True)
def _package_untouched():
    """No input of this suite changes the package's data files (scenarios, map data)."""
    before = [_tree(d) for d in PACKAGE_DATA]
    yield
    assert [_changed(b, _tree(d)) for b, d in zip(before, PACKAGE_DATA, strict=True)] == [set()] * 2


# ------------------------------------------------------------------ 1. scenario values

HOSTILE_TOML = [
    "nan", "inf", "-inf", "+inf", "-nan", "0", "0.0", "-0.0", "-1", "-1.5", "1e308", "-1e308",
    "1e-320", "99999999999999999999", "-99999999999999999999", "9223372036854775807",
    "340282366920938463463374607431768211456", '""', '" "', '"a/b"', '"../../escape"',
    '"/dev/null/x"', '"C:\\\\x"', "[]", "[1, 2]", '["a", "b"]', "[[]]", '[""]', '["ins"]',
    "true", "false", "{}", "{a = 1}", "1", "2", "10", "0.5", "1e9", "1e-9", "1979-05-27",
    '["pf", "pf"]', '["ins", "ins"]', "100000000", "18446744073709551616", "[[48.5, 0.0, 5000.0]]",
]  # fmt: skip
hostile_values = st.one_of(
    st.sampled_from(HOSTILE_TOML),
    st.floats().map(repr),
    st.integers(-(10**25), 10**25).map(str),
)


@settings(
    deadline=None,
    max_examples=150,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(st.sampled_from(FIELDS), hostile_values)
def test_validate_hostile_scenario_values(tmp_path_factory, field, value):
    """`gravfg validate liverpool_toulouse --set SECTION.KEY=VALUE`: exit 0 or 2, no traceback,
    no file written."""
    root = tmp_path_factory.mktemp("v")
    sec, key = field
    _check(["validate", "liverpool_toulouse", "--set", f"{sec}.{key}={value}"], root)


def _accepted_sample(n: int = 3, seed: int = 13) -> list[tuple[str, str]]:
    """N (key, value) pairs drawn deterministically from the hostile values that validate
    accepts for a 30 s route (keys the run command line sets itself left out)."""
    rng = random.Random(seed)
    skip = {("route", "duration_s"), ("montecarlo", "flights"), ("montecarlo", "estimators")}
    pool = [(f"{s}.{k}", v) for s, k in FIELDS if (s, k) not in skip for v in HOSTILE_TOML]
    rng.shuffle(pool)
    found = []
    for key, value in pool:
        code, _ = _call(
            ["validate", "liverpool_toulouse", "--set", f"{key}={value}"]
            + ["--set", "route.duration_s=30"]
        )
        if code == 0:
            found.append((key, value))
            if len(found) == n:
                break
    return found


@pytest.fixture(scope="module")
def accepted():
    return _accepted_sample()


@pytest.mark.parametrize("i", range(3))
def test_what_validate_accepts_runs(tmp_path, accepted, i):
    """Item 1's promise: a hostile value validate accepts runs to the end (ins, one flight)."""
    key, value = accepted[i]
    out = tmp_path / "out"
    _check(
        ["run", "liverpool_toulouse", "--set", f"{key}={value}", "--set", "route.duration_s=30"]
        + RUN_ARGS
        + ["--out", out],
        tmp_path,
        outs=["out"],
        codes=(0,),
    )


# ------------------------------------------------------------------ 2. log corruptions


@pytest.fixture(scope="module")
def clean_log(tmp_path_factory):
    """One short (60 s) simulated log's groups, and its file."""
    from gravfg.logs import flight_groups, write_log
    from gravfg.maps import default_database
    from gravfg.runs import runner

    s = config.load("liverpool_toulouse", {"route.duration_s": 60})
    truth, data = runner.simulate_flight(s, 0, default_database())
    groups = flight_groups(s, data, flight_index=0, truth=truth)
    path = write_log(tmp_path_factory.mktemp("log") / "clean.nc", groups)
    return groups, Path(path)


KINDS = ["nan", "inf", "-inf", "huge", "negative_time", "shuffled_time", "truncate", "units",
         "missing", "file_truncated"]  # fmt: skip


def _corrupt(groups, data, kind):
    """A deep copy of GROUPS with one corruption drawn by DATA of KIND."""
    g = {k: v.copy(deep=True) for k, v in groups.items()}
    names = [n for n in g if g[n].variables]
    name = data.draw(st.sampled_from(sorted(names)), label="group")
    ds = g[name]
    if kind in ("negative_time", "shuffled_time"):
        if "time" not in ds.variables or ds["time"].size < 2:
            kind = "nan"
        else:
            t = ds["time"].values.astype(float).copy()
            if kind == "negative_time":
                i = data.draw(st.integers(0, t.size - 1), label="index")
                t[i] = -abs(t[i]) - 1.0
            else:
                t = t[np.random.default_rng(data.draw(st.integers(0, 99))).permutation(t.size)]
            g[name] = ds.assign_coords(time=(ds["time"].dims, t, ds["time"].attrs))
            return g, f"{name}/time {kind}"
    var = data.draw(st.sampled_from(sorted(map(str, ds.variables))), label="variable")
    if kind == "truncate":
        dims = ds[var].dims
        if not dims:
            kind = "missing"
        else:
            dim = dims[0]
            n = data.draw(st.integers(0, max(ds.sizes[dim] - 1, 0)), label="keep")
            g[name] = ds.isel({dim: slice(0, n)})
            return g, f"{name} truncated to {n} along {dim}"
    if kind == "missing":
        g[name] = ds.drop_vars(var)
        return g, f"{name}/{var} missing"
    if kind == "units":
        ds[var].attrs["units"] = data.draw(st.sampled_from(["furlong", "", "deg", "m/s"]))
        return g, f"{name}/{var} units"
    bad = {"nan": np.nan, "inf": np.inf, "-inf": -np.inf, "huge": 1e30}[kind]
    v = ds[var]
    if v.dtype.kind not in "biufc":  # names (axis labels): a wrong label instead
        ds[var] = (v.dims, np.full(v.shape, "?", dtype=object), v.attrs)
        return g, f"{name}/{var} relabelled"
    if v.dtype.kind not in "fc":
        ds[var] = v.astype(float)
        v = ds[var]
    arr = v.values.copy()
    flat = arr.reshape(-1)
    if flat.size:
        flat[data.draw(st.integers(0, flat.size - 1), label="index")] = bad
    if var in ds.coords:
        g[name] = ds.assign_coords({var: (v.dims, arr, v.attrs)})
    else:
        ds[var] = (v.dims, arr, v.attrs)
    return g, f"{name}/{var} = {bad}"


@settings(
    deadline=None,
    max_examples=100,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(st.sampled_from(KINDS), st.data())
def test_smooth_check_corrupted_log(tmp_path_factory, clean_log, kind, data):
    """`gravfg smooth LOG --check` of a log with one corrupted variable: exit 0 or 2, no
    traceback, and the log itself unchanged."""
    from gravfg.logs import write_log

    groups, clean_path = clean_log
    root = tmp_path_factory.mktemp("c")
    log = root / "bad.nc"
    if kind == "file_truncated":
        blob = clean_path.read_bytes()
        log.write_bytes(blob[: data.draw(st.integers(0, len(blob) - 1), label="bytes")])
    else:
        g, what = _corrupt(groups, data, kind)
        note(what)
        try:
            write_log(log, g)
        except Exception:  # noqa: BLE001 - a log the writer refuses cannot be read either
            return
    _check(["smooth", log, "--check"], root)


@settings(
    deadline=None,
    max_examples=40,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(st.sampled_from(FIELDS + [("", "seed"), ("", "name")]), hostile_values)
def test_smooth_check_hostile_overrides(tmp_path_factory, clean_log, field, value):
    """`gravfg smooth LOG --check --set SECTION.KEY=VALUE`: exit 0 or 2 (a key the log fixes,
    such as the route, refused), no traceback, the log unchanged."""
    root = tmp_path_factory.mktemp("o")
    log = root / "log.nc"
    log.write_bytes(clean_log[1].read_bytes())
    sec, key = field
    _check(["smooth", log, "--check", "--set", f"{f'{sec}.' if sec else ''}{key}={value}"], root)


# ------------------------------------------------------------------ 3. hostile paths


@pytest.fixture
def sandbox(tmp_path, clean_log):
    """A directory with the things users point gravfg at by mistake."""
    (tmp_path / "exists.txt").write_text("precious\n")
    (tmp_path / "exists.nc").write_text("a precious layer\n")
    (tmp_path / "srtm").mkdir()
    (tmp_path / "adir").mkdir()
    (tmp_path / "emptydir").mkdir()
    (tmp_path / "empty.toml").write_bytes(b"")
    (tmp_path / "binary.toml").write_bytes(bytes(range(256)) * 4)
    (tmp_path / "text.nc").write_text("this is not netCDF\n")
    (tmp_path / "log.nc").write_bytes(clean_log[1].read_bytes())
    return tmp_path


SCEN = "liverpool_toulouse"
SHORT = ["--set", "route.duration_s=30"]
SPACES = "out dir ü ✈"
BAD_SCENARIOS = ["adir", "missing.toml", "empty.toml", "binary.toml", "/dev/null/x.toml"]

# cases that print a traceback on today's code: remove a line once fixed. (Found at 9361e54 and
# fixed by 676507b: --out an existing file / inside a file for run, sweep, simulate, smooth and
# map figure.)
# smooth of a binary non-netCDF file (a UnicodeDecodeError traceback) was fixed too.
XFAIL: dict[str, str] = {}


def _case(id_, argv, outs=(), codes=(0, 2)):
    marks = [pytest.mark.xfail(strict=True, reason=XFAIL[id_])] if id_ in XFAIL else []
    return pytest.param(argv, list(outs), codes, id=id_, marks=marks)


SWEEP_ARGS = [SCEN, "--set", "pf.gain=0.05", "--fix", "route.duration_s=30"]
SENSITIVITY_ARGS = ["--set", "route.duration_s=30"]
FAST_RUN = ["--estimators", "ins", "--flights", "1", "--workers", "1", "--quiet"]


BAD_OUTS = [("file", "exists.txt"), ("devnull", "/dev/null/x"), ("in-file", "exists.txt/x")]


def _bad_outs(command: str, args: list[str]) -> list:
    """``command args --out`` an existing file, a path under /dev/null, a path inside a file."""
    return [
        _case(f"{command}-out-{n}", [command, *args, *FAST_RUN, "--out", o], [o])
        for n, o in BAD_OUTS
    ]


CASES = [
    # run
    _case("run-out-file", ["run", SCEN, *SHORT, *RUN_ARGS, "--out", "exists.txt"], ["exists.txt"]),
    _case("run-out-devnull", ["run", SCEN, *SHORT, *RUN_ARGS, "--out", "/dev/null/x"]),
    _case("run-out-in-file", ["run", SCEN, *SHORT, *RUN_ARGS, "--out", "exists.txt/x"]),
    _case("run-out-spaces", ["run", SCEN, *SHORT, *RUN_ARGS, "--out", SPACES], [SPACES], (0,)),
    _case(
        "run-scheduler-malformed",
        ["run", SCEN, *SHORT, *RUN_ARGS, "--scheduler", "not a url::", "--out", "o"],
        ["o"],
    ),
    _case(
        "run-scheduler-unreachable",
        ["run", SCEN, *SHORT, *RUN_ARGS, "--scheduler", "tcp://127.0.0.1:9", "--out", "o"],
        ["o"],
    ),
    *[
        _case(f"run-scenario-{b}", ["run", b, *SHORT, *RUN_ARGS, "--out", "o"], ["o"])
        for b in BAD_SCENARIOS
    ],
    # sweep
    *_bad_outs("sweep", SWEEP_ARGS),
    *[
        _case(f"sweep-scenario-{b}", ["sweep", b, "--set", "pf.gain=0.05", "--out", "o"], ["o"])
        for b in BAD_SCENARIOS
    ],
    # sensitivity
    *_bad_outs("sensitivity", SENSITIVITY_ARGS),
    *[
        _case(f"sensitivity-scenario-{b}", ["sensitivity", b, "--out", "o"], ["o"])
        for b in BAD_SCENARIOS
    ],
    # report
    _case("report-empty-dir", ["report", "emptydir"], ["emptydir"]),
    _case("report-file", ["report", "exists.txt"]),
    _case("report-missing", ["report", "missing"]),
    _case("report-devnull", ["report", "/dev/null/x"]),
    # validate
    *[_case(f"validate-{b}", ["validate", b]) for b in BAD_SCENARIOS],
    # simulate
    _case("simulate-out-file", ["simulate", SCEN, *SHORT, "--quiet", "--out", "exists.txt"]),
    _case("simulate-out-log", ["simulate", SCEN, *SHORT, "--quiet", "--out", "log.nc"]),
    _case("simulate-out-dir", ["simulate", SCEN, *SHORT, "--quiet", "--out", "adir"]),
    _case("simulate-out-devnull", ["simulate", SCEN, *SHORT, "--quiet", "--out", "/dev/null/x.nc"]),
    _case(
        "simulate-out-in-file", ["simulate", SCEN, *SHORT, "--quiet", "--out", "exists.txt/x.nc"]
    ),
    _case(
        "simulate-out-spaces",
        ["simulate", SCEN, *SHORT, "--quiet", "--out", f"{SPACES}.nc"],
        [f"{SPACES}.nc"],
        (0,),
    ),
    *[
        _case(f"simulate-scenario-{b}", ["simulate", b, "--quiet", "--out", "s.nc"], ["s.nc"])
        for b in BAD_SCENARIOS
    ],
    # smooth
    *[
        _case(f"smooth-{n}", ["smooth", p, "--check"])
        for n, p in [
            ("dir", "adir"),
            ("not-netcdf", "text.nc"),
            ("empty", "empty.toml"),
            ("binary", "binary.toml"),
            ("missing", "missing.nc"),
            ("devnull", "/dev/null/x.nc"),
        ]
    ],  # fmt: skip
    _case(
        "smooth-out-file",
        ["smooth", "log.nc", "--estimators", "ins", "--quiet", "--out", "exists.txt"],
        ["exists.txt"],
    ),  # fmt: skip
    _case(
        "smooth-out-devnull",
        ["smooth", "log.nc", "--estimators", "ins", "--quiet", "--out", "/dev/null/x"],
    ),  # fmt: skip
    _case("smooth-scenario-binary", ["smooth", "log.nc", "--check", "--scenario", "binary.toml"]),
    _case("smooth-map-missing", ["smooth", "log.nc", "--check", "--map", "missing.nc"]),
    _case("smooth-map-text", ["smooth", "log.nc", "--check", "--map", "text.nc"]),
    # simulate: flight index and seed beyond 64 bits, refused before anything is written
    *[
        _case(f"simulate-{n}", ["simulate", SCEN, *SHORT, "--quiet", *a, "--out", o])
        for n, a, o in [
            ("flight-huge", ["--flight", "99999999999999999999"], "s.nc"),
            ("flight-2**63", ["--flight", str(2**63)], "s.toml"),
            ("flight-negative", ["--flight", "-1"], "s.nc"),
            ("seed-huge", ["--seed", "99999999999999999999"], "s.toml"),
            ("set-seed-2**64", ["--set", f"seed={2**64}"], "s.nc"),
        ]
    ],
    # smooth --set of what the log fixes; an ellipse-fit window longer than the log
    *[
        _case(f"smooth-set-{k}", ["smooth", "log.nc", "--check", "--set", k])
        for k in [
            "route.height_m=5000",
            "world.attitude='coordinated'",
            "seed=3",
            "map_error.kind='random_field'",
            "montecarlo.flights=3",
            "alignment.position_m=10",
            'montecarlo.estimators=["pf","pf"]',
        ]
    ],  # fmt: skip
    _case(
        "smooth-ellipse-window",
        [
            "smooth",
            "log.nc",
            "--estimators",
            "ellipse_fit",
            "--set",
            "ellipse_fit.window=1000",
            "--quiet",
            "--out",
            "o",
        ],
        ["o"],
    ),  # fmt: skip
    # map sample: every negative float form, longitudes beyond 180
    *[
        _case(f"map-sample-form-{n}", ["map", "sample", *v])
        for n, v in [
            ("lon-exp", ["48", "-1e-3", "3000"]),
            ("lon-dot", ["48", "-.5", "3000"]),
            ("lon-zero", ["48", "-0", "3000"]),
            ("lat-exp", ["-4.8e1", "2", "3000"]),
            ("h-exp", ["48", "2", "-3e3"]),
            ("lon-359.9", ["48", "359.9", "3000"]),
            ("lon--359.9", ["48", "-359.9", "3000"]),
            ("lon-ninf", ["48", "-inf", "3000"]),
            ("lon-nan", ["48", "-nan", "3000"]),
        ]
    ],  # fmt: skip
    # map sample
    *[
        _case(f"map-sample-{n}", ["map", "sample", *v])
        for n, v in [
            ("nan-lat", ["nan", "0", "3000"]),
            ("inf-lon", ["45", "inf", "3000"]),
            ("ninf-h", ["45", "2", "-inf"]),
            ("nan-h", ["45", "2", "nan"]),
            ("lat-91", ["91", "2", "3000"]),
            ("lat--1000", ["-1000", "2", "3000"]),
            ("lon-1000", ["45", "1000", "3000"]),
            ("h-1e9", ["45", "2", "1e9"]),
            ("h-neg", ["45", "2", "-1e6"]),
            ("huge", ["1e308", "1e308", "1e308"]),
        ]
    ],  # fmt: skip
    *[
        _case(f"map-sample-scenario-{b}", ["map", "sample", "45", "2", "3000", "--scenario", b])
        for b in BAD_SCENARIOS
    ],
    # map build (tiny region, low degree: refusals or a quick grid)
    *[
        _case(
            f"map-build-{n}",
            [
                "map",
                "build",
                "--region",
                *r,
                "--height",
                h,
                "--degree",
                "8",
                "--step-arcmin",
                "30",
                "--out",
                o,
            ],
            [o],
        )  # fmt: skip
        for n, r, h, o in [
            ("out-devnull", ["44", "45", "1", "2"], "3000", "/dev/null/x.nc"),
            ("out-in-file", ["44", "45", "1", "2"], "3000", "exists.txt/x.nc"),
            ("out-dir", ["44", "45", "1", "2"], "3000", "adir"),
            ("height-nan", ["44", "45", "1", "2"], "nan", "b.nc"),
            ("region-nan", ["nan", "45", "1", "2"], "3000", "b.nc"),
            ("region-inverted", ["45", "44", "1", "2"], "3000", "b.nc"),
            ("region-out-of-range", ["-100", "100", "1", "2"], "3000", "b.nc"),
        ]
    ],
    # map build and terrain: an existing --out is kept unless --overwrite
    _case(
        "map-build-out-exists",
        [
            "map",
            "build",
            "--region",
            "44",
            "45",
            "1",
            "2",
            "--height",
            "3000",
            "--degree",
            "8",
            "--step-arcmin",
            "20",
            "--out",
            "exists.nc",
        ],
    ),  # fmt: skip
    _case(
        "map-build-overwrite",
        [
            "map",
            "build",
            "--region",
            "44",
            "45",
            "1",
            "-1e-3",
            "--height",
            "3000",
            "--degree",
            "8",
            "--step-arcmin",
            "20",
            "--out",
            "exists.nc",
            "--overwrite",
        ],
        ["exists.nc"],
    ),  # fmt: skip
    _case(
        "map-terrain-out-exists", ["map", "terrain", "--srtm-dir", "srtm", "--out", "exists.nc"]
    ),  # fmt: skip
    _case(
        "map-terrain-overwrite",
        ["map", "terrain", "--srtm-dir", "srtm", "--out", "exists.nc", "--overwrite"],
        ["exists.nc"],
    ),  # fmt: skip
    # map terrain
    _case(
        "map-terrain-missing",
        ["map", "terrain", "--srtm-dir", "missing", "--out", "t.nc"],
        ["t.nc"],
    ),  # fmt: skip
    _case(
        "map-terrain-file",
        ["map", "terrain", "--srtm-dir", "exists.txt", "--out", "t.nc"],
        ["t.nc"],
    ),  # fmt: skip
    _case(
        "map-terrain-empty", ["map", "terrain", "--srtm-dir", "emptydir", "--out", "t.nc"], ["t.nc"]
    ),  # fmt: skip
    _case(
        "map-terrain-out-devnull",
        ["map", "terrain", "--srtm-dir", "emptydir", "--out", "/dev/null/t.nc"],
    ),  # fmt: skip
    # map figure
    *[
        _case(f"map-figure-scenario-{b}", ["map", "figure", b, "--out", "fig"], ["fig"])
        for b in BAD_SCENARIOS
    ],
    _case("map-figure-out-devnull", ["map", "figure", SCEN, "--out", "/dev/null/x"]),
    _case("map-figure-out-in-file", ["map", "figure", SCEN, "--out", "exists.txt/x"]),
]


@pytest.mark.parametrize("argv,outs,codes", CASES)
def test_hostile_paths(sandbox, argv, outs, codes):
    """Every subcommand pointed at the wrong kind of path: exit 0 or 2, no traceback, and only
    the named --out changed."""
    _check(argv, sandbox, outs, codes)
