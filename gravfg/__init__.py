"""gravfg: gravity-gradiometer-aided inertial navigation.

Scripting, without the command line::

    import gravfg

    scenario = gravfg.load_scenario("liverpool_toulouse", {"route.duration_s": 600})
    db = gravfg.default_database()
    truth, data = gravfg.simulate_flight(scenario, 0, db)     # the world, and what sensors saw
    estimates = gravfg.run_estimators(scenario, data, ["ins", "pf", "batch"], db)
    flight = gravfg.compare(truth, estimates, gravfg.true_field(scenario, db, truth))
    results = gravfg.stack_flights([flight])                  # add more flights to the list
    summary, bound = gravfg.analyse(results, scenario, ["ins", "pf", "batch"], db)
    gravfg.radial_error_figure(results, ["ins", "pf", "batch"], "radial_error.png", bound=bound)

The names below are the public API; they load on first use, so ``import gravfg`` is cheap.
The layout behind them is ``docs/architecture.md``.

Conventions (written once, used everywhere)
-------------------------------------------
Units
    SI inside, radians for angles. Other units appear only at the edges (scenario files, CLI,
    reports) and then in the name: ``_deg``, ``_E`` (Eötvös, 1 E = 1e-9 s^-2), ``_ug``
    (micro-g), ``_dph`` (deg/h), ``_ppm``, ``_urad``. Conversion factors: :mod:`gravfg.units`.
Frames
    ``i`` inertial, ``e`` Earth-fixed (ECEF), ``n`` local navigation (North-East-Down),
    ``b`` body (x forward, y right, z down).
Rotations
    ``C_ab`` maps a vector from frame b into frame a: ``v_a = C_ab @ v_b``.
    ``omega_ab_c`` is the angular rate of frame b relative to frame a, resolved in c.
Position
    ``lla`` = (geodetic latitude rad, longitude rad, height m above the WGS84 ellipsoid).
Arrays
    Time first: shape ``(n, 3)`` for vectors, ``(n, 3, 3)`` for rotation matrices.
Gravity gradient
    ``dgz_dz`` is the vertical derivative of the downward component of gravity with z down,
    positive (about +3.08e-6 s^-2 at 3000 m). A "disturbance" is the part beyond the WGS84
    normal field.
GTSAM
    GTSAM's conventions (``nRb``, ``Pose3``, ``NavState``; navigation frame = ECEF in the
    smoother) appear only in :mod:`gravfg.estimators.smoother` and :mod:`gravfg.factors`.
Randomness
    Every random draw takes a ``numpy.random.Generator``; the same scenario and seed give
    identical results (:mod:`gravfg.streams`: one stream per sensor and estimator per flight).
"""

from __future__ import annotations

import importlib

from gravfg._version import __version__

#: The public API: name -> module that defines it (loaded on first access).
_API = {
    # scenarios
    "Scenario": "gravfg.config",
    "ScenarioError": "gravfg.config",
    "ESTIMATORS": "gravfg.config",
    "load_scenario": "gravfg.config",
    # plain values between the stages
    "Truth": "gravfg.types",
    "SensorData": "gravfg.types",
    "Shots": "gravfg.types",
    "Estimate": "gravfg.types",
    # the gravity map
    "GravityDatabase": "gravfg.maps",
    "default_database": "gravfg.maps",
    "MapError": "gravfg.maps",
    # the simulated world
    "simulate_flight": "gravfg.runs.runner",
    "true_field": "gravfg.runs.runner",
    # the estimators
    "run_estimators": "gravfg.estimators.registry",
    "available_estimators": "gravfg.estimators.registry",
    # evaluation and analysis
    "compare": "gravfg.analysis.evaluation",
    "stack_flights": "gravfg.analysis.evaluation",
    "route_bound": "gravfg.analysis.bound",
    "analyse": "gravfg.runs.outputs",
    "evaluate_flight": "gravfg.runs.runner",
    "run_flight": "gravfg.runs.runner",
    "run_montecarlo": "gravfg.runs.montecarlo",
    # flight logs
    "read_log": "gravfg.logs",
    "write_log": "gravfg.logs",
    "flight_groups": "gravfg.logs",
    # figures
    "radial_error_figure": "gravfg.report.figures",
    "nees_figure": "gravfg.report.figures",
    "envelope_figure": "gravfg.report.figures",
}
#: Public names that are another name in their module.
_RENAMED = {"load_scenario": "load", "run_montecarlo": "run"}

__all__ = ["__version__", *_API]


def __getattr__(name: str):
    """Load a public name from its module on first use (PEP 562)."""
    if name not in _API:
        raise AttributeError(f"module 'gravfg' has no attribute {name!r}")
    value = getattr(importlib.import_module(_API[name]), _RENAMED.get(name, name))
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
