"""The estimators, each a function ``(scenario, data, database, rng) -> Estimate``.

They see :class:`gravfg.types.SensorData` and the navigation map, never the truth or the
simulator. :mod:`gravfg.estimators.registry` names them and holds the one rule of which need a
gravity database.

- :mod:`gravfg.estimators.ins`: the unaided INS;
- :mod:`gravfg.estimators.ellipse_fit`: the standard method (a conic fitted to shots);
- :mod:`gravfg.estimators.pf`: the paper's bootstrap particle filter;
- :mod:`gravfg.estimators.smoother`: the GTSAM batch and iSAM2 smoothers.
"""
