"""Gradiometer-ellipse likelihood factor: one shot's (S0, S1) against the predicted ellipse.

Model
-----
A shot measures the normalised pair ``(S0, S1)``, which lies (up to shot noise ``sigma_s``) on
the ellipse ``E(dphi) = {(sin u + b0, sin(u - dphi) + b1)}`` with the unknown common laser phase
``u`` and ``dphi = k_phase * dgz_dz(p)`` (see :mod:`gravfg.instrument`). The laser phase is
profiled out exactly: the error is the *signed* Euclidean distance from the measured pair to the
ellipse predicted at the shot position ``p`` (negative inside), which is smooth through the curve
and, to first order in the noise, the normal component of the signal noise, so its standard
deviation is ``sigma_s``.

The shot position is ``p = t + R @ offset_b`` for a Pose3 ``(R = C_eb, t = r_e)``; ``offset_b``
is the body-frame displacement of the shot from the keyframe (a lever arm, or the
IMU-predicted displacement when keyframes are sparser than shots).

Jacobian (1 x 6, tangent ``[w, v]``, ``R' = R Exp(w)``, ``t' = t + R v``)::

    a      = d_signed/d_dphi * k_phase * (d_north n_e + d_east e_e)      # d e / d p, ECEF
    H_rot  = offset_b x (R^T a),   H_trans = R^T a

The vertical derivative of ``dgz_dz`` (about 1.4e-12 s^-2 per m for the normal field, i.e.
1.4 mE/m) is neglected: the altimeter factor holds the height within metres, where it changes
the predicted gradient by a few mE against the ~5 E a shot resolves, and leaving it out keeps
the gradiometer from pulling on the vertical channel. Numerical derivatives of the error along
the local vertical therefore differ from the analytic (zero) ones by that amount.

The signed distance is smooth except inside the ellipse beyond its smallest radius of
curvature (``b^2 / a`` ~ 0.12 normalised units at dphi = 0.58 rad), where the nearest point
can jump; measured pairs lie within a few ``sigma_s`` = 1e-3 of the curve, far from that.

Outside the database's coverage the factor contributes nothing (error 0, Jacobian 0) unless
``strict=True``, in which case the database's ``OutsideCoverageError`` propagates (GTSAM
passes Python exceptions from callbacks through to the caller).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np
from numba import njit

from gravfg import instrument, platform
from gravfg.factors.altimeter import (
    _check_finite,
    _check_key,
    _check_noise,
    _check_sigma,
    _error_keys,
)
from gravfg.factors.geodesy import _basis, _check_r, _geodetic, geodetic_scalar, local_basis_scalar
from gravfg.instrument import _ellipse_distance_kernel


@dataclass(frozen=True)
class ShotModel:
    """Measurement model of one gradiometer shot.

    Attributes
    ----------
    k_phase : float
        Phase difference per vertical gradient, rad per s^-2 (``dphi = k_phase * dgz_dz``).
    sigma_s : float
        Standard deviation of the normalised signals (and of the signed distance).
    bias0, bias1 : float
        Signal biases: the centre of the ellipse, normalised units.
    atom_number : float
        Mean atom number N (for :func:`shot_sigma`).
    phase_noise : float
        Phase noise sigma_phi of interferometer 1, rad (for :func:`shot_sigma`).
    """

    k_phase: float
    sigma_s: float
    bias0: float = 0.0
    bias1: float = 0.0
    atom_number: float = 1.0e6
    phase_noise: float = 0.0

    def __post_init__(self):
        k = _check_finite("ShotModel.k_phase", self.k_phase)
        if k <= 0.0:
            raise ValueError(f"ShotModel.k_phase = {self.k_phase!r}: expected > 0 rad per s^-2")
        _check_sigma("ShotModel.sigma_s", self.sigma_s)
        _check_finite("ShotModel.bias0", self.bias0)
        _check_finite("ShotModel.bias1", self.bias1)
        for name in ("k_phase", "sigma_s", "bias0", "bias1"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @classmethod
    def from_config(cls, gradiometer_cfg) -> ShotModel:
        """Model of a :class:`gravfg.config.Gradiometer` configuration.

        ``k_phase = phase_scale(cfg)``, ``sigma_s = sigma_s(cfg)`` (atom shot noise and phase
        noise), biases ``cfg.bias_s0``, ``cfg.bias_s1``.
        """
        from gravfg.config import Gradiometer

        if not isinstance(gradiometer_cfg, Gradiometer):
            raise ValueError(
                f"gradiometer_cfg = {gradiometer_cfg!r}: expected a gravfg.config.Gradiometer, "
                f"got {type(gradiometer_cfg).__name__}"
            )
        return cls(
            k_phase=instrument.phase_scale(gradiometer_cfg),
            sigma_s=instrument.sigma_s(gradiometer_cfg),
            bias0=gradiometer_cfg.bias_s0,
            bias1=gradiometer_cfg.bias_s1,
            atom_number=gradiometer_cfg.atom_number,
            phase_noise=gradiometer_cfg.phase_noise_rad,
        )


def shot_sigma(s0, s1, dphi, model: ShotModel, floor: float = 0.05) -> np.ndarray:
    """Standard deviation of a shot's signed distance under the simulator's own noise.

    In the paper's signal model (eqs. 1-2) the atom-number noise multiplies each signal, so its
    standard deviation is ``|sin| / sqrt(N)``, and phase noise adds ``sigma_phi |cos|`` on
    interferometer 1. Projected on the ellipse's normal at the nearest point ``u*``
    (normal ``∝ (cos(u* - dphi), -cos u*)``)::

        var = (c1^2 s0^2 / N + c0^2 (s1^2 / N + sigma_phi^2 c1^2)) / (c0^2 + c1^2)

    with ``c0 = cos u*``, ``c1 = cos(u* - dphi)``, ``s0 = sin u*``, ``s1 = sin(u* - dphi)``.
    It ranges from 0.28 to 1 times ``1/sqrt(N)`` at dphi = 0.576 rad; the isotropic
    ``sigma_S = sqrt(1/N + sigma_phi^2)`` of the paper's filter is its upper envelope. ``u*``
    hardly moves with dphi, so a nominal dphi (a few E off) gives the same sigma.

    Parameters
    ----------
    s0, s1 : array_like, shape (m,)
        Measured normalised signals.
    dphi : array_like
        Nominal phase difference(s), rad (broadcast).
    model : ShotModel
    floor : float
        Lower bound as a fraction of ``model.sigma_s`` (guards against a zero variance).

    Returns
    -------
    ndarray, shape (m,)
    """
    model = _check_model(model)
    ed = instrument.ellipse_distance(s0, s1, dphi, model.bias0, model.bias1)
    u = np.asarray(ed.phi, dtype=np.float64)
    d = np.broadcast_to(np.asarray(dphi, dtype=np.float64), u.shape)
    var = instrument.signal_normal_variance(u, d, model.atom_number, model.phase_noise)
    return np.sqrt(np.maximum(var, (floor * model.sigma_s) ** 2))


def _check_model(model) -> ShotModel:
    if not isinstance(model, ShotModel):
        raise ValueError(f"model = {model!r}: expected a gravfg.factors.ShotModel")
    return model


def _check_database(database):
    if not callable(getattr(database, "evaluate", None)):
        raise ValueError(
            f"database = {database!r}: expected an object with evaluate(lat, lon, h, "
            "gradient=True, strict=...) (e.g. gravfg.maps.GravityDatabase)"
        )
    return database


def gradiometer_factor(
    pose_key: int,
    s0: float,
    s1: float,
    model: ShotModel,
    database,
    offset_b: np.ndarray | None = None,
    noise_model=None,
    strict: bool = False,
    error_key: int | None = None,
    error_row: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """Gradiometer-ellipse likelihood factor on one Pose3 (ECEF navigation frame).

    Parameters
    ----------
    pose_key : int
        Key of the ``gtsam.Pose3`` (R = C_eb, t = ECEF position, m).
    s0, s1 : float
        Measured normalised signals of the shot (finite: failed shots get no factor).
    model : ShotModel
        ``k_phase``, ``sigma_s`` and biases.
    database : GravityDatabase or compatible
        ``evaluate(lat, lon, h, gradient=True, strict=False)`` giving ``dgz_dz`` (s^-2) and
        ``d_north``, ``d_east`` (s^-2/m).
    offset_b : array_like, shape (3,), optional
        Body-frame displacement of the shot position from the pose origin, m (default zero).
    noise_model : gtsam.noiseModel.Base, optional
        Replaces the default ``Isotropic.Sigma(1, model.sigma_s)`` (e.g. a robust model); dim 1.
    strict : bool
        If True, a shot position outside the database raises ``OutsideCoverageError`` from the
        callback; if False (default) the factor then gives error 0 and a zero Jacobian.
    error_key : int, optional
        Key of a vector of error states (``gtsam`` Vector) of which ``error_row @ e`` (s^-2)
        is added to the map's ``dgz_dz``: the map-error state. Jacobian ``d_signed/d_dphi
        k_phase error_row``.
    error_row : array_like, shape (d,), optional
        With ``error_key``.

    Returns
    -------
    gtsam.CustomFactor
        Error: signed distance (normalised units) of ``(s0, s1)`` to ``E(k_phase dgz_dz(p))``,
        ``p = t + R offset_b``; Jacobian 1 x 6 (see the module notes).
    """
    key = _check_key(pose_key)
    m0 = _check_finite("s0", s0)
    m1 = _check_finite("s1", s1)
    model = _check_model(model)
    database = _check_database(database)
    if noise_model is None:
        noise_model = gtsam.noiseModel.Isotropic.Sigma(1, model.sigma_s)
    else:
        _check_noise(noise_model, 1)
    if offset_b is None:
        off = None
    else:
        off = np.asarray(offset_b, dtype=np.float64)
        if off.shape != (3,) or not np.all(np.isfinite(off)):
            raise ValueError(
                f"offset_b = {offset_b!r}: expected a finite body-frame vector of shape (3,), m"
            )
        if not np.any(off):
            off = None
    k_phase, b0, b1 = model.k_phase, model.bias0, model.bias1
    evaluate = database.evaluate
    strict = bool(strict)
    keys, row = _error_keys(key, error_key, error_row)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        pose = values.atPose3(this.keys()[0])
        p = pose.translation()
        if off is not None or H is not None:
            rot = pose.rotation().matrix()
            if off is not None:
                p = p + rot @ off
        lat, lon, h = geodetic_scalar(*p.tolist())
        mv = evaluate(lat, lon, h, gradient=H is not None, strict=strict)
        dgz = float(mv.dgz_dz)
        if not math.isfinite(dgz):  # outside coverage (strict=False)
            if H is not None:
                H[0] = np.zeros((1, 6))
                if row is not None:
                    H[1] = np.zeros((1, row.size))
            return np.zeros(1)
        if row is not None:
            dgz += float(row @ values.atVector(this.keys()[1]))
        ed = instrument.ellipse_distance(m0, m1, np.array([k_phase * dgz]), b0, b1)
        if H is not None:
            n_e, e_e, _ = local_basis_scalar(lat, lon)
            c = float(ed.d_signed_d_dphi[0]) * k_phase
            cn = c * float(mv.d_north)
            ce = c * float(mv.d_east)
            a = np.array(
                [cn * n_e[0] + ce * e_e[0], cn * n_e[1] + ce * e_e[1], cn * n_e[2] + ce * e_e[2]]
            )
            b = a @ rot  # R^T a
            j = np.zeros((1, 6))
            j[0, 3:] = b
            if off is not None:  # offset x (R^T a), written out: np.cross costs ~15 us
                j[0, 0] = off[1] * b[2] - off[2] * b[1]
                j[0, 1] = off[2] * b[0] - off[0] * b[2]
                j[0, 2] = off[0] * b[1] - off[1] * b[0]
            H[0] = j
            if row is not None:
                H[1] = (float(ed.d_signed_d_dphi[0]) * k_phase * row)[None, :]
        return np.array([float(ed.signed[0])])

    return gtsam.CustomFactor(noise_model, keys, error)


def gradiometer_residuals(
    r_e: np.ndarray,
    s0: np.ndarray,
    s1: np.ndarray,
    model: ShotModel,
    database,
    strict: bool = False,
    *,
    dgz_offset: np.ndarray | None = None,
    with_offset_jacobian: bool = False,
):
    """Batched gradiometer residuals and their ECEF Jacobians (unwhitened), for offline solves.

    Same model as :func:`gradiometer_factor` (vertical derivative of ``dgz_dz`` neglected).
    Chain into Pose3 Jacobians with :func:`gravfg.factors.position_to_pose_jacobian`.

    Parameters
    ----------
    r_e : array_like, shape (m, 3)
        ECEF shot positions, m.
    s0, s1 : array_like, shape (m,)
        Measured normalised signals (finite; leave failed shots out).
    model : ShotModel
    database : GravityDatabase or compatible
    strict : bool
        If True, positions outside the database raise ``OutsideCoverageError``; if False
        (default) their residual and Jacobian rows are 0.
    dgz_offset : array_like, shape (m,), optional
        Added to the map's ``dgz_dz`` at each shot, s^-2: the map-error state's estimate of
        what the map misses (default none).
    with_offset_jacobian : bool
        Also return ``d res / d dgz_offset`` (s^2), ``d_signed/d_dphi * k_phase``.

    Returns
    -------
    res : ndarray, shape (m,)
        Signed distances, normalised signal units (divide by ``model.sigma_s`` to whiten).
    jac : ndarray, shape (m, 3)
        ``d res / d r_e``, per m.
    jac_offset : ndarray, shape (m,)
        Only with ``with_offset_jacobian``: ``d res / d dgz_offset`` (0 outside coverage).
    """
    r = _check_r("r_e", r_e)
    if r.ndim != 2:
        raise ValueError(f"r_e: expected shape (m, 3), got {r.shape}")
    m = r.shape[0]
    sig = []
    for name, v in (("s0", s0), ("s1", s1)):
        a = np.asarray(v, dtype=np.float64)
        if a.shape != (m,):
            raise ValueError(f"{name}: expected shape ({m},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            bad = int(np.flatnonzero(~np.isfinite(a))[0])
            raise ValueError(f"{name}[{bad}] = {a[bad]!r}: expected finite signals (skip failed)")
        sig.append(a)
    model = _check_model(model)
    database = _check_database(database)
    off = None
    if dgz_offset is not None:
        off = np.asarray(dgz_offset, dtype=np.float64)
        if off.shape != (m,) or not np.all(np.isfinite(off)):
            raise ValueError(f"dgz_offset: expected {m} finite values (s^-2), got {off.shape}")
    lla = _geodetic(r)
    lat, lon = lla[:, 0], lla[:, 1]
    res, cn, ce, c = _shot_terms(lat, lon, lla[:, 2], sig[0], sig[1], model, database,
                                 bool(strict), off)  # fmt: skip
    n_e, e_e, _ = _basis(lat, lon)
    jac = cn[:, None] * n_e + ce[:, None] * e_e
    if with_offset_jacobian:
        return res, jac, c
    return res, jac


def _shot_terms(lat, lon, h, s0, s1, model: ShotModel, database, strict: bool, dgz_offset=None,
                gradient: bool = True):  # fmt: skip
    """Residuals of shots at geodetic points and their derivatives, unchecked.

    Returns ``res``, ``d res / d north``, ``d res / d east`` (per m; None without
    ``gradient``) and ``d res / d dgz_dz`` (s^2), each 0 outside coverage: the core of
    :func:`gradiometer_residuals` and of :func:`gravfg.factors.keyframe_factor`.
    """
    mv = database.evaluate(lat, lon, h, gradient=gradient, strict=strict)
    dgz = np.ascontiguousarray(mv.dgz_dz, dtype=np.float64).reshape(-1)
    n = dgz.size
    off = _NO_OFFSET if dgz_offset is None else np.ascontiguousarray(dgz_offset, np.float64)
    if gradient:
        dn = np.ascontiguousarray(mv.d_north, dtype=np.float64).reshape(-1)
        de = np.ascontiguousarray(mv.d_east, dtype=np.float64).reshape(-1)
    else:
        dn = de = dgz
    # (one compiled pass for every shot: the numpy form's dozen array operations and the
    # ellipse solver's argument checks cost more than the solve itself for a keyframe's shots)
    res, cn, ce, c = _shot_terms_kernel(
        dgz, dn, de, _signals(s0, n), _signals(s1, n), off, model.k_phase, model.bias0,
        model.bias1, bool(gradient),
    )  # fmt: skip
    if not gradient:
        return res, None, None, c
    return res, cn, ce, c


_NO_OFFSET = np.zeros(0)


def _signals(s, n: int) -> np.ndarray:
    if type(s) is np.ndarray and s.shape == (n,) and s.dtype == np.float64:
        return s  # (the keyframe factor's arrays, as they are)
    return np.ascontiguousarray(np.broadcast_to(np.asarray(s, np.float64), (n,)))


@njit(cache=True)
def _shot_terms_kernel(dgz, dn, de, s0, s1, off, k_phase, b0, b1, gradient):  # pragma: no cover
    """:func:`_shot_terms` after the map: ``res, cn, ce, c`` (0 where ``dgz`` is NaN).

    ``off``: the map-error offsets (empty: none). Each element as the numpy form computes it.
    """
    n = dgz.size
    ok = np.empty(n, dtype=np.bool_)
    dphi = np.empty(n)
    fill = 0.5 * math.pi / k_phase
    for i in range(n):
        ok[i] = np.isfinite(dgz[i])
        g = dgz[i] + off[i] if off.size else dgz[i]
        dphi[i] = k_phase * (g if ok[i] else fill)
    _, signed, _, der = _ellipse_distance_kernel(s0, s1, dphi, np.array([b0]), np.array([b1]), n)
    res = np.zeros(n)
    c = np.zeros(n)
    cn = np.zeros(n)
    ce = np.zeros(n)
    for i in range(n):
        if ok[i]:
            c[i] = der[i] * k_phase
            res[i] = signed[i]
            if gradient:
                cn[i] = c[i] * dn[i]
                ce[i] = c[i] * de[i]
    return res, cn, ce, c


def _platform_terms(
    lat, lon, h, s0, s1, model: ShotModel, database, C_eb, moments, tau,
    v_e=None, strict: bool = False, dgz_offset=None, gradient: bool = True,
):  # fmt: skip
    """A moving gradiometer's shot residuals at geodetic points and their derivatives, unchecked.

    The model of :mod:`gravfg.platform`: ``dphi = k_phase Gamma_eff``, ``Gamma_eff = dgz_dz
    w_DD(M_n) + <G_t, M_n> + rotation`` with ``M_n`` the axis moments in NED. A body-frame
    ``moments.M`` (strapdown; in the body frame of the keyframe ``tau`` s before the shot) is
    turned by the keyframe's attitude ``C_eb`` and the Earth's rotation over ``tau``:
    ``C_nb = C_ne Rz(-omega_ie tau) C_eb``. A NED ``moments.M`` (gimballed) takes its rotation
    term from the velocity ``v_e`` (ECEF, at the shot).

    Returns
    -------
    res, cn, ce, c, jrot, var
        Residuals; ``d res / d north``, ``d res / d east`` (per m; the vertical neglected as in
        :func:`gradiometer_residuals`); ``d res / d dgz_offset`` (s^2: ``d res / d Gamma_eff``
        times the axis's share of ``dg_z/dz``, :func:`gravfg.platform.dgz_weight`);
        ``d res / d w`` (m, 3)
        for the keyframe attitude ``C_eb Exp(w)`` (zero for a NED axis); the variance the
        axis adds to ``res`` (gyro errors, tilt), normalised units squared. ``cn, ce, jrot``
        are None without ``gradient``. Every output is 0 outside coverage.
    """
    ax = platform.axis_field(database, lat, lon, h, moments, C_eb, tau, v_e, dgz_offset,
                             gradient, strict)  # fmt: skip
    ok = ax.ok
    dphi = model.k_phase * np.where(ok, ax.g_eff, 0.5 * math.pi / model.k_phase)
    ed = instrument.ellipse_distance(s0, s1, dphi, model.bias0, model.bias1)
    c = np.where(ok, np.asarray(ed.d_signed_d_dphi) * model.k_phase, 0.0)
    res = np.where(ok, np.asarray(ed.signed), 0.0)
    var = c**2 * ax.variance
    if not gradient:
        return res, None, None, c * ax.wdd, None, var
    cn = c * ax.d_north
    ce = c * ax.d_east
    jrot = c[:, None] * ax.d_attitude
    return res, cn, ce, c * ax.wdd, jrot, var


def platform_residuals(
    r_e: np.ndarray,
    C_eb: np.ndarray,
    s0: np.ndarray,
    s1: np.ndarray,
    model: ShotModel,
    database,
    moments,
    tau=None,
    v_e: np.ndarray | None = None,
    strict: bool = False,
    *,
    dgz_offset: np.ndarray | None = None,
):
    """Batched residuals of a moving gradiometer's shots and their Jacobians (unwhitened).

    The model of :mod:`gravfg.platform` (:func:`_platform_terms`); the ideal mount's is
    :func:`gradiometer_residuals`.

    Parameters
    ----------
    r_e : array_like, shape (m, 3)
        ECEF shot positions, m.
    C_eb : array_like, shape (m, 3, 3)
        Attitude of the keyframe each shot is tied to (the shot's own when ``tau`` is 0).
    s0, s1 : array_like, shape (m,)
        Measured normalised signals (finite).
    model : ShotModel
    database : GravityDatabase or compatible (serving ``disturbance_tensor``)
    moments : gravfg.platform.AxisMoments
        Of these ``m`` shots (body moments in each keyframe's body frame).
    tau : array_like, shape (m,), optional
        Time from the keyframe to the shot, s (default 0).
    v_e : array_like, shape (m, 3), optional
        ECEF velocity at the shots: a NED (gimballed) axis's rotation term.
    strict : bool
    dgz_offset : array_like, shape (m,), optional
        Map-error offset added to ``dg_z/dz``, s^-2.

    Returns
    -------
    res : ndarray, shape (m,)
    jac : ndarray, shape (m, 3)
        ``d res / d r_e``.
    jrot : ndarray, shape (m, 3)
        ``d res / d w``, ``C_eb Exp(w)``.
    c : ndarray, shape (m,)
        ``d res / d dgz_offset``, s^2 (``d res / d Gamma_eff`` times the axis's share of
        ``dg_z/dz``).
    var : ndarray, shape (m,)
        Variance the axis adds to each residual, normalised units squared.
    """
    r = _check_r("r_e", r_e)
    m = r.shape[0]
    R = np.asarray(C_eb, dtype=np.float64)
    if R.shape != (m, 3, 3):
        raise ValueError(f"C_eb: expected shape ({m}, 3, 3), got {R.shape}")
    if len(moments) != m:
        raise ValueError(f"moments: expected {m} shots, got {len(moments)}")
    t = np.zeros(m) if tau is None else np.asarray(tau, dtype=np.float64)
    if moments.frame == "nav" and v_e is None:
        raise ValueError("platform_residuals: a NED (gimballed) axis needs the velocity v_e")
    lla = _geodetic(r)
    lat, lon = lla[:, 0], lla[:, 1]
    res, cn, ce, c, jrot, var = _platform_terms(
        lat, lon, lla[:, 2], np.asarray(s0, float), np.asarray(s1, float), _check_model(model),
        _check_database(database), R, moments, t, None if v_e is None else np.asarray(v_e, float),
        bool(strict), dgz_offset,
    )  # fmt: skip
    n_e, e_e, _ = _basis(lat, lon)
    jac = cn[:, None] * n_e + ce[:, None] * e_e
    return res, jac, jrot, c, var


def platform_gradiometer_factor(
    pose_key: int,
    s0: float,
    s1: float,
    model: ShotModel,
    database,
    moments,
    noise_model=None,
    strict: bool = False,
    v_e: np.ndarray | None = None,
) -> gtsam.CustomFactor:
    """Gradiometer-ellipse likelihood factor of a moving gradiometer's shot on one Pose3.

    The error is the signed distance of ``(s0, s1)`` to the ellipse of ``k_phase Gamma_eff``
    (:mod:`gravfg.platform`): the disturbance and normal tensors at the pose's position
    projected on the axis moments ``moments`` (one shot; body moments turned by the pose's
    attitude ``R = C_eb``), plus the rotation term. Jacobian 1 x 6, tangent ``[w, v]``:
    ``[d res / d w, R^T a]`` with ``a = d res / d p`` (ECEF; the tensor's smooth part by
    central differences over 50 m, ``dg_z/dz`` analytically, the vertical neglected) and the
    attitude's ``tr([w] (M_b G_b - G_b M_b))`` (:func:`gravfg.platform.attitude_jacobian`).

    Parameters
    ----------
    pose_key : int
    s0, s1 : float
    model : ShotModel
    database : GravityDatabase or compatible
    moments : gravfg.platform.AxisMoments
        Of this one shot (:meth:`~gravfg.platform.AxisMoments.take`).
    noise_model : gtsam.noiseModel.Base, optional
        Default ``Isotropic.Sigma(1, sigma_s)``; a caller modelling the axis's own errors
        passes ``sigma_s^2 + var`` with ``var`` from :func:`platform_residuals` at its estimate.
    strict : bool
    v_e : array_like, shape (3,), optional
        ECEF velocity, for a NED (gimballed) axis's rotation term.
    """
    key = _check_key(pose_key)
    m0 = _check_finite("s0", s0)
    m1 = _check_finite("s1", s1)
    model = _check_model(model)
    database = _check_database(database)
    if len(moments) != 1:
        raise ValueError(f"moments: expected one shot's, got {len(moments)}")
    v = None if v_e is None else np.asarray(v_e, dtype=np.float64).reshape(1, 3)
    if moments.frame == "nav" and v is None:
        raise ValueError("platform_gradiometer_factor: a NED (gimballed) axis needs v_e")
    a0, a1 = np.array([m0]), np.array([m1])
    tau0 = np.zeros(1)
    if noise_model is None:
        noise_model = gtsam.noiseModel.Isotropic.Sigma(1, model.sigma_s)
    else:
        _check_noise(noise_model, 1)
    strict = bool(strict)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        pose = values.atPose3(this.keys()[0])
        p = pose.translation()
        rot = pose.rotation().matrix()
        lat, lon, h = geodetic_scalar(*p.tolist())
        res, cn, ce, _, jrot, _ = _platform_terms(
            np.array([lat]), np.array([lon]), np.array([h]), a0, a1, model, database,
            rot[None], moments, tau0, v, strict, None, H is not None,
        )  # fmt: skip
        if H is not None:
            n_e, e_e, _ = local_basis_scalar(lat, lon)
            a = float(cn[0]) * np.asarray(n_e) + float(ce[0]) * np.asarray(e_e)
            j = np.zeros((1, 6))
            j[0, :3] = jrot[0]
            j[0, 3:] = a @ rot
            H[0] = j
        return np.array([float(res[0])])

    return gtsam.CustomFactor(noise_model, [key], error)
