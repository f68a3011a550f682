"""Running flights: one flight, Monte Carlo runs and sweeps, their executors and stored results.

- :mod:`gravfg.runs.runner`: one flight, simulated and evaluated;
- :mod:`gravfg.runs.montecarlo`: resumable Monte Carlo runs;
- :mod:`gravfg.runs.store`: the run directory (atomic flight files, checksums, lock, combine);
- :mod:`gravfg.runs.executors`: where flights run (in process, a process pool, Dask);
- :mod:`gravfg.runs.progress`: progress bars with ETAs;
- :mod:`gravfg.runs.sweep`: grids of overrides as one resumable job.
"""
