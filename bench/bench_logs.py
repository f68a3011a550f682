"""Flight logs on the paper's 3-hour flight.

Targets: reading and validating a 3-hour log (~1.14 M IMU samples) <= 3 s; ``smooth`` on it
within 10 % of ``run``'s time for the same estimators (ratio <= 1.1). ``run`` here is
:func:`gravfg.runs.runner.run_flight` (truth, sensors, estimators, evaluation) with the truth cache
cleared, then the run's summary with its bound (:func:`gravfg.runs.outputs.analyse`, as ``gravfg
run`` does once per run); ``smooth`` is reading the log plus :func:`gravfg.logs.smooth.smooth`
(coverage check, estimators, evaluation, the same summary and bound). Neither writes a report.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from bench import median_time, row
from gravfg import config
from gravfg.analysis.evaluation import stack_flights
from gravfg.logs import flight_groups, read_log, write_log
from gravfg.logs.smooth import smooth
from gravfg.logs.tables import write_csv_log
from gravfg.maps import default_database
from gravfg.runs import outputs, runner
from gravfg.sim import trajectory

ESTIMATORS = ["ins", "ellipse_fit", "pf"]


def run(quick: bool = False) -> list[dict]:
    s = config.load("liverpool_toulouse")
    db = default_database()
    reps = 1 if quick else 3
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        truth, data = runner.simulate_flight(s, 0, db)
        groups = flight_groups(s, data, flight_index=0, truth=truth)
        path = Path(tmp) / "flight.nc"
        t_write = median_time(lambda: write_log(path, groups), 1)
        read_log(path)  # warm the imports and the page cache
        t_read = median_time(lambda: read_log(path), 3 if quick else 5)
        n = data.f_ib_b.shape[0]
        rows.append(row(f"log write, netCDF, 3 h ({n / 1e6:.2f} M IMU samples)", t_write, "s"))
        rows.append(row("log read + validate, netCDF, 3 h", t_read, "s", 3.0))
        if not quick:
            header = Path(tmp) / "lab.toml"
            t_csv_w = median_time(lambda: write_csv_log(header, groups), 1)
            t_csv = median_time(lambda: read_log(header), 1)
            rows.append(row("log write, CSV variant, 3 h", t_csv_w, "s"))
            rows.append(row("log read + validate, CSV variant, 3 h", t_csv, "s"))

        def do_run():
            trajectory.generate.cache_clear()
            ds = runner.run_flight(s, 0, ESTIMATORS, db)
            outputs.analyse(stack_flights([ds]), s, ESTIMATORS, db)  # summary and bound

        def do_smooth():
            smooth(read_log(path), ESTIMATORS, db)

        do_smooth()  # compile
        t_run = median_time(do_run, reps)
        t_smooth = median_time(do_smooth, reps)
    ratio = t_smooth / t_run
    rows.append(row(f"run, 3 h, {'+'.join(ESTIMATORS)}", t_run, "s"))
    rows.append(row(f"smooth, 3 h, {'+'.join(ESTIMATORS)}", t_smooth, "s"))
    rows.append(row("smooth / run wall time, 3 h", ratio, "x", 1.1))
    return rows


if __name__ == "__main__":
    import sys

    from bench.__main__ import print_table

    print_table(run(quick="--quick" in sys.argv))
