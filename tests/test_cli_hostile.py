"""Hostile command lines: each is refused with exit code 2 and a message
saying what is wrong and what to do; no traceback; no file made or changed that was not asked
for."""

import argparse
import os
import shutil

import pytest

from gravfg import cli, config

FAST = ["--set", "route.duration_s=60", "--estimators", "ins", "--flights", "1"]
FAST += ["--workers", "1", "--quiet"]
SWEEP = ["sweep", *FAST[2:], "--fix", "route.duration_s=60", "--set", "altimeter.noise_m=1,2"]


def _tree(root):
    """Every path under ``root`` with its size and modification time (a run's ``.lock``,
    rewritten with the pid of whoever holds it, aside)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for n in dirnames + filenames:
            p = os.path.join(dirpath, n)
            if n == ".lock":
                continue
            st = os.lstat(p)
            out[os.path.relpath(p, root)] = (st.st_size, st.st_mtime_ns)
    return out


def _refused(capsys, tmp_path, argv, *words):
    """``gravfg argv`` exits 2 naming every one of ``words``, and leaves tmp_path as it was."""
    before = _tree(tmp_path)
    code = cli.main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    assert err.startswith("gravfg: error:") and err.count("\n") == 1, err
    for w in words:
        assert w in err, (w, err)
    assert _tree(tmp_path) == before
    return err


@pytest.fixture
def here(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a default runs/<name> would show up in the tree
    (tmp_path / "afile").write_text("keep me\n")
    return tmp_path


# --- item 5: environment failures ---------------------------------------------------------


@pytest.mark.parametrize("cmd", ["run", "sweep"])
def test_out_is_a_file(capsys, here, cmd):
    """--out an existing file: today FileExistsError from mkdir (a traceback)."""
    argv = SWEEP if cmd == "sweep" else ["run", *FAST]
    _refused(
        capsys,
        here,
        [*argv, "--out", "afile"],
        "afile",
        "is a file",
        "give a directory",
    )


@pytest.mark.parametrize("cmd", ["run", "sweep", "smooth"])
def test_out_under_a_file(capsys, here, cmd):
    """--out below a file (fails for root too, unlike chmod): today NotADirectoryError."""
    if cmd == "smooth":
        argv = ["smooth", "afile", "--out", "/dev/null/x"]
    elif cmd == "sweep":
        argv = [*SWEEP, "--out", "/dev/null/x"]
    else:
        argv = ["run", *FAST, "--out", "/dev/null/x"]
    _refused(capsys, here, argv, "/dev/null", "not a directory")


def test_smooth_out_is_a_file(capsys, here):
    """smooth --out an existing file: refused before the log is read."""
    _refused(capsys, here, ["smooth", "afile", "--out", "afile"], "is a file", "give a directory")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a 0o500 directory")
def test_out_read_only_dir(capsys, here):
    ro = here / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        _refused(capsys, here, ["run", *FAST, "--out", str(ro / "x")], "not writable")
    finally:
        ro.chmod(0o700)


@pytest.mark.skipif(not os.path.isdir("/sys"), reason="needs Linux's /sys")
def test_out_where_no_file_can_be_created(capsys, here):
    """--out in a directory that ``os.access`` calls writable for root but where no file can be
    created (/sys: a kernel file system): before, the run flew every flight and then failed
    writing; a probe file now refuses it up front, for root as for anyone."""
    _refused(capsys, here, ["run", *FAST, "--out", "/sys/gravfg-test-out"], "not writable")


def test_run_set_twice_is_refused(capsys, here):
    """run --set k=1 --set k=2: before, the last silently won."""
    twice = ["--set", "pf.particles=100", "--set", "pf.particles=200"]
    _refused(
        capsys, here, ["validate", "liverpool_toulouse", *twice],
        "pf.particles", "given twice", "give it once",
    )  # fmt: skip
    assert cli.main(["validate", "liverpool_toulouse", "--set", "pf.particles=100",
                     "--set", "pf.particles=100"]) == 0  # fmt: skip


def test_validate_a_directory_says_so(capsys, here):
    """validate DIR: before, "no such scenario file" for a directory that plainly exists."""
    _refused(capsys, here, ["validate", str(here)], "is a directory", "scenario .toml")


def test_simulate_out_is_a_directory(capsys, here):
    """simulate --out DIR: today IsADirectoryError after the flight, leaving DIR/.DIR.*.tmp."""
    (here / "d").mkdir()
    argv = ["simulate", "--set", "route.duration_s=60", "--quiet", "--out", "d"]
    _refused(capsys, here, argv, "is a directory", "d/flight.nc")


def test_simulate_out_under_a_file(capsys, here):
    argv = ["simulate", "--set", "route.duration_s=60", "--quiet", "--out", "afile/x.nc"]
    _refused(capsys, here, argv, "afile is not a directory")


@pytest.mark.parametrize(
    "address, words",
    [("tcp://127.0.0.1:1", ["Timed out", "running scheduler"]), ("notanaddress", ["port"])],
)
def test_dask_scheduler_unreachable_or_malformed(capsys, here, address, words):
    """Today a traceback after 30 s, leaving run.json and .lock in --out: now within the
    connect timeout, before anything is created."""
    pytest.importorskip("distributed")
    argv = ["run", *FAST, "--executor", "dask", "--scheduler", address, "--out", "r"]
    _refused(capsys, here, argv, "--scheduler", address, *words)
    assert not (here / "r").exists()
    # and no half-made client is left as the process's default (xarray's netCDF locks follow
    # it: a later run in this process tried to reach the bad address)
    from distributed import default_client

    with pytest.raises(ValueError, match="No clients found"):
        default_client()


# --- item 7: smaller things ---------------------------------------------------------------


def test_fractional_ins_rate_blames_the_ins(capsys, here):
    """Today: "[altimeter] key 'rate_hz' = 1.0: expected the INS rate (33.3 Hz) ..."."""
    argv = ["validate", "liverpool_toulouse", "--set", "ins.rate_hz=33.3"]
    err = _refused(capsys, here, argv, "[ins] key 'rate_hz' = 33.3", "whole number of Hz")
    assert "[altimeter]" not in err


def test_different_run_names_the_keys_that_differ(capsys, here):
    """Today: "(scenario differ; ...)" without saying which key."""
    assert cli.main(["run", *FAST, "--out", "r"]) == 0
    capsys.readouterr()
    argv = ["run", *FAST, "--set", "altimeter.noise_m=2.0", "--out", "r"]
    _refused(capsys, here, argv, "altimeter.noise_m: 1.0 -> 2.0", "--overwrite")


def test_bad_flight_file_message_is_plain(capsys, here):
    """A flight file holding another flight: today "... is holds flight np.int64(0), ..."."""
    assert cli.main(["run", *FAST, "--out", "r"]) == 0
    shutil.copy(here / "r/flights/flight_0000.nc", here / "r/flights/flight_0001.nc")
    quiet = [a for a in FAST if a != "--quiet"]
    assert cli.main(["run", *quiet, "--flights", "2", "--out", "r"]) == 0
    err = capsys.readouterr().err
    assert "is the file of flight 0, expected flight 1; recomputing it" in err, err
    assert "np.int64" not in err and "is holds" not in err


def test_longitude_above_180_is_wrapped(capsys, here):
    """0..360 longitudes are wrapped on load (today refused: "expected a value in [-180, 180]");
    beyond 360 is refused naming the equivalent."""
    s = config.load("liverpool_toulouse", {"route.start_lon_deg": 357.032147})
    assert s.route.start_lon_deg == pytest.approx(-2.967853, abs=1e-9)
    assert s == config.load("liverpool_toulouse", {"route.start_lon_deg": s.route.start_lon_deg})
    argv = ["validate", "liverpool_toulouse", "--set", "route.start_lon_deg=400"]
    _refused(capsys, here, argv, "[-180, 360]", "e.g. 40 ")


def test_name_escaping_runs_is_refused(capsys, here, monkeypatch):
    """Today name = '../../escape' makes the default --out runs/../../escape, outside runs/."""
    (here / "w").mkdir()
    monkeypatch.chdir(here / "w")
    argv = ["run", *FAST, "--set", "name='../../escape'"]
    _refused(capsys, here, argv, "key 'name' = '../../escape'", "plain file name", "--out")
    argv = ["validate", "liverpool_toulouse", "--set", "name='..'"]
    _refused(capsys, here, argv, "plain file name")


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--set", "altimeter.noise_m=3"], ["swept twice", "one --set altimeter.noise_m="]),
        (["--fix", "altimeter.noise_m=3"], ["also swept", "either sweep it or fix it"]),
        (["--fix", "seed=3", "--fix", "seed=4"], ["fixed twice", "give it once"]),
    ],
)
def test_sweep_conflicts_are_refused(capsys, here, extra, words):
    """Today the last --set wins, or --set silently beats --fix (and the sweep runs)."""
    _refused(capsys, here, [*SWEEP, *extra], *words)


@pytest.mark.parametrize("command", ["sweep", "validate", "sensitivity"])
def test_every_option_has_a_help_text(command):
    """Today sweep's scenario, --flights, --estimators and --out, and validate's scenario and
    --set, show no help."""
    sub = next(a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    bare = [a.dest for a in sub.choices[command]._actions if not a.help]
    assert bare == []
