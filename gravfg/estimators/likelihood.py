"""The gradiometer shot's likelihood at candidate horizontal positions (PF and MPF).

One shot ``(s0, s1)`` against the map at each candidate position: the database gives
``dg_z/dz`` there, hence a candidate ellipse; the log-likelihood is ``-d^2 / (2 sigma_S^2)``
with ``d`` the exact point-to-ellipse distance (:func:`gravfg.instrument.ellipse_distance`)
and ``sigma_S = sqrt(1/N + sigma_phi^2)`` (paper, section 4). The map's own error may widen
it (``map_error = "white"``) or be a per-candidate offset (``"markov"``, the PF's ninth
column); the formulas are in :mod:`gravfg.estimators.pf`, whose behaviour this module keeps
bit for bit. Candidates are corrections ``(dN, dE)`` (m) added to a running INS solution.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from gravfg import earth, platform
from gravfg.config import MAP_ERROR_MODELS, Gradiometer
from gravfg.instrument import ellipse_distance, phase_scale, sigma_s, signal_normal_variance
from gravfg.maps.accuracy import GradientErrorModel

#: The shot noise models: the paper's isotropic ``sigma_S`` (the PF's) or the signal model's
#: own noise normal to the ellipse (:func:`gravfg.instrument.signal_normal_variance`).
SHOT_NOISE_MODELS = ("isotropic", "signal")
#: Floor of the signal model's sigma, as a fraction of ``sigma_S`` (the smoother's factor's).
SIGNAL_FLOOR = 0.05
#: Grid step of :func:`marginal_loglik` in the phase difference, as a fraction of the smaller
#: of ``sigma_S`` and the prediction's phase sigma: the distance's Gaussian in the phase (width
#: ``sigma_S / |d d/d dphi|`` >= ``sigma_S``) and the prediction's both get two nodes per sigma.
MARGINAL_STEP = 0.5
#: Half-width of :func:`marginal_loglik`'s Gaussian kernel, in the prediction's phase sigmas.
MARGINAL_REACH = 6.0
#: Below this departure from isotropy (any element) a moving axis's ``Mw`` sees less than
#: 1e-12 of the disturbance tensor (~1e-20 s^-2 against tens of E): it is not evaluated.
ISOTROPIC_TOL = 1e-12


_NO_EXTRA = np.zeros(0)


@njit(cache=True)
def _signal_loglik(d, u, dphi, n_atoms, phase_noise, floor_var, s2, extra):
    """``shot_noise = "signal"``'s log-likelihood in one pass, -inf where not finite.

    :func:`gravfg.instrument.signal_normal_variance` at ``(u, dphi)`` floored at
    ``floor_var``, plus ``extra`` (per candidate; empty: none), then ``-d^2 / (2 var) -
    log(var / s2) / 2``: the numpy form's operations in its order, without its dozen
    temporaries (the sines and cosines may differ from numpy's in the last bit).
    """
    n = d.shape[0]
    out = np.empty(n)
    pn2 = phase_noise**2
    for i in range(n):
        c0 = math.cos(u[i])
        c1 = math.cos(u[i] - dphi[i])
        a0 = math.sin(u[i])
        a1 = math.sin(u[i] - dphi[i])
        v = (c1 * c1 * (a0 * a0) / n_atoms + c0 * c0 * (a1 * a1 / n_atoms + pn2 * (c1 * c1))) / (
            c0 * c0 + c1 * c1
        )
        if v < floor_var:  # NaN stays NaN, as np.maximum
            v = floor_var
        if extra.shape[0]:
            v = v + extra[i]
        ll = -0.5 * (d[i] * d[i]) / v - 0.5 * math.log(v / s2)
        out[i] = ll if math.isfinite(ll) else -np.inf
    return out


@njit(cache=True)
def _convolve_log(f, kernel, n_out):
    """``log(sum_m f[i + m] kernel[m])`` for ``i < n_out`` (-inf where it is 0): direct, exact."""
    nk = kernel.shape[0]
    out = np.empty(n_out)
    for i in range(n_out):
        acc = 0.0
        for m in range(nk):
            acc += f[i + m] * kernel[m]
        out[i] = math.log(acc) if acc > 0.0 else -np.inf
    return out


def marginal_loglik(
    s0,
    s1,
    dphi,
    bias0,
    bias1,
    sigma_s: float,
    sigma_phi: float,
    var_lin: float = 0.0,
    signal: tuple[float, float, float] | None = None,
) -> np.ndarray:
    """The shot's log-likelihood with the predicted phase's error marginalised, not linearised.

    A moving axis's predicted phase difference ``dphi`` carries an error of sigma
    ``sigma_phi`` (rad: the gyros' noise, the tilt at one shot; hundreds of E, tenths of a radian,
    in gusts), against the shot's ``sigma_S`` of 5 E. The linearised variance
    ``sigma_S^2 + (d d/d dphi sigma_phi)^2`` at the prediction fails at such a spread: where
    the measured pair is farthest from the ellipses (``d`` at a maximum in ``dphi``) the slope
    vanishes, and a candidate whose prediction falls there is told ``d`` is known to
    ``sigma_S`` although a fraction of ``sigma_phi`` away the pair lies on the ellipse (and
    its normaliser favours it by up to ``log(sigma_phi / sigma_S)``). Here the likelihood is
    the convolution

        L(dphi) = int exp(-d(dphi + e)^2 / (2 v)) sqrt(sigma_S^2 / v) N(e; 0, sigma_phi^2) de

    with ``v = sigma_S^2 + (d d/d dphi)^2 var_lin`` (``var_lin``: errors whose variance is
    bookkeeping rather than one shot's spread, the equivalent white of errors shared between
    shots, kept linearised in the distance's variance). With ``signal`` the shot's noise
    ``sigma_S^2`` in ``v`` is the signal model's instead, at each node's nearest point
    (:func:`gravfg.instrument.signal_normal_variance`, floored), the normaliser still against
    ``sigma_S^2``. It is evaluated once per shot on a grid in ``dphi`` (step ``MARGINAL_STEP
    min(sigma_n, sigma_phi)``, ``sigma_n`` the smallest noise sigma on the grid, ``sigma_S``
    under the isotropic noise; the kernel to ``MARGINAL_REACH sigma_phi``) over the
    candidates' span and its log interpolated at each. Where ``d`` is linear in ``dphi`` over
    the kernel it is the linearised form, ``-d^2 / (2 var) - log(var / sigma_S^2) / 2`` (the
    same normalisation).

    Parameters
    ----------
    s0, s1, bias0, bias1 : float
        The shot's normalised signals and the ellipse's centre.
    dphi : ndarray, shape (n,)
        Each candidate's predicted phase difference, rad (NaN: off the map).
    sigma_s, sigma_phi : float
        The shot's noise (normalised units) and the prediction's own phase sigma (rad).
    var_lin : float
        Phase variance (rad^2) added to the distance's through its slope, linearised.
    signal : (float, float, float), optional
        ``(atom_number, phase_noise, floor_var)``: the signal model's shot noise
        (``shot_noise = "signal"``); None: the isotropic ``sigma_S^2``.

    Returns
    -------
    ndarray, shape (n,)
        -inf where ``dphi`` is not finite or the likelihood underflows.
    """
    dphi = np.asarray(dphi, float)
    out = np.full(dphi.shape, -np.inf)
    ok = np.isfinite(dphi)
    if not ok.any() or not np.isfinite(s0) or not np.isfinite(s1):
        return out

    def noise(ed, at):
        """The shot's own noise variance at the ellipses ``at`` (nearest points ``ed.phi``)."""
        if signal is None:
            return sigma_s**2
        n_atoms, phase_noise, floor_var = signal
        return np.maximum(signal_normal_variance(ed.phi, at, n_atoms, phase_noise), floor_var)

    if not sigma_phi > 0.0:
        at = np.ascontiguousarray(dphi[ok])
        ed = ellipse_distance(s0, s1, at, bias0, bias1)
        v = noise(ed, at) + ed.d_signed_d_dphi**2 * var_lin
        out[ok] = -0.5 * ed.distance**2 / v - 0.5 * np.log(v / sigma_s**2)
        return out
    lo, hi = float(dphi[ok].min()), float(dphi[ok].max())

    def grid_at(h):
        reach = int(math.ceil(MARGINAL_REACH * sigma_phi / h))
        n_out = int(math.ceil((hi - lo) / h)) + 2
        grid = lo + h * (np.arange(n_out + 2 * reach) - reach)
        return reach, n_out, grid, ellipse_distance(s0, s1, grid, bias0, bias1)

    h = MARGINAL_STEP * min(sigma_s, sigma_phi)
    reach, n_out, grid, ed = grid_at(h)
    var_n = noise(ed, grid)
    if signal is not None:  # the signal model's noise may be below sigma_S: a finer grid
        h_n = MARGINAL_STEP * min(math.sqrt(float(np.min(var_n))), sigma_phi)
        if h_n < h:
            h = h_n
            reach, n_out, grid, ed = grid_at(h)
            var_n = noise(ed, grid)
    v = var_n + ed.d_signed_d_dphi**2 * var_lin
    q = 0.5 * ed.distance**2 / v + 0.5 * np.log(v / sigma_s**2)
    q0 = float(q.min())
    kernel = np.exp(-0.5 * (h * np.arange(-reach, reach + 1) / sigma_phi) ** 2)
    kernel /= kernel.sum()
    log_l = _convolve_log(np.exp(-(q - q0)), kernel, n_out)  # at lo + h * (0 .. n_out - 1)
    x = (dphi[ok] - lo) / h
    i = np.minimum(np.floor(x).astype(np.int64), n_out - 2)
    f = x - i
    # log L is smooth (near a parabola) on the scale of the nodes: interpolated linearly
    with np.errstate(invalid="ignore"):
        ll = (1.0 - f) * log_l[i] + f * log_l[i + 1] - q0
    out[ok] = np.where(np.isfinite(ll), ll, -np.inf)
    return out


def candidate_positions(ne: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Latitude and longitude (rad) of the INS state ``x`` moved by ``ne[:, 0:2]`` (m N, E).

    Parameters
    ----------
    ne : ndarray, shape (n, >= 2)
        North and east corrections in the first two columns, m.
    x : ndarray, shape (15,)
        Packed INS state (:mod:`gravfg.strapdown`).
    """
    lat, lon, h = x[0], x[1], x[2]
    r_n, r_e = earth.radii_kernel(lat)
    return _moved(np.asarray(ne, float), float(lat), float(lon), r_n + h, (r_e + h) * math.cos(lat))


@njit(cache=True)
def _moved(ne, lat, lon, m_per_rad_n, m_per_rad_e):
    """``lat + ne[:, 0] / m_per_rad_n``, ``lon + ne[:, 1] / m_per_rad_e`` in one pass."""
    n = ne.shape[0]
    out_lat, out_lon = np.empty(n), np.empty(n)
    for i in range(n):
        out_lat[i] = lat + ne[i, 0] / m_per_rad_n
        out_lon[i] = lon + ne[i, 1] / m_per_rad_e
    return out_lat, out_lon


@njit(cache=True)
def _isotropic_loglik(d, sigma):
    """``-(d / sigma)^2 / 2``, -inf where that is not finite: the numpy form's operations."""
    out = np.empty(d.shape[0])
    for i in range(d.shape[0]):
        q = d[i] / sigma
        ll = -0.5 * (q * q)
        out[i] = ll if math.isfinite(ll) else -np.inf
    return out


@dataclass
class ShotLikelihood:
    """Log-likelihood of one gradiometer shot at candidate positions.

    Parameters
    ----------
    gradiometer : Gradiometer
        The instrument's constants (phase scale, ``sigma_S``, signal biases, shot rate).
    database : GravityDatabase
        The navigation map (anything with ``evaluate(lat, lon, h, gradient, strict)``).
    map_error : str
        ``"ignore"``, ``"white"`` or ``"markov"`` (:data:`gravfg.config.MAP_ERROR_MODELS`).
    map_model : GradientErrorModel, optional
        The map's stated error; required unless ``map_error`` is ``"ignore"``.
    shot_noise : str
        ``"isotropic"`` (the paper's and the PF's ``sigma_S``) or ``"signal"``: each
        candidate's variance the signal model's normal variance at its nearest point
        (:func:`gravfg.instrument.signal_normal_variance`, floored at ``SIGNAL_FLOOR
        sigma_S``), with the normaliser ``-log(var / sigma_S^2) / 2`` (it differs between
        candidates). Not with ``"markov"``.
    axes : gravfg.platform.ShotAxes, optional
        A moving gradiometer's axis, shot by shot (:func:`gravfg.platform.estimator_axes`):
        the candidates' ellipses are then those of ``Gamma_eff`` (the tensor projected on the
        axis plus the rotation term) with its variance (gyro errors, tilt). The shot's own
        part of it (:meth:`gravfg.platform.ShotAxes.shot_variance`, hundreds of E in gusts)
        is marginalised (:func:`marginal_loglik`, with either shot noise), the
        equivalent-white excess of the errors shared between shots (and the map's under
        ``"white"``) added to the distance's variance, linearised. None: the ideal
        ``dg_z/dz``.
    """

    gradiometer: Gradiometer
    database: object
    map_error: str = "ignore"
    map_model: GradientErrorModel | None = None
    shot_noise: str = "isotropic"
    axes: object = None

    def __post_init__(self) -> None:
        g = self.gradiometer
        if self.map_error not in MAP_ERROR_MODELS:
            raise ValueError(
                f"map_error = {self.map_error!r}: expected one of {list(MAP_ERROR_MODELS)}"
            )
        if self.shot_noise not in SHOT_NOISE_MODELS:
            raise ValueError(
                f"shot_noise = {self.shot_noise!r}: expected one of {list(SHOT_NOISE_MODELS)}"
            )
        self.k_phase = phase_scale(g)
        self._tensor_db = None
        self.sigma_s = sigma_s(g)
        self.bias = (g.bias_s0, g.bias_s1)
        self.shot_interval_s = 1.0 / g.rate_hz
        if self.map_error != "ignore" and self.map_model is None:
            raise ValueError(
                f"pf.map_error = {self.map_error!r} needs the map's stated error (map_model)"
            )

    def white_variance(self, d_signed_d_dphi: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Per-candidate variance of ``d`` under ``"white"``, normalised signal units squared.

        ``sigma_S^2 + N_c (d_signed_d_dphi k_phase sigma_map)^2``, ``N_c`` the map model's
        equivalent-white inflation over the nominal shot interval at the INS ground speed.
        """
        return self.sigma_s**2 + d_signed_d_dphi**2 * self.white_phase_variance(x)

    def white_phase_variance(self, x: np.ndarray) -> float:
        """The map's stated error in the phase under ``"white"``, rad^2.

        ``N_c (k_phase sigma_map)^2``: :meth:`white_variance`'s, before the distance's slope.
        """
        n_c = self.map_model.white_inflation(math.hypot(x[3], x[4]) * self.shot_interval_s)
        return n_c * (self.k_phase * self.map_model.sigma) ** 2

    def _signal_noise(self) -> tuple[float, float, float] | None:
        """:func:`marginal_loglik`'s ``signal`` under ``"signal"``; None under ``"isotropic"``."""
        if self.shot_noise != "signal":
            return None
        g = self.gradiometer
        return float(g.atom_number), float(g.phase_noise_rad), (SIGNAL_FLOOR * self.sigma_s) ** 2

    def loglik(
        self,
        ne: np.ndarray,
        x: np.ndarray,
        s0: float,
        s1: float,
        offset: np.ndarray | None = None,
        *,
        j: int | None = None,
    ) -> np.ndarray:
        """Log-likelihood of the shot ``(s0, s1)`` for each candidate (-inf off the map).

        Parameters
        ----------
        ne : ndarray, shape (n, >= 2)
            Candidate corrections, north and east (m), in the first two columns.
        x : ndarray, shape (15,)
            Packed INS state the corrections apply to.
        s0, s1 : float
            The shot's normalised signals.
        offset : ndarray, shape (n,), optional
            Each candidate's map offset in ``dg_z/dz`` (s^-2), under ``"markov"``.
        j : int, optional
            The shot's index in the flight's shots: with :attr:`axes`, its axis.

        Returns
        -------
        ndarray, shape (n,)
            ``"ignore"`` (and ``"markov"`` with its offset): ``-d^2 / (2 sigma_S^2)``;
            ``"white"``: ``-d^2 / (2 var) - log(var / sigma_S^2) / 2`` with
            :meth:`white_variance` (it differs between candidates, so the normaliser stays);
            ``shot_noise = "signal"``: the same with the signal model's variance (plus the
            white map term).
        """
        lat, lon = candidate_positions(ne, x)
        dgz = self.database.evaluate(lat, lon, x[2], gradient=False, strict=False).dgz_dz
        if offset is not None:
            dgz = dgz + offset
        var_axis = var_g = None
        if self.axes is not None and j is not None:
            a, Mw, w, var_g = self.axes.candidates(j, x)
            dgz = a + w * dgz
            # the disturbance tensor is trace-free: an isotropic Mw sees none of it (a gimbal's
            # expected axis, diag(s^2, s^2, 1 - 2 s^2), less w on DD is s^2 I exactly)
            dev = Mw - np.trace(Mw) / 3.0 * np.eye(3)
            if np.max(np.abs(dev)) > ISOTROPIC_TOL:
                if self._tensor_db is None:
                    self._tensor_db = platform.tensor_source(self.database)
                dgz = dgz + self._tensor_db.disturbance_projection(lat, lon, x[2], Mw, False)
        dphi = self.k_phase * dgz
        if var_g is not None:
            # a moving axis: the shot's own prediction error (tenths of a radian in gusts)
            # marginalised; the shared errors' equivalent-white excess kept linearised
            var_own = self.axes.shot_variance(j, x)
            if var_own > 0.0:
                var_lin = self.k_phase**2 * max(var_g - var_own, 0.0)
                if self.map_error == "white":
                    var_lin += self.white_phase_variance(x)
                return marginal_loglik(
                    s0, s1, dphi, self.bias[0], self.bias[1], self.sigma_s,
                    self.k_phase * math.sqrt(var_own), var_lin, self._signal_noise(),
                )  # fmt: skip
        ed = ellipse_distance(s0, s1, dphi, self.bias[0], self.bias[1])
        d = ed.distance
        if self.axes is not None and j is not None:
            var_axis = (ed.d_signed_d_dphi * self.k_phase) ** 2 * var_g
        if var_axis is not None:
            if self.shot_noise == "signal":
                g = self.gradiometer
                var = np.maximum(
                    signal_normal_variance(ed.phi, dphi, g.atom_number, g.phase_noise_rad),
                    (SIGNAL_FLOOR * self.sigma_s) ** 2,
                )
            else:
                var = np.full(d.shape, self.sigma_s**2)
            if self.map_error == "white":
                var = var + (self.white_variance(ed.d_signed_d_dphi, x) - self.sigma_s**2)
            var = var + var_axis
            ll = -0.5 * d**2 / var - 0.5 * np.log(var / self.sigma_s**2)
        elif self.shot_noise == "signal":
            g = self.gradiometer
            extra = _NO_EXTRA
            if self.map_error == "white":
                extra = self.white_variance(ed.d_signed_d_dphi, x) - self.sigma_s**2
            return _signal_loglik(
                np.ascontiguousarray(d, float), np.ascontiguousarray(ed.phi, float),
                np.ascontiguousarray(dphi, float), float(g.atom_number),
                float(g.phase_noise_rad), (SIGNAL_FLOOR * self.sigma_s) ** 2,
                self.sigma_s**2, np.ascontiguousarray(extra, float),
            )  # fmt: skip
        elif self.map_error == "white":
            var = self.white_variance(ed.d_signed_d_dphi, x)
            ll = -0.5 * d**2 / var - 0.5 * np.log(var / self.sigma_s**2)
        else:
            flat = np.ascontiguousarray(d, float).reshape(-1)
            return _isotropic_loglik(flat, self.sigma_s).reshape(np.shape(d))
        return np.where(np.isfinite(ll), ll, -np.inf)
