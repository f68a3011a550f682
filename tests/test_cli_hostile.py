"""Hostile command lines (issue 13 items 5 and 7): each is refused with exit code 2 and a message
saying what is wrong and what to do; no traceback; no file made or changed that was not asked
for."""

import os

import pytest

from gravfg import cli

FAST = ["--set", "route.duration_s=60", "--estimators", "ins", "--flights", "1"]
FAST += ["--workers", "1", "--quiet"]
SWEEP = ["sweep", *FAST[2:], "--fix", "route.duration_s=60", "--set", "altimeter.noise_m=1,2"]


def _tree(root):
    """Every path under ``root`` with its size and modification time."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for n in dirnames + filenames:
            p = os.path.join(dirpath, n)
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
