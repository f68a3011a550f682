"""The flight-log schema: format name and version, groups, units, limits, and the log types.

The format is specified in ``docs/log_format.md``; every constant a reader or writer checks is
defined here once.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from gravfg.config import Gradiometer, Ins, Scenario
from gravfg.types import SensorData

FORMAT_NAME = "gravfg-flight-log"
FORMAT_VERSION = 1
#: IMU gaps up to this many consecutive missing samples are bridged (hold the last sample).
MAX_GAP_SAMPLES = 5
#: A time stamp may be off its sample grid by this fraction of the IMU interval.
JITTER = 0.1
#: Scenario used for estimator settings when a log carries none and none is given.
#: Specific force: the median of |1 s means| must lie in this range, m/s^2 (gravity ~9.8).
SPECIFIC_FORCE_RANGE = (7.0, 13.0)
#: Angular rate: the median of |1 s means| must stay below this, rad/s (Earth rate 7.3e-5).
MAX_MEDIAN_RATE = 1.0e-3
#: The first altimeter reading must be within this of the initial height, m.
MAX_ALTIMETER_OFFSET = 500.0

# Physical limits, checked on every sample whatever ``check_magnitudes`` says: a value beyond
# them is not a measurement of an aircraft's flight but a corrupted record (a 1e30 spike, a
# fill value, garbage), and letting it through only moves the error somewhere that blames the
# wrong thing (the map's coverage, a singular matrix). They are deliberately loose.
STANDARD_GRAVITY = 9.80665
#: Per IMU sample (mean over its interval), |specific force|, m s-2: 50 g. At or above the
#: full-scale range of tactical- and navigation-grade IMUs (Honeywell HG1700: +-50 g,
#: Northrop Grumman LN-200: +-40 g; a value beyond full scale cannot be a reading), and five
#: times the +-10 g an aerobatic airframe is built for (transport aircraft: +2.5 g limit load).
MAX_SPECIFIC_FORCE = 50.0 * STANDARD_GRAVITY
#: Per IMU sample, |angular rate|, rad s-1 (1146 deg/s). Above the full-scale range of the same
#: IMUs (HG1700 +-1074 deg/s = 18.7 rad/s, LN-200 +-1000 deg/s = 17.5 rad/s) and about three
#: times the fastest aircraft roll rates (aerobatic aircraft about 400 deg/s = 7 rad/s).
MAX_ANGULAR_RATE = 20.0
#: Ellipsoidal height of the initial state, the truth and every altimeter reading, m. Below:
#: the lowest surface an aircraft can be at is the Dead Sea shore, about -430 m above the geoid,
#: and the geoid lies within -107 .. +86 m of the WGS84 ellipsoid, so -1 km has a margin of
#: 400 m. Above: 100 km (the Karman line, where aviation ends); jet aircraft and balloons stay
#: below 54 km (balloon record 53.7 km), so any log beyond is corrupt or in the wrong unit.
HEIGHT_RANGE = (-1.0e3, 1.0e5)
#: |velocity| of the initial state and the truth, m/s: above the fastest aircraft flight ever
#: (X-15, 2,021 m/s, 1967) with margin; orbital speed (7.8 km/s) is not a flight log.
MAX_SPEED = 3.0e3
#: Per valid shot, |S - bias| of each normalised signal: the ellipse has radius 1 (signals
#: divided by eta N), so a signal off it by more than its own radius needs an atom-number
#: fluctuation of 100 % (the model's is 1/sqrt(N), 0.1 % for the paper's N = 1e6).
MAX_SIGNAL_DEVIATION = 2.0

SENSOR_SECTIONS = ("ins", "altimeter", "gradiometer")
GROUPS = ("imu", "gradiometer", "altimeter", "initial_state", "truth")
INS_KEYS = tuple(f.name for f in dataclasses.fields(Ins) if f.name != "rate_hz")
#: The gradiometer's text keys (the mount: how its axis moves), stored as strings.
GRAD_TEXT_KEYS = ("mount",)
GRAD_KEYS = tuple(
    f.name
    for f in dataclasses.fields(Gradiometer)
    if f.name != "rate_hz" and f.name not in GRAD_TEXT_KEYS
)
GRAD_PHYSICAL = ("atom_mass_kg", "recoil_velocity_mps", "baseline_m", "pulse_separation_s")

# Accepted spellings of each unit (after lower-casing and collapsing spaces).
UNITS: dict[str, set[str]] = {
    "s": {"s", "sec", "second", "seconds"},
    "m": {"m", "meter", "metre", "meters", "metres"},
    "m s-1": {"m s-1", "m/s", "m s^-1", "m.s-1", "m s**-1", "meter second-1"},
    "m s-2": {"m s-2", "m/s^2", "m/s2", "m s^-2", "m.s-2", "m s**-2", "meter second-2"},
    "rad": {"rad", "radian", "radians"},
    "rad s-1": {"rad s-1", "rad/s", "rad s^-1", "rad.s-1", "rad s**-1", "radian second-1"},
    "1": {"1", "dimensionless"},
}
DEGREE_UNITS = {
    "degrees_north",
    "degree_north",
    "degrees_n",
    "degrees_east",
    "degree_east",
    "degrees_e",
    "degrees",
    "degree",
    "deg",
}
HINTS = {
    "deg/s": "degrees per second: multiply by pi/180 to get rad s-1",
    "deg s-1": "degrees per second: multiply by pi/180 to get rad s-1",
    "degree/s": "degrees per second: multiply by pi/180 to get rad s-1",
    "dps": "degrees per second: multiply by pi/180 to get rad s-1",
    "deg/h": "degrees per hour: multiply by pi/180/3600 to get rad s-1",
    "g": "units of g: multiply by 9.80665 to get m s-2",
    "ft": "feet: multiply by 0.3048 to get m",
    "ft/s": "feet per second: multiply by 0.3048 to get m s-1",
    "ft/s^2": "feet per second squared: multiply by 0.3048 to get m s-2",
    "mg": "milli-g: multiply by 9.80665e-3 to get m s-2",
    "ms": "milliseconds: divide by 1000 to get s",
    "us": "microseconds: divide by 1e6 to get s",
}


class LogError(ValueError):
    """A flight log is invalid; the message names the file, the variable and the rule."""


@dataclass(frozen=True)
class LogTruth:
    """The optional truth of a log, on the internal time axis (s since the initial state).

    Attributes
    ----------
    t : ndarray, shape (m,)
        Epochs, s.
    lla : ndarray, shape (m, 3)
        True position (rad, rad, m).
    v_n : ndarray, shape (m, 3) or None
        True NED velocity, m/s.
    C_nb : ndarray, shape (m, 3, 3) or None
        True attitude.
    omega_ib_b : ndarray, shape (n, 3) or None
        Body rates over each IMU interval, rad/s: a log holds none; the bound of a strapdown
        gradiometer takes the gyros' (:mod:`gravfg.logs.smooth`).
    dt : float or None
        IMU interval of ``omega_ib_b``, s.
    """

    t: np.ndarray
    lla: np.ndarray
    v_n: np.ndarray | None = None
    C_nb: np.ndarray | None = None
    omega_ib_b: np.ndarray | None = None
    dt: float | None = None


@dataclass(frozen=True)
class FlightLog:
    """A validated flight log, ready for the estimators.

    Attributes
    ----------
    source : str
        File the log came from.
    data : SensorData
        The estimators' input; times are seconds since the initial state.
    scenario : Scenario
        Estimator scenario: sensor sections from the log's constants, settings from the
        embedded (or given) scenario.
    scenario_toml : str or None
        The scenario TOML stored in the log (provenance), if any.
    seed, flight_index : int
        Select the estimators' random streams (:func:`gravfg.streams.flight_streams`).
    time_origin : float
        Log time of the initial state, s (add it to internal times to get log times).
    initial_sigma : dict
        ``position`` (m), ``velocity`` (m/s), ``attitude`` (rad), NED, each shape (3,), or
        empty when the log gives none.
    truth : LogTruth or None
    notes : tuple of str
        Every reported handling of a defect (empty for a clean log).
    """

    source: str
    data: SensorData
    scenario: Scenario
    scenario_toml: str | None
    seed: int
    flight_index: int
    time_origin: float
    initial_sigma: dict = field(default_factory=dict)
    truth: LogTruth | None = None
    notes: tuple = ()

    @property
    def duration_s(self) -> float:
        """Span of the IMU data, s."""
        return float(self.data.f_ib_b.shape[0] * self.data.dt)
