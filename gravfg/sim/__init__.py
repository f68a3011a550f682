"""The simulated world: truth trajectory, IMU errors, sensors and the field the gradiometer sees.

Nothing here imports an estimator. The estimators receive :class:`gravfg.types.SensorData`
only; the truth (:class:`gravfg.types.Truth`) goes to the evaluation.

- :mod:`gravfg.sim.trajectory`: the truth on the WGS84 geodesic and its ideal IMU;
- :mod:`gravfg.sim.imu`: the paper's Table 1 error model;
- :mod:`gravfg.sim.gradiometer`: the shot simulator;
- :mod:`gravfg.sim.maperror`: the field the gradiometer measures when the map is wrong;
- :mod:`gravfg.sim.sensors`: one flight's sensor data from its truth.
"""
