"""Where gravfg keeps what it builds once per machine: land layers and the packed land mask."""

from __future__ import annotations

import os
from pathlib import Path


def map_dir() -> Path:
    """Where built layers live by default: ``$GRAVFG_MAP_DIR`` or ``~/.cache/gravfg/maps``."""
    env = os.environ.get("GRAVFG_MAP_DIR")
    return Path(env) if env else Path.home() / ".cache" / "gravfg" / "maps"
