"""gravfg: gravity-gradiometer-aided inertial navigation.

Conventions (written once, used everywhere)
-------------------------------------------
Units
    SI inside, radians for angles. Other units appear only at the edges (scenario files, CLI,
    reports) and then in the name: ``_deg``, ``_E`` (Eötvös, 1 E = 1e-9 s^-2), ``_ug``
    (micro-g), ``_dph`` (deg/h), ``_ppm``, ``_urad``.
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
    identical results.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
