"""Custom GTSAM factors for the smoother, each with analytic Jacobians, plus batched versions.

Navigation frame ECEF ('e'): a ``gtsam.Pose3`` is ``(R = C_eb, t = r_e)``; its tangent is
``[rotation (3, rad), translation (3, m)]`` with the translation perturbation in the body frame,
``t' = t + R dt``. Every factor's Jacobian is 1 x 6 or 3 x 6 with respect to that tangent.

Factors
-------
:func:`altimeter_factor`
    Geodetic height of the translation against the altimeter reading.
:func:`gradiometer_factor`
    Signed distance of a shot's (S0, S1) to the ellipse predicted from the gravity database at
    the shot position (laser phase profiled out).
:func:`keyframe_factor`
    Every altimeter reading and shot of one keyframe (at it and until the next, placed by the
    preintegrated motion) in one factor: one callback per keyframe.
:func:`max_mixture_factor`
    Max-mixture (Olson & Agarwal 2013) horizontal position prior from a
    :class:`GaussianMixture2D` fitted to the particle filter's cloud.

Jacobians (``u_e``, ``n_e``, ``e_e``: up, north, east unit vectors at the point; ``P``: first
two rows of ``C_en(origin)^T``):

- altimeter: ``[0, u_e^T R]``;
- gradiometer: ``a = d_signed/d_dphi * k_phase * (d_north n_e + d_east e_e)``,
  ``[offset_b x R^T a, R^T a]`` (vertical derivative of the gradient neglected);
- max-mixture: ``[[0, L_k^-1 P R], [0, 0]]``.

The ``*_residuals`` functions evaluate many residuals at once in numpy with Jacobians with
respect to the ECEF position (chain into Pose3 Jacobians with
:func:`position_to_pose_jacobian`), for offline Gauss-Newton loops that avoid one Python
callback per factor.
"""

from gravfg.factors.altimeter import altimeter_factor, altimeter_residuals
from gravfg.factors.geodesy import (
    geodetic,
    geodetic_height_and_gradient,
    local_frame,
    ne_basis,
    position_to_pose_jacobian,
)
from gravfg.factors.gradiometer import (
    ShotModel,
    gradiometer_factor,
    gradiometer_residuals,
    platform_gradiometer_factor,
    platform_residuals,
    shot_sigma,
)
from gravfg.factors.keyframe import KeyframeMeasurements, keyframe_factor
from gravfg.factors.mixture import GaussianMixture2D, max_mixture_factor, max_mixture_residuals

__all__ = [
    "GaussianMixture2D",
    "KeyframeMeasurements",
    "ShotModel",
    "shot_sigma",
    "altimeter_factor",
    "altimeter_residuals",
    "geodetic",
    "geodetic_height_and_gradient",
    "gradiometer_factor",
    "gradiometer_residuals",
    "platform_gradiometer_factor",
    "platform_residuals",
    "keyframe_factor",
    "local_frame",
    "max_mixture_factor",
    "max_mixture_residuals",
    "ne_basis",
    "position_to_pose_jacobian",
]
