"""The version of gravfg (one place; the package, run directories and logs record it)."""

__version__ = "0.1.0"
