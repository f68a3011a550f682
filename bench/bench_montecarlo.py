"""Monte Carlo at scale: scaling over cores, resume overhead, memory.

Targets:

- 50 flights of the paper's scenario with ins+ellipse_fit+pf on every core: wall time within
  1.2x of (one flight's time x 50 / cores). One flight's time is the median wall of warm
  flights in one process (truth already built): the pool pays for its start-up, each worker's
  truth and database and the tail out of the same budget.
- Re-running ``gravfg run`` on the finished 50-flight directory (every flight checked:
  readable, complete, checksum) takes under 5 s.
- Memory flat in the number of flights, under 2 GiB for 500 flights: (a) 500 real flights of
  a 600 s route (``--set route.duration_s=600``: 500 full flights would take 25 minutes on two
  cores), all processes counted; (b) validating, combining and summarising 500 full-length
  (11,373-epoch) flight files, made from real flights with their index and checksum
  rewritten, since that is where all flights meet.

The machine is shared, so every wall time is a median where repeats are affordable.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SCEN = "liverpool_toulouse"
EST = ["ins", "ellipse_fit", "pf"]
GIB = 2**30


def _py(code: str) -> dict:
    """Run ``code`` in a fresh interpreter; it prints one JSON object as its last line."""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def _one_flight_s(n: int, overrides: dict) -> float:
    code = f"""
import json, time
from gravfg import config
from gravfg.runs.executors import FlightSpec, compute_flight
s = config.load({SCEN!r}, {overrides!r})
spec = FlightSpec(config.to_toml(s), s.source, {tuple(EST)!r})
walls = []
for i in range({n} + 1):
    t0 = time.perf_counter()
    compute_flight(spec, i)
    walls.append(time.perf_counter() - t0)
print(json.dumps({{"walls": walls[1:]}}))  # the first builds the truth and the database
"""
    return statistics.median(_py(code)["walls"])


_SAMPLER = """
import threading, psutil
peak = {"total": 0, "parent": 0, "worker": 0}
def _sample():
    me = psutil.Process()
    while True:
        try:
            kids = [p.memory_info().rss for p in me.children(recursive=True)]
        except psutil.Error:
            continue
        rss = me.memory_info().rss
        peak["parent"] = max(peak["parent"], rss)
        peak["worker"] = max([peak["worker"], *kids])
        peak["total"] = max(peak["total"], rss + sum(kids))
        time.sleep(0.1)
threading.Thread(target=_sample, daemon=True).start()
"""


def _many_flights(out: Path, flights: int, overrides: dict, workers: int) -> dict:
    # Memory: the sum of the RSS of this process and all its descendants (the fork server
    # and the workers), sampled every 0.1 s; its peak is what the machine must hold.
    code = f"""
import json, os, time
{_SAMPLER}
from gravfg import config
from gravfg.analysis.summary import summarise
from gravfg.runs import montecarlo
s = config.load({SCEN!r}, {overrides!r})
t0 = time.perf_counter()
with montecarlo.run(s, {flights}, {EST!r}, {str(out)!r}, workers={workers}, progress=False) as r:
    wall = time.perf_counter() - t0
    summarise(r, s, {EST!r})
    walls = float(r["flight_wall_s"].values.sum())
time.sleep(0.3)
print(json.dumps({{"wall": wall, "sum_walls": walls, "load": os.getloadavg()[0], **peak}}))
"""
    return _py(code)


def _cli_rerun(out: Path, flights: int, overrides: dict) -> float:
    cmd = [sys.executable, "-m", "gravfg.cli", "run", SCEN, "--flights", str(flights)]
    cmd += ["--estimators", ",".join(EST), "--quiet", "--out", str(out)]
    for k, v in overrides.items():
        cmd += ["--set", f"{k}={v}"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - t0


def _replicate(src: Path, flights: int) -> None:
    """Fill ``src/flights`` up to ``flights`` files from the real ones (index, checksum new)."""
    import xarray as xr

    from gravfg.runs.store import write_flight

    real = sorted((src / "flights").glob("flight_*.nc"))
    for i in range(len(real), flights):
        with xr.open_dataset(real[i % len(real)], decode_timedelta=False) as d:
            ds = d.load()
        ds.attrs["flight"] = i
        write_flight(
            ds, {"flight": ds.attrs["flight_wall_s"]}, src / "flights" / f"flight_{i:04d}.nc"
        )


def _combine_memory(out: Path, flights: int, overrides: dict) -> dict:
    code = f"""
import json, resource, time
from gravfg import config
from gravfg.analysis.summary import summarise
from gravfg.runs import montecarlo
s = config.load({SCEN!r}, {overrides!r})
t0 = time.perf_counter()
with montecarlo.run(s, {flights}, {EST!r}, {str(out)!r}, workers=1, progress=False) as r:
    summarise(r, s, {EST!r})
print(json.dumps({{"wall": time.perf_counter() - t0,
                  "self_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}}))
"""
    return _py(code)


def run(quick: bool = False) -> list[dict]:
    cores = os.cpu_count() or 1
    rows = []
    n50 = 6 if quick else 50
    full = {} if not quick else {"route.duration_s": 1800.0}
    tag = "" if not quick else " (quick: 1800 s route, 6 flights)"
    tmp = Path(tempfile.mkdtemp(prefix="bench_mc_"))
    try:
        t1 = _one_flight_s(2 if quick else 3, full)
        out = tmp / "fifty"
        r = _many_flights(out, n50, full, cores)
        ideal = t1 * n50 / cores
        rows.append(
            dict(
                name=f"{n50} flights ins+ellipse_fit+pf on {cores} cores / (one flight "
                f"{t1:.2f} s x {n50} / {cores}){tag}; took {r['wall']:.0f} s",
                median=r["wall"] / ideal,
                unit="x",
                target=1.2,
            )
        )
        # The same run against its own flights' walls: what the pool loses (start-up, idle
        # workers, writing) whatever else the machine is doing.
        rows.append(
            dict(
                name=f"the same run / (sum of its flights' own walls / {cores}); load average "
                f"{r['load']:.1f} at its end (other jobs on the machine)",
                median=r["wall"] / (r["sum_walls"] / cores),
                unit="x",
                target=None,
            )
        )
        _cli_rerun(out, n50, full)  # writes summary and report (the finished directory)
        reruns = [_cli_rerun(out, n50, full) for _ in range(3)]
        rows.append(
            dict(
                name=f"re-run `gravfg run` on the finished {n50}-flight directory "
                "(median of 3, process start included)",
                median=statistics.median(reruns),
                unit="s",
                target=5.0,
            )
        )
        n500 = 60 if quick else 500
        short = {"route.duration_s": 600.0}
        m = _many_flights(tmp / "five_hundred", n500, short, cores)
        rows.append(
            dict(
                name=f"peak memory (all processes), {n500} flights of a 600 s route on {cores} "
                f"workers (parent {m['parent'] / GIB:.2f} GiB, largest worker "
                f"{m['worker'] / GIB:.2f} GiB); took {m['wall']:.0f} s",
                median=m["total"] / GIB,
                unit="GiB",
                target=2.0,
            )
        )
        big = tmp / "full_size"
        shutil.copytree(out, big)
        (big / "flights.nc").unlink()
        _replicate(big, n500)
        c = _combine_memory(big, n500, full)
        rows.append(
            dict(
                name=f"peak memory, check + combine + summarise {n500} full-length flight files "
                f"(11,373 epochs; {c['wall']:.0f} s)"
                if not quick
                else f"peak memory, check + combine + summarise {n500} flight files{tag}",
                median=c["self_kb"] / 2**20,
                unit="GiB",
                target=2.0,
            )
        )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for row in rows:
        row["passed"] = None if row["target"] is None else row["median"] <= row["target"]
    return rows


if __name__ == "__main__":
    from bench.__main__ import print_table

    print_table(run(quick="--quick" in sys.argv))
