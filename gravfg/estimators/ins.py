"""The unaided INS: the strapdown mechanisation with its vertical channel held by the altimeter."""

from __future__ import annotations

import numpy as np

from gravfg import strapdown
from gravfg.config import Scenario
from gravfg.types import Estimate, SensorData


def initial_sigmas(scenario: Scenario, data: SensorData) -> dict[str, np.ndarray]:
    """The 1-sigma uncertainty of ``data.x0`` every estimator is told.

    The data's own (a log's ``initial_state`` sigmas, or the simulator's ``[alignment]``),
    else the scenario's ``[alignment]`` sigmas: ``position`` (m, N E D), ``velocity`` (m/s,
    N E D), ``attitude`` (rad, about N, E, D), each shape (3,).
    """
    sig = data.x0_sigma if data.x0_sigma is not None else scenario.alignment.sigmas
    return {k: np.asarray(sig[k], float).reshape(3) for k in ("position", "velocity", "attitude")}


def run_ins(scenario: Scenario, data: SensorData, database=None, rng=None) -> Estimate:
    """Unaided INS (vertical channel held by the altimeter)."""
    loop = strapdown.AltimeterLoop(
        interval_s=1.0 / scenario.altimeter.rate_hz,
        time_constant_s=scenario.altimeter.loop_time_constant_s,
    )
    x = data.x0.copy()
    spe = int(round(1.0 / data.dt))
    states = strapdown.propagate(
        x, data.f_ib_b, data.omega_ib_b, data.dt, data.alt_h, data.steps_per_alt, loop, spe
    )
    states = np.vstack([data.x0[None], states])
    lla, _, _ = strapdown.unpack(states)
    t = np.arange(states.shape[0], dtype=float)
    # the INS may drift off a map that covers the route: NaN there, not an error mid-run
    dgz = None
    if database:
        dgz = database.evaluate(lla[:, 0], lla[:, 1], lla[:, 2], strict=False).dgz_dz
    return Estimate(t=t, lla=lla.copy(), dgz_dz=dgz)
