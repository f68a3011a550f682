"""Units used at the edges (scenario files, logs, reports), in SI.

Inside the package everything is SI; a quantity in another unit carries it in its name
(``_E``, ``_ug``, ...) and is converted with these factors where it enters or leaves.
"""

from __future__ import annotations

EOTVOS = 1e-9  #: 1 E in s^-2
MICRO_G = 9.80665e-6  #: 1 micro-g in m/s^2
MGAL = 1e-5  #: 1 mGal in m/s^2
