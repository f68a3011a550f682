"""GTSAM smoother on the paper's full flight: speed, memory and accuracy against the PF.

Targets: one full 11,370 s flight, batch <= 60 s; online iSAM2 <= 120 s in total with
the 99th-percentile update < 100 ms; memory < 4 GiB; online iSAM2 <= 20 s a full
flight, <= 1.5 x the batch in the same process, 99th-percentile update <= 20 ms. Accuracy over
a few full flights: batch route RMS radial error <= 0.5 x the PF's, iSAM2 (lag-smoothed)
<= 0.7 x, mean NEES in [1, 4] (i.e. [0.5, 2] x 2 dof). The PF-prior inflation (double
counting of shots) is shown by the batch NEES with the inflation switched off (1) beside the
default.

Wall times are each smoother's own: the PF run and the mixture fits both share are made
before the clock starts (``pf_priors``, cached per flight), and the IMU chain each builds is
included.
"""

from __future__ import annotations

import resource
import sys
import time

import numpy as np

from gravfg import config, streams
from gravfg.analysis.evaluation import compare
from gravfg.analysis.metrics import nees
from gravfg.earth.geodesy import horizontal_error_ne
from gravfg.estimators.registry import run_estimators
from gravfg.estimators.smoother.priors import pf_priors
from gravfg.maps import default_database
from gravfg.runs.runner import simulate_flight, true_field
from gravfg.sim import sensors, trajectory


def _rms(ds, name):
    e = ds[f"{name}_radial_error_m"].values
    return float(np.sqrt(np.nanmean(e**2)))


def _row(name, value, unit, target=None, passed=None):
    return dict(name=name, median=float(value), unit=unit, target=target, passed=passed)


def run(quick: bool = False) -> list[dict]:
    s = config.load("liverpool_toulouse")
    db = default_database()
    n_flights = 1 if quick else 3
    rows: list[dict] = []
    res = []
    for f in range(n_flights):
        t0 = time.perf_counter()
        truth, data = simulate_flight(s, f, db)
        rngs = streams.flight_streams(s.seed, f)
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):  # as run_estimators
            # the flight's PF run and mixture fits, shared by both smoothers
            pf_priors(s, data, db, rngs["smoother"], filter_rng=rngs["pf"])
        est = run_estimators(s, data, ["pf", "isam2", "batch"], db, flight_index=f)
        ds = compare(truth, est, true_field(s, db, truth, f), f)
        print(f"flight {f}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        res.append(ds)
    ds = res[0]
    tb, ti = ds.attrs["batch_wall_s"], ds.attrs["isam2_wall_s"]
    upd = ds["isam2_update_ms"].values[1:]
    p99 = float(np.nanpercentile(upd, 99))
    lat99 = float(np.nanpercentile(upd - ds["isam2_marginalise_ms"].values[1:], 99))
    mem = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    rows += [
        _row("batch smoother, one full flight", tb, "s", 60.0, tb <= 60.0),
        _row(
            "online iSAM2 (fixed lag), one full flight (20 s)", ti, "s", 20.0, ti <= 20.0
        ),  # fmt: skip
        _row(
            "online iSAM2 / batch smoother, one full flight in one process",
            ti / tb,
            "x",
            1.5,
            ti / tb <= 1.5,
        ),  # fmt: skip
        _row("iSAM2 update, 99th percentile (20 ms)", p99, "ms", 20.0, p99 <= 20.0),
        _row(
            "iSAM2 update, 99th percentile, data to estimate (the marginalisation after it "
            "left out)",
            lat99,
            "ms",
            20.0,
            lat99 <= 20.0,
        ),
        _row("iSAM2 update, median", float(np.nanmedian(upd)), "ms"),
        _row("peak memory (process)", mem, "GiB", 4.0, mem < 4.0),
    ]
    pf = np.array([_rms(d, "pf") for d in res])
    b = np.array([_rms(d, "batch") for d in res])
    i = np.array([_rms(d, "isam2") for d in res])
    rb, ri = float(b.mean() / pf.mean()), float(i.mean() / pf.mean())
    nb = float(np.mean([np.nanmean(d["batch_nees"].values[1:]) for d in res]))
    ni = float(np.mean([np.nanmean(d["isam2_nees"].values[1:]) for d in res]))
    rows += [
        _row(f"PF route RMS radial error ({n_flights} flights)", pf.mean(), "m"),
        _row("batch route RMS radial error", b.mean(), "m"),
        _row("iSAM2 (lag-smoothed) route RMS radial error", i.mean(), "m"),
        _row("batch / PF RMS radial error", rb, "x", 0.5, rb <= 0.5),
        _row("iSAM2 smoothed / PF RMS radial error", ri, "x", 0.7, ri <= 0.7),
        _row("batch mean NEES (2 dof)", nb, "", 4.0, 1.0 <= nb <= 4.0),
        _row("iSAM2 smoothed mean NEES (2 dof)", ni, "", 4.0, 1.0 <= ni <= 4.0),
    ]
    # filtered (causal) iSAM2 trajectory, evaluated here from the runner's extra series
    truth = trajectory.generate(s.route, s.ins)
    fil = []
    for d in res:
        lla = np.c_[d["isam2_filtered_lat"].values, d["isam2_filtered_lon"].values,
                    truth.lla[:, 2]]  # fmt: skip
        fil.append(np.sqrt(np.nanmean(np.sum(horizontal_error_ne(lla, truth.lla) ** 2, -1))))
    rows.append(_row("iSAM2 filtered route RMS radial error", float(np.mean(fil)), "m"))
    if not quick:
        from gravfg.estimators.smoother import run_batch

        data = sensors.simulate(s, truth, 0, database=db, gradiometer=True)
        rng = streams.flight_streams(s.seed, 0)["smoother"]
        for infl in (1.0, 100.0):
            est = run_batch(s, data, db, rng, inflation=infl)
            err = horizontal_error_ne(est.lla, truth.lla)
            rows.append(_row(f"batch mean NEES, flight 0, prior inflation {infl:g}",
                             float(np.nanmean(nees(err[1:], est.cov_ne[1:]))), ""))  # fmt: skip
            rows.append(_row(f"batch RMS radial error, flight 0, prior inflation {infl:g}",
                             float(np.sqrt(np.mean(np.sum(err**2, -1)))), "m"))  # fmt: skip
    return rows


if __name__ == "__main__":
    from bench.__main__ import print_table

    print_table(run(quick="--quick" in sys.argv))
