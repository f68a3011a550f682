"""The simulated world's truth: the route flown in the physics ``[world]`` asks for.

``[world] attitude`` chooses wings-level or coordinated flight; ``[world] imu_gravity = "full"``
makes the accelerometers feel the gravity disturbance vector of the *world's* map (the grid of
``[map_error] truth_database`` when the world is another grid, else the navigation map): the
same field the gradiometer measures, so the two sensors see one Earth. The estimators never
see any of it; they keep normal gravity.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from gravfg.config import Scenario
from gravfg.sim import trajectory
from gravfg.sim.maperror import world_map_config
from gravfg.types import Truth

_WORLD_DATABASES: dict[str, object] = {}


def world_database(scenario: Scenario, nav_db=None):
    """The grid the world's gravity comes from (cached per configuration).

    ``[map_error] kind = "truth_database"``: that grid, with the navigation map's layers and
    scale; otherwise the navigation map (``nav_db``, or the scenario's ``[map]`` when None).
    """
    from gravfg.maps import GravityDatabase

    if scenario.map_error.kind != "truth_database" and nav_db is not None:
        return nav_db
    other = scenario.map_error.kind == "truth_database"
    cfg = world_map_config(scenario) if other else scenario.map
    base = Path(scenario.source).parent
    key = repr((cfg, str(base)))
    if key not in _WORLD_DATABASES:
        if len(_WORLD_DATABASES) >= 4:
            _WORLD_DATABASES.clear()
        _WORLD_DATABASES[key] = GravityDatabase.from_config(cfg, base_dir=base)
    return _WORLD_DATABASES[key]


def felt_disturbance(
    scenario: Scenario, nav_db=None
) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None:
    """The gravity disturbance the IMU feels (NED, m/s^2, of lat, lon rad and h m), or None."""
    if scenario.world.imu_gravity != "full":
        return None
    return world_database(scenario, nav_db).gravity_disturbance


def world_truth(scenario: Scenario, nav_db=None) -> Truth:
    """The truth of ``scenario``'s route in its ``[world]`` (the paper's world by default).

    Positions and velocities are the same in every world; the attitude and the ideal IMU
    differ (:func:`gravfg.sim.trajectory.generate`).
    """
    return trajectory.generate(
        scenario.route,
        scenario.ins,
        attitude=scenario.world.attitude,
        disturbance=felt_disturbance(scenario, nav_db),
    )
