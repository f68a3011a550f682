"""Figures and side-by-side tables of a Monte Carlo run, written as ``report.md``."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import xarray as xr  # noqa: E402

from .scenario import Scenario  # noqa: E402

LABELS = {
    "ins": "unaided INS",
    "ellipse_fit": "ellipse fit",
    "pf": "particle filter (paper)",
    "isam2": "iSAM2 (smoothed)",
    "batch": "batch smoother",
}
COLORS = {
    "ins": "tab:red",
    "ellipse_fit": "tab:orange",
    "pf": "tab:green",
    "isam2": "tab:blue",
    "batch": "tab:purple",
}

#: The paper's numbers (Phillips et al.), for side-by-side tables.
PAPER = {
    "ins_final_mean_m": "> 4000",
    "pf_mean_m": "300-500",
    "ellipse_fit_dgz_E": (-3.0, 9.4),
    "pf_dgz_E": (-0.17, 3.6),
}


def radial_error_figure(results: xr.Dataset, estimators: list[str], path: Path) -> Path:
    """Mean radial error over flights vs time (the paper's Figure 3), one curve per estimator."""
    fig, ax = plt.subplots(figsize=(9, 4.5))
    t_h = results["time"].values / 3600.0
    for e in estimators:
        key = f"{e}_radial_error_m"
        if key not in results:
            continue
        err = results[key].values
        mean = np.nanmean(err, axis=0)
        ax.plot(t_h, mean / 1e3, color=COLORS.get(e), label=LABELS.get(e, e), lw=1.4)
        if err.shape[0] > 1:
            lo, hi = np.nanpercentile(err, [16, 84], axis=0)
            ax.fill_between(t_h, lo / 1e3, hi / 1e3, color=COLORS.get(e), alpha=0.15, lw=0)
    ax.set_xlabel("time since departure (h)")
    ax.set_ylabel("radial position error (km)")
    ax.set_title(f"Mean radial error over {results.sizes['flight']} flights (band: 16-84 %)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _fmt(x: float) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:,.1f}"


def write_report(
    out: Path, results: xr.Dataset, summary: dict, scenario: Scenario, estimators: list[str]
) -> Path:
    """Write ``report.md`` and its figures into ``out``."""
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
    p = radial_error_figure(results, estimators, figs / "radial_error.png")
    lines += [f"![mean radial error vs time]({p.relative_to(out)})", ""]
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
    if "ins" in summary["estimators"]:
        ins_final = summary["estimators"]["ins"]["radial_error_m"]["final_mean"]
        lines += [
            "Paper (Liverpool-Toulouse, 50 flights): unaided INS mean radial error "
            f"{PAPER['ins_final_mean_m']} m after 3 h, with Schuler oscillations; "
            f"here {_fmt(ins_final)} m at the last epoch.",
            "",
        ]
    if summary.get("gradient_error_E"):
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
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
