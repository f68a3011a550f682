"""Dask faults on the real engine, and a soak (slow tier: ``python -m pytest -m slow``).

Everything runs as a user runs it: ``gravfg run --scheduler ADDRESS`` in a fresh process,
against ``dask scheduler`` and ``dask worker`` processes on loopback that the test starts and
kills (see ``test_dask_engine.py``), with no Dask client in the test process.

- ``test_worker_killed_mid_flight``: a worker process busy with a flight is SIGKILLed (its nanny
  starts a new one); the flight is computed again and the run's results are identical to the
  process executor's.
- ``test_scheduler_killed_mid_run_then_resumed``: the scheduler is SIGKILLed after the first
  flight is saved: one line, exit 2, no traceback, every finished flight kept; the same command
  against a new scheduler computes only the rest, to the process executor's results.
- ``test_soak_worker_lost_and_replaced``: 40 flights (a map-using estimator among them) on two
  workers, one of which is killed with its nanny and replaced by a new ``dask worker`` while the
  run goes on; the summary equals the process executor's.
"""

from __future__ import annotations

import time

import pytest
from test_dask_engine import (
    assert_clean_success,
    assert_same_results,
    gravfg_run,
    kill_group,
    process_reference,
    servers,  # noqa: F401 - the fixture
    wait_for_flights,
)

pytestmark = pytest.mark.slow

psutil = pytest.importorskip("psutil")

#: Flights of several seconds each (the unaided INS over 8000 s), so a kill lands mid-flight.
N_LONG = 6
LONG = ["--estimators", "ins", "--flights", str(N_LONG), "--set", "route.duration_s=8000"]


@pytest.fixture(scope="module")
def long_reference(tmp_path_factory):
    return process_reference(tmp_path_factory.mktemp("ref") / "run", LONG)


def _worker_processes(nanny) -> list:
    """The worker processes a ``dask worker`` (nanny) process spawned."""
    kids = psutil.Process(nanny.pid).children(recursive=True)
    return [k for k in kids if "spawn_main" in " ".join(k.cmdline())]


def _busy(procs: list, over_s: float = 0.3) -> list:
    """Those of ``procs`` computing (a flight), not waiting for one, over ``over_s``.

    An idle worker uses about 1 % of a core; one in a flight most of a core, or of its share
    on a loaded machine.
    """
    for p in procs:
        try:
            p.cpu_percent(None)
        except psutil.Error:
            pass
    time.sleep(over_s)
    out = []
    for p in procs:
        try:
            if p.cpu_percent(None) > 15.0:
                out.append(p)
        except psutil.Error:
            pass
    return out


def test_worker_killed_mid_flight(servers, long_reference, tmp_path):  # noqa: F811
    _, address = servers.scheduler()
    nannies = servers.workers(address, 2)
    out = tmp_path / "run"
    killed = []

    def kill_a_busy_worker(proc):
        wait_for_flights(out, 1, proc)
        deadline = time.monotonic() + 60
        while not killed and time.monotonic() < deadline and proc.poll() is None:
            busy = _busy([w for n in nannies for w in _worker_processes(n)])
            if busy:
                left = N_LONG - len(list((out / "flights").glob("flight_*.nc")))
                busy[0].kill()  # SIGKILL
                killed.append((busy[0].pid, left))

    r = gravfg_run(out, *LONG, "--scheduler", address, on_start=kill_a_busy_worker)
    assert killed, "no worker was busy with a flight after the first one was saved"
    assert killed[0][1] >= 1, killed  # a flight was still to come: the killed one's
    assert_clean_success(r)
    assert_same_results(out, long_reference, N_LONG)


def test_scheduler_killed_mid_run_then_resumed(servers, long_reference, tmp_path):  # noqa: F811
    scheduler, address = servers.scheduler()
    servers.workers(address, 2)
    out = tmp_path / "run"
    t_killed = []

    def kill_scheduler(proc):
        wait_for_flights(out, 1, proc)
        kill_group(scheduler)
        t_killed.append(time.monotonic())

    r = gravfg_run(out, *LONG, "--scheduler", address, on_start=kill_scheduler)
    took = time.monotonic() - t_killed[0]
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith(f"gravfg: error: --scheduler {address}: lost the connection")
    assert "run the same command again" in r.stderr, r.stderr
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    assert took < 30, f"{took:.1f} s from the scheduler's death to gravfg's exit"
    kept = {p.name: p.stat().st_mtime_ns for p in (out / "flights").glob("flight_*.nc")}
    assert 1 <= len(kept) < N_LONG, kept

    servers.stop()  # the old workers too: a new cluster
    _, address = servers.scheduler()
    servers.workers(address, 2)
    r = gravfg_run(out, *LONG, "--scheduler", address)
    assert_clean_success(r)
    again = {p.name: p.stat().st_mtime_ns for p in (out / "flights").glob("flight_*.nc")}
    assert {k: again[k] for k in kept} == kept  # the saved flights were not computed again
    assert_same_results(out, long_reference, N_LONG)


#: 40 short flights, the particle filter (the map) among the estimators.
SOAK = ["--estimators", "ins,pf", "--flights", "40", "--set", "route.duration_s=600"]


def test_soak_worker_lost_and_replaced(servers, tmp_path):  # noqa: F811
    ref = process_reference(tmp_path / "ref", SOAK)
    _, address = servers.scheduler()
    nannies = servers.workers(address, 2)
    out = tmp_path / "run"
    joined_at = []

    def replace_a_worker(proc):
        wait_for_flights(out, 5, proc, timeout=600)
        kill_group(nannies[0])  # the nanny and its worker: a machine lost
        servers.workers(address, 1)
        joined_at.append(len(list((out / "flights").glob("flight_*.nc"))))

    r = gravfg_run(out, *SOAK, "--scheduler", address, timeout=1200, on_start=replace_a_worker)
    assert_clean_success(r)
    assert joined_at and joined_at[0] < 40, joined_at  # the new worker came while flights ran
    assert_same_results(out, ref, 40)
