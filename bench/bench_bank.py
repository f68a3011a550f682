"""The online smoother's bank of hypotheses: what a second window costs while it lives.

A 300 s paper flight whose 200-particle PF offers a second mode (with an unmodelled 50 E
gradiometer bias, the world where the bank spawns), solved with one window and with a bank of
up to three (``smoother.online_hypotheses``): the median wall time of ``OnlineSmoother.run``
over repeats, and the extra time per keyframe that holds more than one window.
"""

from __future__ import annotations

import statistics
import time

OVERRIDES = {
    "route.duration_s": 300.0,
    "pf.particles": 200,
    "pf.particles_max": 1000,
    "map_error.gradiometer_bias_E": 50.0,
}


def run(quick: bool = False) -> list[dict]:
    import numpy as np

    import gravfg
    from bench import row
    from gravfg import streams
    from gravfg.estimators.smoother import every
    from gravfg.estimators.smoother.graph import Problem
    from gravfg.estimators.smoother.priors import pf_priors
    from gravfg.estimators.smoother.solve import OnlineSmoother

    db = gravfg.default_database()
    repeats = 3 if quick else 7
    out, times = [], {}
    for h in (1, 3):
        s = gravfg.load_scenario(
            "liverpool_toulouse", {**OVERRIDES, "smoother.online_hypotheses": h}
        )
        _, data = gravfg.simulate_flight(s, 0, db)
        sm = s.smoother
        online = s.with_overrides({"smoother.priors": sm.online_priors})
        rngs = streams.flight_streams(s.seed, 0)
        pri = pf_priors(online, data, db, rngs["smoother"], filter_rng=rngs["pf"])
        step = int(round(sm.online_keyframe_interval_s / sm.keyframe_interval_s))
        prob = Problem(online, data, db, every(pri, step),
                       keyframe_interval_s=sm.online_keyframe_interval_s)  # fmt: skip
        ts = []
        for _ in range(repeats):
            smoother = OnlineSmoother(prob)
            t0 = time.perf_counter()
            res = smoother.run()
            ts.append(time.perf_counter() - t0)
        times[h] = statistics.median(ts)
        many = 0 if res.hypotheses is None else int(np.sum(res.hypotheses["count"] > 1))
        out.append(row(f"online smoother, {h} window(s) at most, {prob.n} keyframes "
                       f"({many} holding more than one)", times[h], "s"))  # fmt: skip
        if h > 1 and many:
            extra = (times[h] - times[1]) / many
            out.append(row("  extra time per keyframe holding more than one window", extra * 1e3,
                           "ms"))  # fmt: skip
            out.append(row("  one window's time per keyframe", times[1] / prob.n * 1e3, "ms"))
    return out


if __name__ == "__main__":
    import sys

    from bench.__main__ import print_table

    print_table(run(quick="--quick" in sys.argv))
