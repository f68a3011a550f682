"""Analysis of results: metrics, the evaluation against the truth, the bound, run summaries.

- :mod:`gravfg.analysis.metrics`: radial error, NEES and its chi-square band, pooled statistics;
- :mod:`gravfg.analysis.evaluation`: estimates against the truth, per epoch;
- :mod:`gravfg.analysis.bound`: the posterior Cramér-Rao bound (filtering, smoothing, fixed lag);
- :mod:`gravfg.analysis.error_models`, :mod:`gravfg.analysis.information`: its INS error
  models and the Fisher information of a shot;
- :mod:`gravfg.analysis.summary`: ``summary.json`` of a run;
- :mod:`gravfg.analysis.diagnostics`: quantities the reports show.
"""
