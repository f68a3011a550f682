"""The truth in the paper's world and in the realistic one, the paper's full flight.

Target: the realistic world (``[world] attitude = "coordinated"``, ``imu_gravity = "full"``)
costs at most 20 % more time to build the truth than today's (ratio <= 1.2). Both are
:func:`gravfg.sim.trajectory.generate` with its cache cleared: the geodesic at 100 Hz and the
ideal IMU; the realistic one adds the bank (a 1 Hz kinematic pass and a roll per step) and the
gravity disturbance looked up once a second at the true positions
(``GravityDatabase.gravity_disturbance`` of the embedded EGM2008 grid; before it existed, its
stand-in was ``evaluate``, a lookup of the same cost).
"""

from __future__ import annotations

import numpy as np

from bench import median_time, row
from gravfg import config
from gravfg.maps import default_database
from gravfg.sim import trajectory


def disturbance_callable():
    """The database's ``gravity_disturbance``, or a stand-in of the same cost (``evaluate``)."""
    db = default_database()
    if hasattr(db, "gravity_disturbance"):
        return db.gravity_disturbance

    def stand_in(lat, lon, h):
        v = db.evaluate(lat, lon, h, gradient=True)
        # three columns of the right magnitude (m/s^2), ~1e-4 per 10 E m: shape only
        return 1e3 * np.stack([v.d_north, v.d_east, v.disturbance * 10.0], axis=-1)

    return stand_in


def run(quick: bool = False) -> list[dict]:
    s = config.load("liverpool_toulouse")
    dist = disturbance_callable()
    reps = 3 if quick else 7

    def today():
        trajectory.generate.cache_clear()
        trajectory.generate(s.route, s.ins)

    def realistic():
        trajectory.generate.cache_clear()
        trajectory.generate(s.route, s.ins, attitude="coordinated", disturbance=dist)

    today()  # compile and warm
    realistic()
    # interleaved, so that a slow spell of the machine weighs on both alike
    t_today, t_real = [], []
    for _ in range(reps):
        t_today.append(median_time(today, 1))
        t_real.append(median_time(realistic, 1))
    trajectory.generate.cache_clear()
    m_today, m_real = float(np.median(t_today)), float(np.median(t_real))
    rows = [
        row("truth + ideal IMU, full flight, wings level, normal gravity", m_today, "s"),
        row("truth + ideal IMU, full flight, coordinated, full gravity", m_real, "s"),
        row("truth, realistic / today's world", m_real / m_today, "x", 1.2),
    ]
    return rows + _whole_simulation(reps)


def _whole_simulation(reps: int) -> list[dict]:
    """A whole flight's simulation, truth and every sensor, paper vs realistic scenario.

    ``runner.simulate_flight`` of the paper's scenario against ``liverpool_toulouse_realistic``
    (alignment error, barometric errors, the EGM2008 error field of the flight, the coordinated
    full-gravity truth); a new flight index each repetition, so no flight's field is cached (the
    once-per-process regional set-up of the map error is warmed, as in a Monte Carlo worker).
    """
    from gravfg.runs import runner

    db = default_database()
    paper = config.load("liverpool_toulouse")
    real = config.load("liverpool_toulouse_realistic")
    runner.simulate_flight(paper, 100, db)
    runner.simulate_flight(real, 100, db)
    t_p, t_r = [], []
    for k in range(reps):
        trajectory.generate.cache_clear()
        t_p.append(median_time(lambda k=k: runner.simulate_flight(paper, k, db), 1))
        trajectory.generate.cache_clear()
        t_r.append(median_time(lambda k=k: runner.simulate_flight(real, k, db), 1))
    trajectory.generate.cache_clear()
    m_p, m_r = float(np.median(t_p)), float(np.median(t_r))
    return [
        row("simulate_flight, full flight, paper's world", m_p, "s"),
        row("simulate_flight, full flight, realistic world", m_r, "s"),
        row("simulation, realistic / paper's world", m_r / m_p, "x", 1.2),
    ]


if __name__ == "__main__":
    import sys

    from bench.__main__ import print_table

    print_table(run(quick="--quick" in sys.argv))
