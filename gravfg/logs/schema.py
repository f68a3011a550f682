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

SENSOR_SECTIONS = ("ins", "altimeter", "gradiometer")
GROUPS = ("imu", "gradiometer", "altimeter", "initial_state", "truth")
INS_KEYS = tuple(f.name for f in dataclasses.fields(Ins) if f.name != "rate_hz")
GRAD_KEYS = tuple(f.name for f in dataclasses.fields(Gradiometer) if f.name != "rate_hz")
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
    """

    t: np.ndarray
    lla: np.ndarray
    v_n: np.ndarray | None = None
    C_nb: np.ndarray | None = None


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
