"""Simulated sensor data for one flight: IMU, altimeter, gradiometer shots.

Simulation reads the truth and the gravity database; it never reads an estimator. Each
sensor has its own random stream spawned from ``(scenario.seed, flight_index)`` in a fixed
order, so changing, say, the gradiometer's phase noise leaves that flight's IMU and altimeter
draws unchanged (sweeps compare like with like).
"""

from __future__ import annotations

import numpy as np

from gravfg.config import Scenario
from gravfg.sim.imu import ImuErrors
from gravfg.streams import flight_streams
from gravfg.types import SensorData, ShotTruth, Truth


def altimeter_times(scenario: Scenario, n_imu: int, dt: float) -> np.ndarray:
    """Times of the altimeter readings over ``n_imu`` IMU intervals of ``dt`` seconds, s.

    One reading at the end of every ``1 / (altimeter.rate_hz * dt)`` IMU intervals (the
    scenario checks that this is a whole number).
    """
    step = int(round(1.0 / (scenario.altimeter.rate_hz * dt)))
    return np.arange(step, n_imu + 1, step) * dt


def shot_epochs(scenario: Scenario, n_epochs: int) -> np.ndarray:
    """Indices of the 1 s truth epochs (of ``n_epochs``) that carry a gradiometer shot.

    Every ``1 / gradiometer.rate_hz``-th epoch, the first one after the start.
    """
    every = int(round(1.0 / scenario.gradiometer.rate_hz))
    return np.arange(every, n_epochs, every)


def simulate(
    scenario: Scenario,
    truth: Truth,
    flight_index: int,
    *,
    database=None,
    gradiometer: bool = False,
) -> SensorData:
    """Simulate one flight's sensors: what the estimators see (:func:`simulate_recorded`)."""
    return simulate_recorded(
        scenario, truth, flight_index, database=database, gradiometer=gradiometer
    )[0]


def simulate_recorded(
    scenario: Scenario,
    truth: Truth,
    flight_index: int,
    *,
    database=None,
    gradiometer: bool = False,
) -> tuple[SensorData, ShotTruth | None]:
    """Simulate one flight's sensors, and keep the simulator's record of its shots apart.

    Parameters
    ----------
    scenario : Scenario
    truth : Truth
        From :func:`gravfg.sim.trajectory.generate`.
    flight_index : int
        Which Monte Carlo flight (selects the random streams).
    database : GravityDatabase, optional
        Needed when ``gradiometer`` is true: the field the gradiometer measures.
    gradiometer : bool
        Simulate gradiometer shots.

    Returns
    -------
    data : SensorData
        What the estimators see: no truth (the shots as the instrument reports them).
    shot_truth : ShotTruth or None
        The true phase difference and laser phase of every shot, for the flight's truth.
    """
    rng = flight_streams(scenario.seed, flight_index)
    errors = ImuErrors.draw(scenario.ins, rng["imu"])
    f, w = errors.measure(truth.f_ib_b, truth.omega_ib_b, rng["imu"])
    alt_cfg = scenario.altimeter
    t_alt = altimeter_times(scenario, truth.f_ib_b.shape[0], truth.dt)
    # Truth height at reading times: the route is flown at constant height.
    h_true = np.interp(t_alt, truth.t, truth.lla[:, 2])
    alt_h = h_true + alt_cfg.noise_m * rng["altimeter"].standard_normal(t_alt.size)
    shots = shot_truth = None
    if gradiometer:
        from gravfg.sim import gradiometer as gradiometer_mod

        if database is None:
            raise ValueError("simulate(gradiometer=True) needs a gravity database")
        at = shot_epochs(scenario, truth.t.size)
        lla = truth.lla[at]
        dgz = database.evaluate(lla[:, 0], lla[:, 1], lla[:, 2]).dgz_dz
        sim = gradiometer_mod.simulate_shots(
            truth.t[at], dgz, scenario.gradiometer, rng["gradiometer"]
        )
        shots, shot_truth = sim.measured, sim.truth
    data = SensorData(
        dt=truth.dt,
        f_ib_b=f,
        omega_ib_b=w,
        t_alt=t_alt,
        alt_h=alt_h,
        x0=truth.initial_state,
        shots=shots,
    )
    return data, shot_truth
