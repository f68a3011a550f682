"""Faults: a Monte Carlo killed with SIGKILL and resumed; Dask, and a Dask worker that dies.

Purpose of each test:

- ``test_sigkill_and_resume``: ``gravfg run`` in a subprocess is interrupted (SIGINT: exit
  130, workers stopped), resumed and then SIGKILLed after more flights finished (its orphaned
  workers exit by themselves); running again computes only the rest, and the summary (wall
  times aside) and every per-epoch value equal an uninterrupted run's.
- ``test_dask_local_cluster_matches_local``: a real in-process ``LocalCluster`` (two workers)
  gives results identical to the local executor's, streamed back and saved by the client.
- ``test_dask_worker_dies_mid_flight``: a worker process of a two-worker ``LocalCluster`` is
  SIGKILLed while it computes a flight; the flight is rescheduled, and the results are
  complete and identical to the local executor's.
"""

import importlib.util
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from gravfg.analysis import summary as summary_mod
from gravfg.runs import montecarlo
from gravfg.runs.executors import DaskExecutor

ROUTE = {"route.duration_s": 300.0}
EST = ["ins", "pf"]


@pytest.fixture(scope="module")
def short(paper):
    return paper.with_overrides(ROUTE)


@pytest.fixture(scope="module")
def reference(short, tmp_path_factory):
    """An uninterrupted run in this process (the serial executor), 6 flights."""
    out = tmp_path_factory.mktemp("ref") / "run"
    with montecarlo.run(short, 6, EST, out, workers=1, progress=False) as res:
        return res.load(), summary_mod.summarise(res, short, EST)


def _no_walls(summary):
    s = json.loads(json.dumps(summary))
    for e in s["estimators"].values():
        e.pop("wall_s_per_flight")
    return s


def _assert_same(res, ref, flights=None):
    for k in ref.data_vars:
        if k.endswith("wall_s"):
            continue
        a = ref[k].values if flights is None else ref[k].values[:flights]
        np.testing.assert_array_equal(res[k].values, a, err_msg=k)


_WITH_CTRL_C = (
    "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
    "from gravfg.cli import main; sys.exit(main(sys.argv[1:]))"
)


def test_sigkill_and_resume(short, tmp_path):
    psutil = pytest.importorskip("psutil")
    flights = 12
    out = tmp_path / "run"
    # A shell without job control starts background commands with SIGINT ignored, and Python
    # then keeps ignoring it (CI runners do this): the child restores Ctrl-C itself, after
    # exec, as an interactive terminal would have it. Without this the run ignores the SIGINT,
    # finishes every flight and exits 0.
    cmd = [sys.executable, "-c", _WITH_CTRL_C, "run", "liverpool_toulouse", "--estimators"]
    cmd += [",".join(EST), "--flights", str(flights), "--workers", "2", "--quiet"]
    cmd += ["--set", "route.duration_s=300", "--out", str(out)]

    def start_and_stop(n_files: int, sig: int) -> subprocess.Popen:
        proc = subprocess.Popen(cmd, start_new_session=True, stderr=subprocess.PIPE)
        try:
            deadline = time.monotonic() + 120
            while len(list((out / "flights").glob("flight_*.nc"))) < n_files:
                assert proc.poll() is None, proc.stderr.read().decode()
                assert time.monotonic() < deadline, "no flight finished in 120 s"
                time.sleep(0.05)
            workers = psutil.Process(proc.pid).children(recursive=True)
            os.kill(proc.pid, sig)
            proc.wait(timeout=20)
            _, alive = psutil.wait_procs(workers, timeout=20)
            assert not alive, f"workers still running after {sig!r}: {alive}"
            return proc
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)

    # Ctrl-C: the run stops its workers, says how to resume, exits 130
    p = start_and_stop(1, signal.SIGINT)
    err = p.stderr.read()
    n_now = len(list((out / "flights").glob("flight_*.nc")))
    assert p.returncode == 130 and b"run again to resume" in err, (
        f"exit {p.returncode} with {n_now} of {flights} flight files; "
        f"stderr: {err.decode()[-2000:]}"
    )
    p.stderr.close()
    n_int = len(list((out / "flights").glob("flight_*.nc")))
    # SIGKILL of the gravfg process alone: its orphaned workers notice and exit
    start_and_stop(n_int + 2, signal.SIGKILL).stderr.close()
    finished = sorted(p.name for p in (out / "flights").glob("flight_*.nc"))
    assert 3 <= len(finished), finished
    mtimes = {p: (out / "flights" / p).stat().st_mtime_ns for p in finished}
    lines: list[str] = []
    with montecarlo.run(short, flights, EST, out, workers=1, progress=False, log=lines.append) as r:
        resumed, summary = r.load(), summary_mod.summarise(r, short, EST)
    assert all((out / "flights" / p).stat().st_mtime_ns == m for p, m in mtimes.items())
    assert sum("done in" in s for s in lines) == flights - len(finished)
    ref_out = tmp_path / "ref"
    with montecarlo.run(short, flights, EST, ref_out, workers=1, progress=False) as r:
        ref, ref_summary = r.load(), summary_mod.summarise(r, short, EST)
    _assert_same(resumed, ref)
    assert json.dumps(_no_walls(summary)) == json.dumps(_no_walls(ref_summary))


def _cluster(processes: bool):
    distributed = pytest.importorskip("distributed")
    return distributed, distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=processes,
        dashboard_address=None,
        silence_logs=50,
    )


def test_dask_local_cluster_matches_local(short, reference, tmp_path):
    distributed, cluster = _cluster(processes=False)
    # not the process's default client (gravfg's own is not one): the executor must not rely
    # on a default client being there
    with cluster, distributed.Client(cluster, set_as_default=False) as client:
        ex = DaskExecutor(client=client)
        lines: list[str] = []
        with montecarlo.run(short, 6, EST, tmp_path / "d", executor=ex, log=lines.append) as r:
            res, summary = r.load(), summary_mod.summarise(r, short, EST)
        assert sum("done in" in s for s in lines) == 6
    _assert_same(res, reference[0])
    assert _no_walls(summary) == _no_walls(reference[1])
    assert len(list((tmp_path / "d" / "flights").glob("flight_*.nc"))) == 6


def test_dask_worker_dies_mid_flight(short, reference, tmp_path):
    # Longer flights than the reference's first ones would do too, but the same scenario keeps
    # the comparison exact; four flights with one killed worker is enough.
    distributed, cluster = _cluster(processes=True)
    killed: list[int] = []
    with cluster, distributed.Client(cluster, set_as_default=False) as client:
        pids = client.run(os.getpid)
        client.wait_for_workers(2)

        def assassin():
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and not killed:
                busy = [w for w, keys in client.processing().items() if keys]
                flights_dir = tmp_path / "d" / "flights"
                if busy and flights_dir.exists() and not list(flights_dir.glob("flight_*.nc")):
                    time.sleep(0.3)  # inside the flight, past the worker's start-up
                    busy = [w for w, keys in client.processing().items() if keys]
                    if busy and busy[0] in pids:
                        os.kill(pids[busy[0]], signal.SIGKILL)
                        killed.append(pids[busy[0]])
                        return
                time.sleep(0.02)

        t = threading.Thread(target=assassin, daemon=True)
        t.start()
        ex = DaskExecutor(client=client)
        with montecarlo.run(short, 4, EST, tmp_path / "d", executor=ex) as r:
            res = r.load()
        t.join(timeout=5)
    assert killed, "no worker was killed mid-flight"
    assert res.sizes["flight"] == 4
    _assert_same(res, reference[0], flights=4)


def test_cli_executor_options(tmp_path, capsys):
    """--executor/--scheduler/--workers combinations that cannot work are clear errors (exit 2)
    before anything runs; the executors behind the options are the ones tested above."""
    from gravfg import cli
    from gravfg.runs.executors import ProcessExecutor, SerialExecutor, make_executor

    base = ["run", "--estimators", "ins", "--flights", "1", "--quiet", "--out", str(tmp_path)]
    assert cli.main([*base, "--executor", "process", "--scheduler", "tcp://x:1"]) == 2
    assert "--scheduler needs --executor dask" in capsys.readouterr().err
    assert cli.main([*base, "--workers", "0"]) == 2
    assert "--workers 0" in capsys.readouterr().err
    assert isinstance(make_executor("process", 1), SerialExecutor)
    assert isinstance(make_executor("process", 2), ProcessExecutor)
    if importlib.util.find_spec("distributed"):
        assert make_executor("dask", 2, "tcp://x:1").scheduler == "tcp://x:1"
    assert not list(tmp_path.iterdir())  # nothing was started or written


def test_a_flight_the_map_stops_is_named_in_one_error(paper, tmp_path):
    """A flight whose route leaves the map (past the checks ``gravfg run`` makes first, which
    this call skips) stops the run with a :class:`FlightError` naming the flight and the
    point, not a worker's traceback; the CLI prints it as one line."""
    from gravfg.runs.executors import FlightError

    s = paper.with_overrides({"route.start_lat_deg": 54.40, "route.start_lon_deg": -2.0,
                              "route.end_lat_deg": 55.5, "route.end_lon_deg": -2.0,
                              "route.duration_s": 300.0})  # fmt: skip
    with pytest.raises(FlightError, match=r"flight \d stopped: gravity database: .* outside"):
        montecarlo.run(s, 2, ["ins", "pf"], tmp_path / "r", workers=2, progress=False)
