"""Posterior Cramér-Rao bound of a full flight (under 10 s per flight).

Both INS error models: the textbook psi-angle model (time-varying coefficients along the route)
and our own strapdown step linearised numerically along the truth. The truth is cached, so the
rows time the bound alone (map gradient at 11,372 positions, filtering and smoothing passes).
"""

from __future__ import annotations

from bench import median_time, row
from gravfg import config
from gravfg.analysis import bound
from gravfg.maps import default_database
from gravfg.sim import trajectory


def run(quick: bool = False) -> list[dict]:
    s = config.load("liverpool_toulouse")
    truth = trajectory.generate(s.route, s.ins)
    db = default_database()
    rows = []
    for model, reps in (("psi", 3 if quick else 5), ("linearised", 1 if quick else 3)):
        bound.route_bound(s, truth, db, model=model)  # compile, warm the caches
        t = median_time(lambda m=model: bound.route_bound(s, truth, db, model=m), reps)
        rows.append(row(f"PCRB filtering + smoothing, full flight, {model} model", t, "s", 10.0))
    b = bound.route_bound(s, truth, db)
    rows.append(row("PCRB route RMS, filtering", b["filter_rms_m"], "m"))
    rows.append(row("PCRB route RMS, smoothing", b["smoother_rms_m"], "m"))
    return rows


if __name__ == "__main__":
    from bench.__main__ import print_table

    print_table(run())
