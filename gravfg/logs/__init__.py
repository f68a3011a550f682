"""Recorded-flight logs: the documented input of the estimators (see ``docs/log_format.md``).

A flight log holds one flight's sensor data -- IMU samples, gradiometer shots, altimeter
readings, the initial navigation state and its uncertainty, the sensor constants -- and,
optionally and apart, the truth. The simulator is one producer of logs (``gravfg simulate``);
``gravfg smooth`` runs the estimators on any log, reading nothing but the log and the gravity
database.

Public interface::

    from gravfg.logs import read_log, write_log, flight_groups, LogError
    groups = flight_groups(scenario, data, flight_index=0, truth=truth)   # in memory
    write_log("flight.nc", groups)                                        # netCDF
    log = read_log("flight.nc")          # validated FlightLog (or the CSV header .toml)
    log.data, log.scenario, log.truth, log.notes
"""

from gravfg.logs.netcdf import flight_groups, open_groups, read_log, write_log
from gravfg.logs.schema import (
    FORMAT_NAME,
    FORMAT_VERSION,
    MAX_GAP_SAMPLES,
    FlightLog,
    LogError,
    LogTruth,
)
from gravfg.logs.validation import parse_groups

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MAX_GAP_SAMPLES",
    "FlightLog",
    "LogError",
    "LogTruth",
    "flight_groups",
    "open_groups",
    "parse_groups",
    "read_log",
    "write_log",
]
