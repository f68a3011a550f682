"""Figures and side-by-side tables of a Monte Carlo run, written as ``report.md``."""

from __future__ import annotations

import functools
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import xarray as xr  # noqa: E402

from gravfg.scenario import Scenario  # noqa: E402

LABELS = {
    "ins": "unaided INS",
    "ellipse_fit": "ellipse fit",
    "pf": "particle filter (paper)",
    "isam2": "iSAM2 (smoothed)",
    "isam2_filtered": "iSAM2 (filtered)",
    "batch": "batch smoother",
}
COLORS = {
    "ins": "tab:red",
    "ellipse_fit": "tab:orange",
    "pf": "tab:green",
    "isam2": "tab:blue",
    "isam2_filtered": "tab:cyan",
    "batch": "tab:purple",
}

#: The paper's numbers (Phillips et al.), for side-by-side tables.
PAPER = {
    "ins_final_mean_m": "> 4000",
    "pf_mean_m": "300-500",
    "ellipse_fit_dgz_E": (-3.0, 9.4),
    "pf_dgz_E": (-0.17, 3.6),
}


def land_along_route(lla: np.ndarray) -> np.ndarray | None:
    """Land (1) or sea (0) at each point of a track (30 arc-second mask), None if unavailable.

    Reads a window of the global mask once (about a second and 1 GB while it runs), so call it
    once per report, not per flight.
    """
    try:
        from gravfg.maps.landmask import land_mask_grid
    except ImportError:
        return None
    lat = np.degrees(lla[:, 0])
    lon = np.degrees(lla[:, 1])
    step = 1.0 / 120.0
    lat_ax = np.arange(lat.min() - step, lat.max() + 2 * step, step)
    lon_ax = np.arange(lon.min() - step, lon.max() + 2 * step, step)
    try:
        grid = land_mask_grid(lat_ax, lon_ax)
    except Exception:  # the mask package is optional for reports
        return None
    i = np.clip(np.rint((lat - lat_ax[0]) / step).astype(int), 0, lat_ax.size - 1)
    j = np.clip(np.rint((lon - lon_ax[0]) / step).astype(int), 0, lon_ax.size - 1)
    return grid[i, j]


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

    With ``bound`` (from :func:`gravfg.bound.route_bound`) the filtering and smoothing PCRB are
    drawn as reference lines; with ``profile`` (:func:`gravfg.bound.map_information_profile`)
    a lower panel shows the map's horizontal gradient along and across the track.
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
    est = [e for e in estimators if f"{e}_sigma_north_m" in results and e != "pf"]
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
    from gravfg.metrics import nees_band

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
        if np.isfinite(mean).any():
            top = max(top, 2.0 * float(np.nanmax(mean)))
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


def ellipse_fit_lag(results: xr.Dataset) -> dict | None:
    """Regress the ellipse-fit error on the field's rate of change along the route.

    A causal fit over a window of w shots lags the field by (w - 1)/2 shots, so its error is
    about -(w - 1)/2 s times d(dg_z/dz)/dt: the paper's bias from the field varying within each
    window. Returns the fitted slope (s), intercept (E) and the residual std (E).
    """
    if "ellipse_fit_dgz_error_E" not in results or "truth_dgz_E" not in results:
        return None
    truth = results["truth_dgz_E"].values
    err = results["ellipse_fit_dgz_error_E"].values
    rate = np.gradient(truth, axis=-1)
    ok = np.isfinite(err) & np.isfinite(rate)
    if ok.sum() < 10:
        return None
    A = np.column_stack([rate[ok], np.ones(ok.sum())])
    (slope, icpt), *_ = np.linalg.lstsq(A, err[ok], rcond=None)
    resid = err[ok] - A @ np.array([slope, icpt])
    return {
        "slope_s": float(slope),
        "intercept_E": float(icpt),
        "rate_std_E_per_s": float(rate[ok].std()),
        "residual_std_E": float(resid.std()),
    }


def _fmt(x: float) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:,.1f}"


def write_report(
    out: Path,
    results: xr.Dataset,
    summary: dict,
    scenario: Scenario,
    estimators: list[str],
    land: np.ndarray | None = None,
    map_figures: list[Path] | None = None,
    bound: dict | None = None,
    profile: dict | None = None,
) -> Path:
    """Write ``report.md`` and its figures into ``out``.

    ``land`` (epochs,) marks land (1) and sea (0) along the route for the figures;
    ``map_figures`` (files inside ``out``) are appended (the paper's Figure 2); ``bound`` and
    ``profile`` add the PCRB and the map-information profile to the radial-error figure.
    """
    out = Path(out)
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    lines = [
        f"# gravfg report: {scenario.name}",
        "",
        f"{scenario.description}",
        "",
        f"- flights: {summary['flights']}, seed {summary['seed']}, duration "
        f"{summary['duration_s']:.0f} s, gravfg {summary['gravfg_version']}",
        f"- estimators: {', '.join(estimators)}",
        "",
        "## Radial position error",
        "",
    ]
    p = radial_error_figure(results, estimators, figs / "radial_error.png", land, bound, profile)
    lines += [f"![mean radial error vs time]({p.relative_to(out)})", ""]
    if bound is not None:
        lines += [
            f"Posterior Cramér-Rao bound (route-averaged RMS): filtering "
            f"{bound['filter_rms_m']:.0f} m, smoothing {bound['smoother_rms_m']:.0f} m"
            + (
                f", fixed-lag smoothing ({bound['lag_s']:.0f} s, the online smoother's lag) "
                f"{bound['fixed_lag_rms_m']:.0f} m."
                if "fixed_lag_rms_m" in bound
                else "."
            )
            + " It is what any estimator could reach with this INS (free-inertial error model,"
            " Table 1 biases and noise), the altimeter as a measurement of height and the"
            " gradiometer's expected information at the true positions on the navigation map"
            " (`gravfg.bound`); each estimator's RMS as a multiple of it is in the table below.",
            "",
        ]
    p = nees_figure(results, estimators, figs / "nees.png")
    if p is not None:
        lines += [f"![NEES]({p.relative_to(out)})", ""]
    p = envelope_figure(results, estimators, figs / "envelope.png")
    if p is not None:
        lines += [f"![error and 3 sigma]({p.relative_to(out)})", ""]
    lines += [
        "| estimator | mean (m) | RMS (m) | median (m) | p95 (m) | max (m) | final mean (m) "
        "| NEES mean | wall s/flight |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for e, entry in summary["estimators"].items():
        r = entry["radial_error_m"]
        nees = entry.get("nees_mean")
        lines.append(
            f"| {LABELS.get(e, e)} | {_fmt(r['mean'])} | {_fmt(r['rms'])} | {_fmt(r['median'])} "
            f"| {_fmt(r['p95'])} | {_fmt(r['max'])} | {_fmt(r['final_mean'])} "
            f"| {'' if nees is None else f'{nees:.2f}'} | {entry['wall_s_per_flight']:.2f} |"
        )
    lines.append("")
    if "bound_m" in summary:
        lag = "fixed_lag" in summary["bound_m"]
        lines += [
            "| estimator | RMS / filtering bound | RMS / smoothing bound |"
            + (" RMS / fixed-lag bound |" if lag else ""),
            "|---|---|---|" + ("---|" if lag else ""),
        ]
        for e, entry in summary["estimators"].items():
            fl = entry.get("rms_over_fixed_lag_bound")
            lines.append(
                f"| {LABELS.get(e, e)} | {entry['rms_over_filtering_bound']:.2f} "
                f"| {entry['rms_over_smoothing_bound']:.2f} |"
                + ((f" {fl:.2f} |" if fl is not None else " |") if lag else "")
            )
        lines.append("")
    if "ins" in summary["estimators"]:
        ins_final = summary["estimators"]["ins"]["radial_error_m"]["final_mean"]
        lines += [
            "Paper (Liverpool-Toulouse, 50 flights): unaided INS mean radial error "
            f"{PAPER['ins_final_mean_m']} m after 3 h, with Schuler oscillations; "
            f"here {_fmt(ins_final)} m at the last epoch.",
            "",
        ]
    if summary.get("gradient_error_E"):
        for p in gradient_figures(results, estimators, figs):
            lines += [f"![{p.stem}]({p.relative_to(out)})", ""]
        lines += [
            "## Gradient error (estimate minus truth of dg_z/dz)",
            "",
            "| estimator | mean (E) | std (E) | paper mean (E) | paper std (E) |",
            "|---|---|---|---|---|",
        ]
        for e, g in summary["gradient_error_E"].items():
            pm, ps = PAPER.get(f"{e}_dgz_E", (None, None))
            lines.append(
                f"| {LABELS.get(e, e)} | {g['mean']:.2f} | {g['std']:.2f} "
                f"| {'' if pm is None else pm} | {'' if ps is None else ps} |"
            )
        lines.append("")
    lag = ellipse_fit_lag(results)
    if lag is not None:
        w = scenario.ellipse_fit.window
        lines += [
            "Ellipse-fit bias from the field varying within each window: regressing its error "
            "on the rate of change of dg_z/dz along the route gives a slope of "
            f"{lag['slope_s']:.2f} s "
            f"(a causal window of {w} shots predicts -(w-1)/2 = {-(w - 1) / 2:.1f} s). The field "
            f"changes by {lag['rate_std_E_per_s']:.3f} E/s (std), so the lag adds "
            f"{abs(lag['slope_s']) * lag['rate_std_E_per_s']:.2f} E (std) to the shot-noise error "
            f"of {lag['residual_std_E']:.2f} E.",
            "",
        ]
    for p in map_figures or []:
        lines += [f"![{Path(p).stem}]({Path(p).relative_to(out)})", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


@functools.lru_cache(maxsize=4)
def _land_cached(route, ins_cfg) -> np.ndarray | None:
    from gravfg.trajectory import generate

    return land_along_route(generate(route, ins_cfg).lla)


def finalize_run(
    out: Path, results: xr.Dataset, summary: dict, scenario: Scenario, estimators: list[str]
) -> Path:
    """Everything after the flights: bound and multiples into ``summary``, figures, report.

    Computes the land/sea track, the paper's Figure 2, the PCRB and the map-information
    profile (when a map is in use), adds ``bound_m`` and each estimator's RMS as a multiple of
    the bound to ``summary``, and writes ``report.md``. Returns the report's path.
    """
    from gravfg import bound as bound_mod
    from gravfg.trajectory import generate

    truth = generate(scenario.route, scenario.ins)
    land = _land_cached(scenario.route, scenario.ins)
    map_figs, bnd, prof = [], None, None
    if estimators != ["ins"]:
        from gravfg.maps import GravityDatabase
        from gravfg.maps.figures import figure2

        db = GravityDatabase.from_config(scenario.map, base_dir=Path(scenario.source).parent)
        map_figs = figure2(scenario, db, Path(out) / "figures")
        # the fixed-lag bound is the reference of the online smoother's lag-smoothed output
        lag = scenario.smoother.lag_s if "isam2" in estimators else None
        bnd = bound_mod.route_bound(scenario, truth, db, lag_s=lag)
        prof = bound_mod.map_information_profile(truth, db)
        summary["bound_m"] = {"filtering": bnd["filter_rms_m"], "smoothing": bnd["smoother_rms_m"]}
        if lag is not None:
            summary["bound_m"]["fixed_lag"] = bnd["fixed_lag_rms_m"]
            summary["bound_m"]["fixed_lag_s"] = bnd["lag_s"]
        for name, entry in summary["estimators"].items():
            rms = entry["radial_error_m"]["rms"]
            entry["rms_over_filtering_bound"] = rms / bnd["filter_rms_m"]
            entry["rms_over_smoothing_bound"] = rms / bnd["smoother_rms_m"]
            if lag is not None and name == "isam2":
                entry["rms_over_fixed_lag_bound"] = rms / bnd["fixed_lag_rms_m"]
    return write_report(out, results, summary, scenario, estimators, land, map_figs, bnd, prof)
