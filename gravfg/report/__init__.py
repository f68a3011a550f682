"""Reports: figures and markdown from results already computed (nothing is computed here).

- :mod:`gravfg.report.figures`: the run figures (radial error, NEES, envelope, gradient);
- :mod:`gravfg.report.markdown`: ``report.md`` of a run;
- :mod:`gravfg.report.sweep`: the sweep figures (the paper's Figures 4 and 5) and report;
- :mod:`gravfg.report.maps`: the paper's Figure 2 (map and gradient profile).
"""
