"""The Earth model: WGS84 geometry, normal gravity and its gradient, rotations.

One model serves the whole package: the WGS84 normal potential (a level ellipsoid) expanded in
zonal harmonics J2..J8 plus the centrifugal potential. The truth trajectory, the strapdown INS,
the GTSAM smoother (which wants the *gravitation*, without the centrifugal part) and the gravity
database's normal gradient all call these functions, so an error-free IMU reproduces the truth
in every mechanisation. Magnitude on the ellipsoid: Somigliana's closed form to 1e-9 m/s^2.

- :mod:`gravfg.earth.geodesy`: defining constants, radii of curvature, geodetic <-> ECEF (the
  one conversion, vectorised, with scalar and numba twins for callbacks and loops; pyproj is
  its test reference), ``C_en``, Earth and transport rates, horizontal differences in metres;
- :mod:`gravfg.earth.gravity`: normal gravity (NED), gravitation (ECEF), the vertical normal
  gradient and the full normal tensor (NED, analytic), the Schuler period;
- :mod:`gravfg.earth.rotations`: Rodrigues, SO(3) log, Euler angles, allocation-free kernels.

Scalar kernels (``_kernel`` suffix) are numba-compiled so the 100 Hz loops can call them; the
public functions are vectorised numpy wrappers. Angles in radians, lengths in metres.
"""

from gravfg.earth.geodesy import (
    E2,
    GM,
    OMEGA_E,
    A,
    B,
    C_en,
    F,
    earth_rate_n,
    earth_rate_n_kernel,
    ecef_to_lla,
    ecef_to_lla_scalar,
    horizontal_error_ne,
    lla_to_ecef,
    lla_to_ecef_kernel,
    radii,
    radii_kernel,
    transport_rate_n,
    transport_rate_n_kernel,
)
from gravfg.earth.gravity import (
    GAMMA_E,
    J_EVEN,
    gravitation_e,
    gravitation_e_kernel,
    gravity_n,
    gravity_n_kernel,
    normal_gradient,
    normal_gradient_kernel,
    normal_gravity,
    normal_tensor_n,
    schuler_period,
)
from gravfg.earth.rotations import euler_from_C_nb, yaw_to_C_nb

__all__ = [
    "A", "B", "E2", "F", "GM", "OMEGA_E", "GAMMA_E", "J_EVEN",
    "C_en", "earth_rate_n", "earth_rate_n_kernel", "ecef_to_lla", "ecef_to_lla_scalar",
    "horizontal_error_ne",
    "lla_to_ecef", "lla_to_ecef_kernel", "radii", "radii_kernel", "transport_rate_n",
    "transport_rate_n_kernel", "gravitation_e", "gravitation_e_kernel", "gravity_n",
    "gravity_n_kernel", "normal_gradient", "normal_gradient_kernel", "normal_gravity",
    "normal_tensor_n",
    "schuler_period", "euler_from_C_nb", "yaw_to_C_nb",
]  # fmt: skip
