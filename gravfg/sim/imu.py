"""Aviation-grade IMU error model: the paper's Table 1, drawn once per flight.

Measured specific force and angular rate (Groves 2013, eq. 4.16-4.17)::

    f_meas = b_a + (I + M_a) f_true + w_a
    w_meas = b_g + (I + M_g) w_true + w_g

``M`` holds the scale-factor errors on its diagonal and the axis non-orthogonalities
(misalignments) off the diagonal; biases, scale factors and misalignments are constant over a
flight, each element drawn from N(0, sigma^2) with the Table 1 sigma. ``w`` is white noise with
the table's spectral density; a sample that is the mean over an interval dt has standard
deviation ``density / sqrt(dt)`` (150 micro-g and 20 micro-rad/s at 100 Hz).

Reading of the table's units (documented in the scenario file too):

- "Gyroscope static bias 0.05 micro-radians" is read as 0.05 micro-rad/s = 0.0103 deg/h: a bias
  cannot be an angle, and 0.01 deg/h is the aviation-grade figure of Groves (table 4.1).
- "2.0 micro-rad/sec.sqrt(Hz)" is read as 2.0 micro-rad/s/sqrt(Hz) (angle random walk
  0.0069 deg/sqrt(h)).
- "micro-g" is 9.80665e-6 m/s^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from gravfg.config import Ins

#: ``--set`` overrides that make the IMU error-free (every Table 1 term zero).
ERROR_FREE_OVERRIDES = {
    f"ins.{k}": 0.0
    for k in (
        "accel_bias_ug",
        "accel_nonorthogonality_urad",
        "accel_scale_ppm",
        "accel_noise_ug_rthz",
        "gyro_bias_urad_s",
        "gyro_nonorthogonality_urad",
        "gyro_scale_ppm",
        "gyro_noise_urad_s_rthz",
    )
}


@dataclass(frozen=True)
class ImuErrors:
    """One flight's IMU errors.

    Attributes
    ----------
    accel_bias : ndarray, shape (3,)
        m/s^2.
    gyro_bias : ndarray, shape (3,)
        rad/s.
    accel_M, gyro_M : ndarray, shape (3, 3)
        Scale factors (diagonal) and misalignments (off-diagonal), dimensionless.
    accel_noise_sd : float
        Per-sample white-noise standard deviation, m/s^2.
    gyro_noise_sd : float
        Per-sample white-noise standard deviation, rad/s.
    """

    accel_bias: np.ndarray
    gyro_bias: np.ndarray
    accel_M: np.ndarray
    gyro_M: np.ndarray
    accel_noise_sd: float
    gyro_noise_sd: float

    @classmethod
    def draw(cls, cfg: Ins, rng: np.random.Generator) -> ImuErrors:
        """Draw a flight's constant errors from the Table 1 sigmas in ``cfg``."""

        def matrix(scale_sd: float, misalign_sd: float) -> np.ndarray:
            m = rng.normal(0.0, misalign_sd, (3, 3)) if misalign_sd > 0 else np.zeros((3, 3))
            m[np.diag_indices(3)] = rng.normal(0.0, scale_sd, 3) if scale_sd > 0 else 0.0
            return m

        accel_bias = rng.normal(0.0, cfg.accel_bias, 3) if cfg.accel_bias > 0 else np.zeros(3)
        gyro_bias = rng.normal(0.0, cfg.gyro_bias, 3) if cfg.gyro_bias > 0 else np.zeros(3)
        accel_M = matrix(cfg.accel_scale_ppm * 1e-6, cfg.accel_nonorthogonality_urad * 1e-6)
        gyro_M = matrix(cfg.gyro_scale_ppm * 1e-6, cfg.gyro_nonorthogonality_urad * 1e-6)
        rate_sqrt = np.sqrt(cfg.rate_hz)
        return cls(
            accel_bias=accel_bias,
            gyro_bias=gyro_bias,
            accel_M=accel_M,
            gyro_M=gyro_M,
            accel_noise_sd=cfg.accel_noise_density * rate_sqrt,
            gyro_noise_sd=cfg.gyro_noise_density * rate_sqrt,
        )

    @classmethod
    def none(cls) -> ImuErrors:
        """An error-free IMU."""
        z = np.zeros(3)
        return cls(z, z, np.zeros((3, 3)), np.zeros((3, 3)), 0.0, 0.0)

    def measure(
        self, f_true: np.ndarray, w_true: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """Corrupt a block of ideal samples.

        Parameters
        ----------
        f_true, w_true : ndarray, shape (n, 3)
            Ideal specific force (m/s^2) and angular rate (rad/s), body frame.
        rng : numpy.random.Generator
            Noise stream; consecutive blocks draw consecutive numbers, so splitting a flight
            into blocks does not change the result.

        Returns
        -------
        f_meas, w_meas : ndarray, shape (n, 3)

        Raises
        ------
        ValueError
            If the samples are not two arrays of one shape (n, 3).
        """
        f_true = _samples("f_true", f_true)
        w_true = _samples("w_true", w_true)
        if f_true.shape != w_true.shape:
            raise ValueError(
                f"ImuErrors.measure: f_true {f_true.shape} and w_true {w_true.shape}: expected "
                "the same shape (n, 3)"
            )
        n = f_true.shape[0]
        noisy = self.accel_noise_sd > 0 or self.gyro_noise_sd > 0
        # one draw for both sensors, as a block of the flight's stream (block-invariant)
        noise = rng.standard_normal((n, 6)) if noisy else np.empty((0, 6))
        f = np.empty((n, 3))
        w = np.empty((n, 3))
        for true, M, bias, sd, col, out in (
            (f_true, self.accel_M, self.accel_bias, self.accel_noise_sd, 0, f),
            (w_true, self.gyro_M, self.gyro_bias, self.gyro_noise_sd, 3, w),
        ):
            M = np.asarray(M, dtype=np.float64).reshape(3, 3)
            bias = np.asarray(bias, dtype=np.float64).reshape(3)
            _corrupt(true, M, bias, float(sd), noise, col, noisy, out)
        return f, w

    def measure_reference(
        self, f_true: np.ndarray, w_true: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`measure` in numpy: the form the compiled one reproduces (for the tests)."""
        n = f_true.shape[0]
        f = f_true + f_true @ self.accel_M.T + self.accel_bias
        w = w_true + w_true @ self.gyro_M.T + self.gyro_bias
        if self.accel_noise_sd > 0 or self.gyro_noise_sd > 0:
            noise = rng.standard_normal((n, 6))
            f += self.accel_noise_sd * noise[:, :3]
            w += self.gyro_noise_sd * noise[:, 3:]
        return f, w


def _samples(name: str, a) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"ImuErrors.measure: {name} has shape {a.shape}: expected (n, 3)")
    return a


@intrinsic
def _fma(typingctx, a, b, c):
    """``a * b + c`` rounded once (LLVM's fma; exact in software where the CPU has none)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        fn = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(d, [d, d, d]), "llvm.fma.f64"
        )
        return builder.call(fn, args)

    return sig, codegen


@njit(cache=True)
def _corrupt(true, M, bias, sd, noise, col, noisy, out):  # pragma: no cover - compiled
    """``out = true + true @ M.T + bias (+ sd * noise[:, col:col + 3])`` in one pass.

    The product is summed as OpenBLAS's FMA kernels sum numpy's ``true @ M.T`` (fused
    multiply-adds in column order), then the sums are rounded in the numpy form's order, so
    the samples are those of :meth:`ImuErrors.measure_reference` to the bit on such machines,
    without the BLAS call (whose threads crowd a shared machine) and its temporaries.
    """
    for i in range(true.shape[0]):
        a0, a1, a2 = true[i, 0], true[i, 1], true[i, 2]
        for j in range(3):
            p = _fma(a2, M[j, 2], _fma(a1, M[j, 1], a0 * M[j, 0]))
            v = (true[i, j] + p) + bias[j]
            if noisy:
                v = v + sd * noise[i, col + j]
            out[i, j] = v
