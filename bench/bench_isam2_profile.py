"""Where the online smoother's time goes: one flight under cProfile.

``solve_online`` of the paper's scenario over ``DURATION_S`` (the full flight with
``--full``) is profiled, and its wall time split into:

- GTSAM's ``update`` of the fixed-lag smoother, net of the Python callbacks it makes;
- the custom factors' Python callbacks (the keyframe factor of each keyframe's altimeter
  readings and shots, the max-mixture prior; the per-measurement altimeter and gradiometer
  factors of the batch), with their calls per keyframe (every relinearisation of a factor in
  the window calls it again);
- ``calculateEstimate`` and ``marginalCovariance`` (the outputs: two estimates and two
  marginals per keyframe);
- the Python glue: prediction, preintegration gravity, building the new factors, recording.

The PF priors are computed before the profile (they are the PF's cost, not the smoother's).
cProfile adds its own overhead to every Python call (about 1 us): the split is for ranking the
costs, the unprofiled wall time is the figure to compare with the 20 s target.
"""

from __future__ import annotations

import cProfile
import pstats
import time

DURATION_S = 1200.0


def _split(stats: pstats.Stats, total: float) -> dict[str, tuple[float, int]]:
    """(seconds, calls) per category: each callback's cumulative time (what it calls inside
    included), GTSAM's methods' own time (net of the callbacks they make), the rest glue."""
    out: dict[str, tuple[float, int]] = {}
    callbacks = {"altimeter": "altimeter", "gradiometer": "gradiometer", "mixture": "mixture",
                 "keyframe": "keyframe"}  # fmt: skip
    methods = {"update": "GTSAM update (net of callbacks)", "calculateEstimate":
               "calculateEstimate", "marginalCovariance": "marginalCovariance"}  # fmt: skip
    for (file, _line, name), (_cc, nc, tt, ct, _callers) in stats.stats.items():
        cat, t = None, 0.0
        if name == "error":
            kind = next((v for k, v in callbacks.items() if f"gravfg/factors/{k}" in file), None)
            if kind:
                cat, t = f"{kind} callback", ct
        elif name.startswith("<built-in method gtsam"):
            meth = name.rsplit(".", 1)[-1].rstrip(">")
            if meth in methods:
                cat, t = methods[meth], tt
        if cat:
            t0, n0 = out.get(cat, (0.0, 0))
            out[cat] = (t0 + t, n0 + nc)
    out["Python glue (prediction, gravity, new factors, recording)"] = (
        total - sum(t for t, _ in out.values()),
        0,
    )
    return out


def run(quick: bool = False, full: bool = False) -> list[dict]:
    from bench import row
    from gravfg import config
    from gravfg.estimators.smoother.graph import Problem
    from gravfg.estimators.smoother.priors import every, pf_priors
    from gravfg.estimators.smoother.solve import solve_online
    from gravfg.maps import default_database
    from gravfg.runs import runner
    from gravfg.streams import flight_streams

    duration = 0.0 if full else (300.0 if quick else DURATION_S)
    s = config.load("liverpool_toulouse", {"route.duration_s": duration})
    db = default_database()
    _, data = runner.simulate_flight(s, 0, db)
    rngs = flight_streams(s.seed, 0)
    pf = pf_priors(s, data, db, rngs["smoother"], filter_rng=rngs["pf"])  # as run_isam2's
    kf = s.smoother.online_keyframe_interval_s  # the online smoother's keyframes (run_isam2's)
    pf = every(pf, int(round(kf / s.smoother.keyframe_interval_s)))
    t0 = time.perf_counter()
    solve_online(Problem(s, data, db, pf, keyframe_interval_s=kf))
    wall = time.perf_counter() - t0
    prob = Problem(s, data, db, pf, keyframe_interval_s=kf)
    prof = cProfile.Profile()
    prof.enable()
    solve_online(prob)
    prof.disable()
    n = prob.n
    st = pstats.Stats(prof)
    total = st.total_tt
    parts = _split(st, total)
    rows = [row(f"online smoother, {n} keyframes, wall time (not profiled)", wall, "s")]
    for cat, (t, calls) in sorted(parts.items(), key=lambda kv: -kv[1][0]):
        label = f"  {cat}: share of the profiled time"
        if cat.endswith("callback"):
            label += f" ({calls / n:.1f} calls per keyframe)"
        rows.append(row(label, 100.0 * t / total, "%"))
    return rows


if __name__ == "__main__":
    import sys

    from bench.__main__ import print_table

    print_table(run(quick="--quick" in sys.argv, full="--full" in sys.argv))
