"""The simulated world's truth: the route flown in the physics ``[world]`` asks for.

``[world] attitude`` chooses wings-level or coordinated flight; ``[world] imu_gravity = "full"``
makes the accelerometers feel the gravity disturbance vector of the *world's* map (the grid of
``[map_error] truth_database`` when the world is another grid, else the navigation map): the
same field the gradiometer measures, so the two sensors see one Earth. The estimators never
see any of it; they keep normal gravity.
"""

from __future__ import annotations

from gravfg.config import Scenario
from gravfg.sim import trajectory
from gravfg.sim.maperror import world_database
from gravfg.types import Truth


def felt_disturbance(scenario: Scenario, nav_db=None) -> trajectory.Disturbance | None:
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
