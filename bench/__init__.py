"""Benchmarks of gravfg; ``python -m bench`` runs them all and prints one table."""
