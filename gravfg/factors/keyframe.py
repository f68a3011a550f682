"""Keyframe measurement factor: every altimeter reading and shot tied to one keyframe, at once.

One ``CustomFactor`` carries all the measurements an online update adds to a keyframe: the
altimeter readings and gradiometer shots at the keyframe itself and between it and the next.
Each measurement at time ``tau`` after the keyframe is placed at the IMU-predicted position

    ``p = t + v tau + R offset_b + g tau^2 / 2``

(``R = C_eb``, ``t``: the Pose3; ``v``: the ECEF velocity; ``offset_b``: the body-frame double
integral of the specific force from the keyframe to the measurement; ``g``: gravitation plus
centrifugal acceleration at the keyframe, fixed when the factor is made), the same tie as the
batch smoother's (:mod:`gravfg.estimators.smoother.graph`). Coriolis over ``tau`` is neglected
(``omega_ie v tau^2``: 0.18 m at 5 s and 100 m/s, against a map that changes over kilometres).

Its error is the column of the altimeter residuals ``h(p) - h_meas`` (m) followed by the
shots' signed distances to their predicted ellipses (:mod:`gravfg.factors.gradiometer`),
evaluated together (the models of :func:`gravfg.factors.altimeter_residuals` and
:func:`gravfg.factors.gradiometer_residuals`; the placement and geodetic conversion, the shots'
rows and the Jacobians each one compiled pass over all rows, the map one query): one Python
callback per keyframe instead of one per measurement. Rows are whitened by their own sigmas
(a diagonal noise model).

Jacobians, per row with ``a = d res / d p`` (ECEF)::

    pose (rows x 6)      [offset_b x (R^T a), R^T a]      (gravfg.factors.position_to_pose_jacobian)
    velocity (rows x 3)  tau a
    error (rows x d)     altimeter: alt_row;  shot: d_signed/d_dphi k_phase map_row

The change of ``g`` with the position (3e-6 s^-2 per m) is neglected in the Jacobian, as it is
in the position: 4e-5 per metre at 5 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import gtsam
import numpy as np
from numba import njit

from gravfg.earth.geodesy import ecef_to_lla_kernel
from gravfg.factors.altimeter import _check_key, _check_noise
from gravfg.factors.gradiometer import (
    ShotModel,
    _check_database,
    _check_model,
    _platform_terms,
    _shot_terms,
)


def _rows(name: str, tau, offset_b, m: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.zeros(m) if tau is None else np.asarray(tau, dtype=np.float64).reshape(-1)
    o = np.zeros((m, 3)) if offset_b is None else np.asarray(offset_b, dtype=np.float64)
    if t.shape != (m,) or not _all_finite(t, 0.0):
        raise ValueError(f"{name} tau: expected {m} finite times >= 0 after the keyframe, s")
    if o.shape != (m, 3) or not _all_finite(o.reshape(-1)):
        raise ValueError(f"{name} offset_b: expected a finite array of shape ({m}, 3), m")
    return t, o


def _vector(value) -> np.ndarray:
    return np.zeros(0) if value is None else np.asarray(value, dtype=np.float64).reshape(-1)


#: The smallest float above 0: ``x >= _TINY`` is ``x > 0``.
_TINY = math.ulp(0.0)


def _sigmas(name: str, value, m: int) -> np.ndarray:
    if type(value) is float and math.isfinite(value) and value > 0.0:
        return np.full(m, value)  # (one sigma for every row)
    s = np.broadcast_to(np.asarray(value if value is not None else np.nan, dtype=np.float64), (m,))
    if not _all_finite(np.ascontiguousarray(s), _TINY):
        raise ValueError(f"{name} = {value!r}: expected standard deviations > 0 for {m} rows")
    return s


def _error_rows(alt_row, map_row) -> dict[str, np.ndarray]:
    """The rows of the error-state vector the altimeter and the shots read (given ones only)."""
    rows, d = {}, None
    for name, r in (("alt_row", alt_row), ("map_row", map_row)):
        if r is None:
            continue
        rr = np.atleast_1d(np.asarray(r, dtype=np.float64))
        if rr.ndim != 1 or not np.isfinite(rr).all() or (d and rr.size != d):
            raise ValueError(f"{name} = {r!r}: expected a finite vector of the states")
        d = rr.size
        rows[name] = rr
    if d is None:
        raise ValueError("error_key without alt_row or map_row: the factor reads no state")
    return rows


@dataclass(frozen=True, eq=False)
class KeyframeMeasurements:
    """The altimeter readings and shots of one keyframe, with what it takes to model them.

    Validated and converted to float arrays when made (a bad field raises ``ValueError``
    naming it); :func:`keyframe_factor` adds the keys.

    Attributes
    ----------
    alt_h : array_like, shape (ma,), optional
        Altimeter readings (ellipsoidal heights), m.
    alt_tau, alt_offset_b : array_like, optional
        Their times after the keyframe (s, default 0) and body-frame offsets (m, default 0).
    alt_sigma : float or array_like
        Their standard deviations, m.
    s0, s1 : array_like, shape (ms,), optional
        Measured normalised signals of the shots (finite: failed shots get no row).
    shot_tau, shot_offset_b : array_like, optional
        As for the altimeter.
    shot_sigma : float or array_like
        Standard deviations of the signed distances (normalised units).
    model : ShotModel
        Required with shots.
    database : GravityDatabase or compatible
        Vectorised ``evaluate(lat, lon, h, gradient=True, strict=...)``; required with shots.
    gravity_e : array_like, shape (3,), optional
        Gravitation plus centrifugal acceleration at the keyframe, ECEF, m/s^2; required when
        a measurement lies after the keyframe.
    noise_model : gtsam.noiseModel.Base, optional
        Replaces the diagonal model of the sigmas (e.g. a robust one), dimension ma + ms.
    alt_row, map_row : array_like, shape (d,), optional
        Read with an error key: ``alt_row @ e`` (m) is added to the height, ``map_row @ e``
        (s^-2) to the map's ``dgz_dz`` (a missing one reads no state).
    strict : bool
        As for :func:`gravfg.factors.gradiometer_factor` (outside coverage: 0 or raise).
    axes : gravfg.platform.AxisMoments, optional
        A moving gradiometer's axis for the ``ms`` shots (body moments in the keyframe's body
        frame): the shots' rows are then :func:`gravfg.factors.platform_residuals`' (the
        tensor on the axis, with the attitude's Jacobian added to the pose's rotation
        columns). The sigmas should include the axis's variance. None: the ideal ``dg_z/dz``.
    """

    alt_h: Any = None
    alt_tau: Any = None
    alt_offset_b: Any = None
    alt_sigma: Any = None
    s0: Any = None
    s1: Any = None
    shot_tau: Any = None
    shot_offset_b: Any = None
    shot_sigma: Any = None
    model: ShotModel | None = None
    database: Any = None
    gravity_e: Any = None
    noise_model: Any = None
    alt_row: Any = None
    map_row: Any = None
    strict: bool = False
    axes: Any = None
    #: the rows' sigmas, altimeter first (set when made)
    sigmas: np.ndarray = field(init=False, repr=False)
    _moving: bool = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        put = partial(object.__setattr__, self)
        h = _vector(self.alt_h)
        if not _all_finite(h):
            raise ValueError(
                "alt_h: expected finite altimeter readings (leave missing ones out), m"
            )
        ta, oa = _rows("altimeter", self.alt_tau, self.alt_offset_b, h.size)
        a0, a1 = _vector(self.s0), _vector(self.s1)
        ms = a0.size
        if a1.shape != (ms,) or not (_all_finite(a0) and _all_finite(a1)):
            raise ValueError(
                f"s0, s1: expected two finite arrays of {ms} signals (skip failed shots)"
            )
        ts, os_ = _rows("shot", self.shot_tau, self.shot_offset_b, ms)
        if self.axes is not None and len(self.axes) != ms:
            raise ValueError(f"axes: expected the moments of {ms} shots, got {len(self.axes)}")
        if h.size + ms == 0:
            raise ValueError("keyframe_factor: no altimeter reading and no shot")
        if ms:
            put("model", _check_model(self.model))
            put("database", _check_database(self.database))
        sig = [("alt_sigma", self.alt_sigma, h.size), ("shot_sigma", self.shot_sigma, ms)]
        put("sigmas", np.concatenate([_sigmas(name, v, m) for name, v, m in sig if m]))
        if self.noise_model is not None:
            _check_noise(self.noise_model, h.size + ms)
        arrays = dict(alt_h=h, alt_tau=ta, alt_offset_b=oa, s0=a0, s1=a1)
        arrays.update(shot_tau=ts, shot_offset_b=os_)
        for name, value in arrays.items():
            put(name, value)
        put("strict", bool(self.strict))
        put("_moving", bool(_any_positive(ta) or _any_positive(ts)))
        if self.moving and self.gravity_e is not None:
            g = np.asarray(self.gravity_e, dtype=np.float64)
            if g.shape != (3,) or not _all_finite(g):
                raise ValueError(
                    f"gravity_e = {self.gravity_e!r}: expected a finite ECEF vector, m/s^2"
                )
            put("gravity_e", g)

    @property
    def n_alt(self) -> int:
        """Number of altimeter rows."""
        return self.alt_h.size

    @property
    def n_shots(self) -> int:
        """Number of shot rows."""
        return self.s0.size

    @property
    def moving(self) -> bool:
        """Whether a measurement lies after the keyframe (the factor then reads a velocity)."""
        return self._moving


def keyframe_factor(
    pose_key: int,
    measurements: KeyframeMeasurements,
    *,
    velocity_key: int | None = None,
    error_key: int | None = None,
) -> gtsam.CustomFactor:
    """Altimeter and gradiometer terms of one keyframe in one factor (see the module notes).

    Parameters
    ----------
    pose_key : int
        Key of the keyframe's ``gtsam.Pose3`` (R = C_eb, t = ECEF position, m).
    measurements : KeyframeMeasurements
        The readings and shots, their times, the instrument constants and noise.
    velocity_key : int, optional
        Key of its ECEF velocity (``gtsam`` Vector3, m/s); required when a measurement lies
        after the keyframe (``tau > 0``).
    error_key : int, optional
        Key of the keyframe's error-state vector, read through ``measurements.alt_row`` and
        ``measurements.map_row``.

    Returns
    -------
    gtsam.CustomFactor
        Keys ``[pose, (velocity), (error)]``; error ``[h(p) - h_meas ..., signed ...]``.
    """
    key = _check_key(pose_key)
    m = measurements
    if not isinstance(m, KeyframeMeasurements):
        raise ValueError(f"measurements = {m!r}: expected a KeyframeMeasurements")
    noise_model = m.noise_model
    if noise_model is None:
        noise_model = gtsam.noiseModel.Diagonal.Sigmas(m.sigmas)
    g = np.zeros(3)
    keys = [key]
    if m.moving:
        if velocity_key is None or m.gravity_e is None:
            raise ValueError(
                "keyframe_factor: measurements after the keyframe (tau > 0) need velocity_key "
                "and gravity_e"
            )
        g = m.gravity_e
        keys.append(_check_key(velocity_key))
    rows = {}
    if error_key is not None:
        rows = _error_rows(m.alt_row, m.map_row)
        keys.append(_check_key(error_key))
    return gtsam.CustomFactor(noise_model, keys, _Rows(m, g, rows, keys).error)


class _Rows:
    """The error callback of one keyframe factor: every row placed and evaluated at once."""

    def __init__(self, m: KeyframeMeasurements, g: np.ndarray, rows: dict, keys: list) -> None:
        self.m = m
        self.keys = tuple(keys)  # (the factor's own: asking it costs a conversion per call)
        self.ma, self.ms = m.n_alt, m.n_shots
        self.moving = m.moving
        self.reads = bool(rows)
        self.ra = rows.get("alt_row") if self.ma else None
        self.rm = rows.get("map_row") if self.ms else None
        self.d_err = next(iter(rows.values())).size if rows else 0
        self.tau = np.ascontiguousarray(np.concatenate([m.alt_tau, m.shot_tau]))
        self.off = np.ascontiguousarray(np.concatenate([m.alt_offset_b, m.shot_offset_b]))
        # the measurements' positions relative to the keyframe, less the attitude-dependent part
        self.drift = self.tau[:, None] ** 2 * (0.5 * g)[None, :]
        #: the last call's (point, error, Jacobians or None): its values' bytes and outputs
        self._last: tuple | None = None

    def error(self, this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        ks = self.keys
        ma, ms = self.ma, self.ms
        pose = values.atPose3(ks[0])
        rot = pose.rotation().matrix()
        t = pose.translation()
        v = values.atVector(ks[1]) if self.moving else _ZERO3
        e = values.atVector(ks[-1]) if self.reads else None
        # iSAM2 often linearises a factor twice in a row at the same values: the last call's
        # outputs are then its outputs (the same function of the same bits)
        point = t.tobytes() + rot.tobytes() + v.tobytes() + (b"" if e is None else e.tobytes())
        last = self._last
        if last is not None and last[0] == point and (H is None or last[2] is not None):
            if H is not None:
                for i, h in enumerate(last[2]):
                    H[i] = h
            return last[1]
        lat, lon, hgt = _place(t, rot, v, self.tau, self.off, self.drift)
        res = np.empty(ma + ms)
        res[:ma] = hgt[:ma] - self.m.alt_h
        if self.ra is not None:
            res[:ma] += float(self.ra @ e)
        cn = ce = c = _EMPTY
        jrot = None
        if ms:
            res[ma:], cn, ce, c, jrot = self._shots(lat[ma:], lon[ma:], hgt[ma:], rot, v, e,
                                                    H is not None)  # fmt: skip
        jac = None
        if H is not None:
            jac = self._jacobians(lat, lon, cn, ce, c, rot, jrot)
            for i, h in enumerate(jac):
                H[i] = h
        self._last = (point, res, jac)
        return res

    def _shots(self, lat, lon, hgt, rot, v, e, jacobians: bool) -> tuple:
        """The shots' signed distances, map slopes, ``d res / d dgz_dz`` and attitude rows."""
        m, ms = self.m, self.ms
        dgz_off = None if self.rm is None else np.full(ms, float(self.rm @ e))
        if m.axes is None:
            res, cn, ce, c = _shot_terms(lat, lon, hgt, m.s0, m.s1, m.model, m.database,
                                         m.strict, dgz_off, jacobians)  # fmt: skip
            return res, cn, ce, c, None
        res, cn, ce, c, jrot, _ = _platform_terms(
            lat, lon, hgt, m.s0, m.s1, m.model, m.database, np.broadcast_to(rot, (ms, 3, 3)),
            m.axes, m.shot_tau, np.broadcast_to(v, (ms, 3)), m.strict, dgz_off, jacobians,
        )  # fmt: skip
        return res, cn, ce, c, jrot

    def _jacobians(self, lat, lon, cn, ce, c, rot, jrot) -> tuple:
        """The Jacobians with respect to the factor's keys, in their order."""
        ma, ms = self.ma, self.ms
        jac, jp = _jacobians(lat, lon, ma, cn, ce, rot, self.off)
        if jrot is not None:
            jp[ma:, :3] += jrot
        out = [jp]
        if self.moving:
            out.append(jac * self.tau[:, None])
        if self.reads:
            jerr = np.zeros((ma + ms, self.d_err))
            if self.ra is not None:
                jerr[:ma] = self.ra
            if self.rm is not None:
                jerr[ma:] = c[:, None] * self.rm[None, :]
            out.append(jerr)
        return tuple(out)


_ZERO3 = np.zeros(3)
_EMPTY = np.zeros(0)


@njit(cache=True)
def _all_finite(a, low=-math.inf):  # pragma: no cover - compiled
    """Whether every element of the float vector ``a`` is finite and at least ``low``.

    (One compiled pass: numpy's ``isfinite(a).all()`` costs a few microseconds on the few
    rows of a keyframe, and a keyframe's bundle checks a dozen arrays.)
    """
    for x in a:
        if not (math.isfinite(x) and x >= low):
            return False
    return True


@njit(cache=True)
def _any_positive(a):  # pragma: no cover - compiled
    """Whether some element of the float vector ``a`` is > 0."""
    for x in a:
        if x > 0.0:
            return True
    return False


@njit(cache=True)
def _place(t, rot, v, tau, off, drift):  # pragma: no cover - compiled
    """Geodetic coordinates (3, m) of the rows at ``t + v tau + rot off + drift``.

    (Latitudes, longitudes and heights each contiguous: the map reads them as they are.)
    """
    m = tau.size
    out = np.empty((3, m))
    for i in range(m):
        x = t[0] + v[0] * tau[i] + drift[i, 0]
        y = t[1] + v[1] * tau[i] + drift[i, 1]
        z = t[2] + v[2] * tau[i] + drift[i, 2]
        for j in range(3):
            x += rot[0, j] * off[i, j]
            y += rot[1, j] * off[i, j]
            z += rot[2, j] * off[i, j]
        out[0, i], out[1, i], out[2, i] = ecef_to_lla_kernel(x, y, z)
    return out


@njit(cache=True)
def _jacobians(lat, lon, ma, cn, ce, rot, off):  # pragma: no cover - compiled
    """``d res / d p`` and the pose Jacobian ``[off x (R^T a), R^T a]`` of every row.

    ``d res / d p`` (ECEF) is the up normal for the altimeter rows, the map slope for the shots.
    """
    m = lat.size
    jac = np.empty((m, 3))
    jp = np.empty((m, 6))
    for i in range(m):
        sl, cl = math.sin(lat[i]), math.cos(lat[i])
        so, co = math.sin(lon[i]), math.cos(lon[i])
        if i < ma:
            a0, a1, a2 = cl * co, cl * so, sl
        else:
            n, e = cn[i - ma], ce[i - ma]
            a0, a1, a2 = -n * sl * co - e * so, -n * sl * so + e * co, n * cl
        jac[i, 0], jac[i, 1], jac[i, 2] = a0, a1, a2
        b0 = rot[0, 0] * a0 + rot[1, 0] * a1 + rot[2, 0] * a2
        b1 = rot[0, 1] * a0 + rot[1, 1] * a1 + rot[2, 1] * a2
        b2 = rot[0, 2] * a0 + rot[1, 2] * a1 + rot[2, 2] * a2
        o0, o1, o2 = off[i, 0], off[i, 1], off[i, 2]
        jp[i, 0] = o1 * b2 - o2 * b1
        jp[i, 1] = o2 * b0 - o0 * b2
        jp[i, 2] = o0 * b1 - o1 * b0
        jp[i, 3], jp[i, 4], jp[i, 5] = b0, b1, b2
    return jac, jp
