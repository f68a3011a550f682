"""The figures of a run report, drawn from a combined results dataset."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import xarray as xr  # noqa: E402

LABELS = {
    "ins": "unaided INS",
    "ellipse_fit": "ellipse fit",
    "pf": "particle filter (paper)",
    "mpf": "marginalised PF",
    "isam2": "iSAM2 (smoothed)",
    "isam2_filtered": "iSAM2 (filtered)",
    "batch": "batch smoother",
}
COLORS = {
    "ins": "tab:red",
    "ellipse_fit": "tab:orange",
    "pf": "tab:green",
    "mpf": "tab:olive",
    "isam2": "tab:blue",
    "isam2_filtered": "tab:cyan",
    "batch": "tab:purple",
}


def _shade_sea(ax, t: np.ndarray, land: np.ndarray | None) -> None:
    """Shade the parts of the route over the sea (where the paper had only EGM2008)."""
    if land is None:
        return
    t_h = t / 3600.0
    sea = land == 0
    edges = np.flatnonzero(np.diff(np.concatenate([[0], sea.astype(int), [0]])))
    for k, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        ax.axvspan(
            t_h[a],
            t_h[min(b, t_h.size - 1)],
            color="tab:cyan",
            alpha=0.12,
            lw=0,
            label="over sea" if k == 0 else None,
        )


def radial_error_figure(
    results: xr.Dataset,
    estimators: list[str],
    path: Path,
    land: np.ndarray | None = None,
    bound: dict | None = None,
    profile: dict | None = None,
) -> Path:
    """Mean radial error over flights vs time (the paper's Figure 3), one curve per estimator.

    With ``bound`` (from :func:`gravfg.analysis.bound.route_bound`) the filtering and smoothing PCRB
    are drawn as reference lines; with ``profile``
    (:func:`gravfg.analysis.information.map_information_profile`) a lower panel shows the map's
    horizontal gradient along and across the track.
    """
    if profile is not None:
        fig, (ax, ax2) = plt.subplots(
            2, 1, figsize=(9, 6.2), sharex=True, gridspec_kw={"height_ratios": [3, 1.3]}
        )
    else:
        fig, ax = plt.subplots(figsize=(9, 4.5))
    _shade_sea(ax, results["time"].values, land)
    t_h = results["time"].values / 3600.0
    for e in [x for name in estimators for x in (name, f"{name}_filtered")]:
        key = f"{e}_radial_error_m"
        if key not in results:
            continue
        err = results[key].values
        mean = np.nanmean(err, axis=0)
        ax.plot(t_h, mean / 1e3, color=COLORS.get(e), label=LABELS.get(e, e), lw=1.4)
        if err.shape[0] > 1:
            lo, hi = np.nanpercentile(err, [16, 84], axis=0)
            ax.fill_between(t_h, lo / 1e3, hi / 1e3, color=COLORS.get(e), alpha=0.15, lw=0)
    if bound is not None:
        tb = bound["t"] / 3600.0
        ax.plot(tb, bound["filter_sigma_m"] / 1e3, "k--", lw=1.0, label="PCRB, filtering (RMS)")
        ax.plot(tb, bound["smoother_sigma_m"] / 1e3, "k:", lw=1.2, label="PCRB, smoothing (RMS)")
        if "fixed_lag_sigma_m" in bound:
            ax.plot(tb, bound["fixed_lag_sigma_m"] / 1e3, "k-.", lw=0.8,
                    label=f"PCRB, fixed lag {bound['lag_s']:.0f} s (RMS)")  # fmt: skip
    ax.set_ylabel("radial position error (km)")
    ax.set_title(f"Mean radial error over {results.sizes['flight']} flights (band: 16-84 %)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if profile is not None:
        tp = profile["t"] / 3600.0
        ax2.plot(tp, np.abs(profile["along_E_per_km"]), lw=0.7, label="|along-track|")
        ax2.plot(tp, np.abs(profile["cross_E_per_km"]), lw=0.7, label="|cross-track|")
        ax2.set_ylabel("map gradient (E/km)")
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=7, loc="upper right")
        _shade_sea(ax2, results["time"].values, land)
        ax2.set_xlabel("time since departure (h)")
    else:
        ax.set_xlabel("time since departure (h)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def envelope_figure(results: xr.Dataset, estimators: list[str], path: Path) -> Path | None:
    """North and east error of flight 0 against the +-3 sigma the smoothers report."""
    # the smoothers' envelopes; the particle filters' clouds are not drawn
    est = [e for e in estimators if f"{e}_sigma_north_m" in results and e not in ("pf", "mpf")]
    if not est:
        return None
    d = results.isel(flight=0)
    t_h = d["time"].values / 3600.0
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    for ax, comp in zip(axes, ("north", "east"), strict=True):
        for e in est:
            c = COLORS.get(e)
            err = d[f"{e}_{comp}_error_m"].values
            sig = d[f"{e}_sigma_{comp}_m"].values
            ax.plot(t_h, err, color=c, lw=0.8, label=f"{LABELS.get(e, e)} error")
            ax.fill_between(t_h, -3 * sig, 3 * sig, color=c, alpha=0.15, lw=0,
                            label=f"{LABELS.get(e, e)} +-3 sigma")  # fmt: skip
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylabel(f"{comp} error (m)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    axes[0].set_title("Smoother error against its reported +-3 sigma (flight 0)")
    axes[1].set_xlabel("time since departure (h)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def nees_figure(results: xr.Dataset, estimators: list[str], path: Path) -> Path | None:
    """Mean NEES over flights per epoch with the two-sided 95 % chi-square band (2 dof)."""
    from gravfg.analysis.metrics import nees_band

    est = [x for e in estimators for x in (e, f"{e}_filtered") if f"{x}_nees" in results]
    if not est:
        return None
    n = results.sizes["flight"]
    lo, hi = nees_band(2, n)
    fig, ax = plt.subplots(figsize=(9, 3.8))
    t_h = results["time"].values / 3600.0
    top = 2.0 * hi
    for e in est:
        mean = np.nanmean(results[f"{e}_nees"].values, axis=0)
        ax.plot(t_h, mean, lw=0.8, color=COLORS.get(e), label=LABELS.get(e, e))
        if np.isfinite(mean).any():  # (a collapsed cloud's NEES is inf: no axis limit)
            top = max(top, 2.0 * float(np.max(mean[np.isfinite(mean)])))
    ax.axhspan(lo, hi, color="grey", alpha=0.2, label=f"95 % band, {n} flights")
    ax.axhline(2.0, color="k", lw=0.6)
    ax.set_yscale("log")
    # the exact (perfectly aligned) start inside a 1 m prior gives NEES ~ 0 for the first
    # seconds; 1e-2 keeps the scale on the part that says something
    ax.set_ylim(1e-2, top)
    ax.set_xlabel("time since departure (h)")
    ax.set_ylabel("mean NEES (horizontal)")
    ax.set_title("Consistency: NEES of the horizontal position (2 dof)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def calibration_figure(summary: dict, path: Path) -> Path | None:
    """Observed against nominal coverage of each estimator's own ellipses (a calibration curve).

    Draws the ``coverage`` of every estimator entry of ``summary`` that has one (those with a
    covariance); the diagonal is a consistent estimator, below it an overconfident one (its
    ellipses too small), above it an underconfident one. Both axes are log-odds, so 0.99 and
    0.999 are as far apart as 0.5 and 0.9. None when no estimator has a coverage.
    """
    est = {e: v["coverage"] for e, v in summary["estimators"].items() if v.get("coverage")}
    if not est:
        return None
    fig, ax = plt.subplots(figsize=(5.8, 5.2))
    levels = sorted({float(k) for c in est.values() for k in c})
    lo, hi = min(levels) / 2, 1 - (1 - max(levels)) / 2  # the axes' ends, past the levels
    seen = [v for c in est.values() for v in c.values() if v is not None and np.isfinite(v)]
    y_lo = max(min([lo, *seen]) / 2, 1e-3)  # an overconfident curve dips below the diagonal
    ax.plot([lo, hi], [lo, hi], color="k", lw=0.8, ls="--", label="consistent")
    for e, cov in est.items():
        nominal = np.array([float(k) for k in cov])
        observed = np.array([np.nan if v is None else v for v in cov.values()], float)
        order = np.argsort(nominal)
        ax.plot(
            nominal[order],
            np.clip(observed[order], y_lo, hi),  # an observed 0 or 1 is drawn at the edge
            marker="o",
            ms=4,
            lw=1.2,
            color=COLORS.get(e),
            label=LABELS.get(e, e),
        )
    for scale in (ax.set_xscale, ax.set_yscale):
        scale("logit", nonpositive="clip")
    ax.set_xlim(lo, hi)
    ax.set_ylim(y_lo, hi)
    y_ticks = [v for v in (0.001, 0.01, 0.1) if v > y_lo] + levels
    ax.set_xticks(levels, [f"{v:g}" for v in levels], fontsize=8)
    ax.set_yticks(y_ticks, [f"{v:g}" for v in y_ticks], fontsize=8)
    ax.minorticks_off()
    ax.set_xlabel("nominal coverage of the estimator's own ellipse")
    ax.set_ylabel("observed fraction of epochs inside")
    ax.set_title("Calibration of the horizontal covariance (2 dof)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def do_no_harm_figure(summary: dict, path: Path) -> Path | None:
    """The fleet's "do no harm" test: RMS radial error per window against the unaided INS's.

    Draws, per 600 s window (:func:`gravfg.analysis.summary.do_no_harm`), the INS's RMS and each
    other estimator's with bars of 2 standard errors; a cross marks a window whose RMS exceeds
    the INS's by more than the tolerance. None when no estimator entry has ``do_no_harm``.
    """
    est = {e: v["do_no_harm"] for e, v in summary["estimators"].items() if v.get("do_no_harm")}
    if not est:
        return None
    fig, ax = plt.subplots(figsize=(9, 4.5))
    first = next(iter(est.values()))
    t0 = np.array([w["t0_s"] for w in first])
    width = np.diff(t0).min() if t0.size > 1 else float(summary["duration_s"])
    t_h = (t0 + width / 2) / 3600.0  # each window drawn at its middle

    def _bars(windows, rms_key, se_key, color, label, shift):
        rms = np.array([w[rms_key] for w in windows], float)
        se = np.array([w[se_key] for w in windows], float)
        x = t_h + shift * width / 3600.0
        ax.errorbar(x, rms, yerr=2 * np.nan_to_num(se), fmt="o-", ms=3, lw=1.0, capsize=2,
                    color=color, label=label)  # fmt: skip
        return x, rms

    _bars(first, "ins_rms_m", "ins_se_m", COLORS["ins"], LABELS["ins"], 0.0)
    for k, (e, windows) in enumerate(est.items()):
        x, rms = _bars(windows, "rms_m", "se_m", COLORS.get(e), LABELS.get(e, e), 0.06 * (k + 1))
        bad = np.array([not w["ok"] for w in windows])
        if bad.any():
            ax.plot(x[bad], rms[bad], "x", color="k", ms=9, mew=2)
    ax.set_yscale("log")
    ax.set_xlabel("window (middle, h since departure)")
    ax.set_ylabel("RMS radial error over flights (m)")
    ax.set_title(
        f"Do no harm: RMS per {width:.0f} s window, {summary['flights']} flights "
        "(bars: 2 standard errors; x: above the INS)"
    )
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def convergence_figure(
    results: xr.Dataset, summary: dict, path: Path, bound: dict | None = None
) -> Path | None:
    """Convergence from a cold start: radial error against time, and the mode count below.

    Upper panel: for each estimator entry of ``summary`` with a ``converged_fraction`` (and its
    ``<name>_radial_error_m`` in ``results``), the median radial error over the flights with a
    band from the 10th to the 90th percentile, on a log scale, the 1 km radius
    (:data:`gravfg.analysis.metrics.CONVERGED_M`) and, with ``bound``
    (:func:`gravfg.analysis.bound.route_bound`), the bound-relative convergence radius
    (:func:`gravfg.analysis.metrics.bound_threshold`). Lower panel, sharing the time axis, only
    when some of them have ``<name>_n_modes`` in ``results`` (the number of mixture
    components of the estimator's cloud or prior at each epoch, NaN where unknown): its mean
    over the flights. None when no estimator has the convergence figures.
    """
    import warnings

    from gravfg.analysis.metrics import CONVERGED_M, convergence_radius

    est = [
        e
        for e, v in summary["estimators"].items()
        if "converged_fraction" in v and f"{e}_radial_error_m" in results
    ]
    if not est:
        return None
    modes = [e for e in est if f"{e}_n_modes" in results]
    if modes:
        fig, (ax, ax2) = plt.subplots(
            2, 1, figsize=(9, 6.2), sharex=True, gridspec_kw={"height_ratios": [3, 1.3]}
        )
    else:
        fig, ax = plt.subplots(figsize=(9, 4.5))
    t_min = results["time"].values / 60.0
    n = results.sizes["flight"]
    with warnings.catch_warnings():  # epochs where no flight has an estimate: NaN, not drawn
        warnings.simplefilter("ignore", RuntimeWarning)
        for e in est:
            err = results[f"{e}_radial_error_m"].transpose("flight", "time").values
            err = np.where(err > 0, err, np.nan)  # a log axis: an exact 0 is not drawn
            c = COLORS.get(e)
            ax.plot(t_min, np.nanmedian(err, axis=0), color=c, lw=1.3, label=LABELS.get(e, e))
            if n > 1:
                lo, hi = np.nanpercentile(err, [10, 90], axis=0)
                ax.fill_between(t_min, lo, hi, color=c, alpha=0.15, lw=0)
        ax.axhline(CONVERGED_M, color="k", ls="--", lw=0.9, label=f"{CONVERGED_M / 1e3:g} km")
        radius, label = convergence_radius(results["time"].values, bound)
        if np.ndim(radius):  # (the bound-relative radius: the fixed one is drawn above)
            ax.plot(t_min, radius, color="k", ls=":", lw=1.1, label=label)
        if modes:
            for e in modes:
                m = results[f"{e}_n_modes"].transpose("flight", "time").values
                # the modes are fitted every so often (NaN between): a step through those epochs
                have = np.isfinite(m).any(axis=0)
                mean = np.full(have.size, np.nan)
                mean[have] = np.nanmean(m[:, have], axis=0)
                ax2.step(t_min[have], mean[have], where="post", color=COLORS.get(e), lw=1.0,
                         label=LABELS.get(e, e))  # fmt: skip
    ax.set_yscale("log")
    ax.set_ylabel("radial position error (m)")
    ax.set_title(f"Convergence: median radial error over {n} flights (band: 10-90 %)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    if modes:
        ax2.set_ylabel("modes (mean)")
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=7, loc="upper right")
        ax2.set_xlabel("time since departure (min)")
    else:
        ax.set_xlabel("time since departure (min)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def gradient_figures(results: xr.Dataset, estimators: list[str], out: Path) -> list[Path]:
    """Draw the paper's Figures 1 and 2 for flight 0.

    Estimated dg_z/dz along the route against the database's value at the true position
    (with a 10-minute section below it, the paper's inset), and the estimation errors.
    """
    d = results.isel(flight=0)
    if "truth_dgz_E" not in d:
        return []
    t_h = d["time"].values / 3600.0
    truth = d["truth_dgz_E"].values
    ests = [e for e in estimators if f"{e}_dgz_error_E" in d and e != "ins"]
    fig, (ax, ins_ax) = plt.subplots(
        2, 1, figsize=(9, 6.5), gridspec_kw={"height_ratios": [1.6, 1]}
    )
    ax.plot(t_h, truth, color="tab:blue", lw=1.0, label="database at the true position")
    for e in ests:
        ax.plot(
            t_h,
            truth + d[f"{e}_dgz_error_E"].values,
            color=COLORS.get(e),
            lw=0.7,
            label=LABELS.get(e, e),
        )
    ax.set_xlabel("time since departure (h)")
    ax.set_ylabel("dg_z/dz (E)")
    ax.set_title("Estimated vertical gravity gradient along the route (flight 0)")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    i0 = int(0.45 * t_h.size)
    sl = slice(i0, min(i0 + 600, t_h.size))
    ax.axvspan(t_h[sl][0], t_h[sl][-1], color="grey", alpha=0.2, lw=0)
    ins_ax.plot(t_h[sl], truth[sl], color="tab:blue", lw=1.2)
    for e in ests:
        ins_ax.plot(
            t_h[sl], truth[sl] + d[f"{e}_dgz_error_E"].values[sl], color=COLORS.get(e), lw=0.8
        )
    ins_ax.set_title("the shaded 10 min section", fontsize=8)
    ins_ax.set_xlabel("time since departure (h)")
    ins_ax.set_ylabel("dg_z/dz (E)")
    ins_ax.grid(alpha=0.3)
    fig.tight_layout()
    p1 = out / "gradient_along_route.png"
    fig.savefig(p1, dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(9, 3.8))
    for e in ests:
        err = d[f"{e}_dgz_error_E"].values
        ok = np.isfinite(err)
        ax.plot(
            t_h,
            err,
            color=COLORS.get(e),
            lw=0.6,
            label=f"{LABELS.get(e, e)}: mean {err[ok].mean():.2f} E, std {err[ok].std():.2f} E",
        )
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("time since departure (h)")
    ax.set_ylabel("gradient error (E)")
    ax.set_title("Gradient estimation error (flight 0)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    p2 = out / "gradient_error.png"
    fig.savefig(p2, dpi=120)
    plt.close(fig)
    return [p1, p2]
