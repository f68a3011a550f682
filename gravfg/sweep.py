"""Parameter sweeps as one resumable job (the paper's Figures 4 and 5).

A sweep is the Cartesian product of ``--set section.key=v1,v2,...`` lists. Each point is an
ordinary Monte Carlo run in ``DIR/points/<label>/`` (so it resumes like ``gravfg run``), with the
same seed and flight indices at every point: the flights' truth, IMU and altimeter draws are
shared across points (they come from their own random streams, see :mod:`gravfg.sensors`).
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from gravfg import montecarlo  # noqa: E402
from gravfg.report import COLORS, LABELS  # noqa: E402
from gravfg.scenario import Scenario, ScenarioError, parse_value  # noqa: E402


def parse_sweep(items: list[str]) -> dict[str, list]:
    """Parse ``section.key=v1,v2,...`` (TOML values, comma separated) into ordered lists."""
    grid: dict[str, list] = {}
    for item in items:
        if "=" not in item:
            raise ScenarioError(f"--set {item!r}: expected section.key=v1,v2,...")
        key, raw = item.split("=", 1)
        key = key.strip()
        if len(key.split(".")) != 2 or not all(key.split(".")):
            raise ScenarioError(f"--set {item!r}: expected section.key=v1,v2,...")
        parts = [p.strip() for p in raw.split(",")]
        if not parts or any(p == "" for p in parts):
            raise ScenarioError(f"--set {item!r}: empty value in the list")
        grid[key] = [parse_value(p, f"--set {item!r}") for p in parts]
    if not grid:
        raise ScenarioError("gravfg sweep: give at least one --set section.key=v1,v2,...")
    return grid


def _label(point: dict) -> str:
    return "__".join(f"{k}={v}" for k, v in point.items()).replace("/", "_")


def run_sweep(
    scenario: Scenario,
    grid: dict[str, list],
    flights: int,
    estimators: list[str],
    out: str | Path,
    *,
    workers: int | None = None,
    progress: bool | None = None,
    log=None,
    executor=None,
) -> dict:
    """Run every point of the sweep; returns and writes ``DIR/sweep.json``.

    Each point's entry holds, per estimator, the route-averaged mean radial error of each
    flight and their mean and standard deviation over flights (the paper's error bars).
    ``executor`` (:func:`gravfg.executors.make_executor`) serves every point, so its workers
    start, and load the database, once for the whole sweep.
    """
    out = Path(out)
    keys = list(grid)
    points = [dict(zip(keys, vals, strict=True)) for vals in itertools.product(*grid.values())]
    for p in points:  # validate every point before computing anything
        scenario.with_overrides(p)
    rows = []
    for n, p in enumerate(points):
        s = scenario.with_overrides(p)
        if log:
            log(f"sweep point {n + 1}/{len(points)}: {p}")
        res = montecarlo.run(
            s,
            flights,
            estimators,
            out / "points" / _label(p),
            workers=workers,
            progress=progress,
            log=log,
            executor=executor,
        )
        rows.append(_row(p, s, res, estimators))
    summary = {"scenario": scenario.name, "flights": flights, "grid": grid, "points": rows}
    (out / "sweep.json").write_text(json.dumps(summary, indent=1) + "\n")
    write_sweep_report(out, summary, estimators)
    return summary


def _row(point: dict, s: Scenario, res, estimators: list[str]) -> dict:
    """One point's entry of sweep.json from its combined results."""
    row: dict = {"point": point, "estimators": {}}
    with res:
        for e in estimators:
            key = f"{e}_radial_error_m"
            if key not in res:
                continue
            per_flight = np.nanmean(res[key].values, axis=1)
            row["estimators"][e] = {
                "route_mean_m": per_flight.tolist(),
                "mean": float(per_flight.mean()),
                "std": float(per_flight.std()),
            }
    if set(estimators) - {"ins"}:
        row["bound_m"] = _bound(s)
    return row


def rebuild(out: str | Path) -> dict:
    """Rebuild ``sweep.json`` and the sweep report from the points' flight files."""
    from gravfg.scenario import from_dict

    out = Path(out)
    old = json.loads((out / "sweep.json").read_text())
    rows = []
    for r in old["points"]:
        d = out / "points" / _label(r["point"])
        meta = json.loads((d / "run.json").read_text())
        s = from_dict(meta["scenario"], str(d / "run.json"))
        est = list(meta["estimators"])
        res = montecarlo.combine(d, old["flights"])
        rows.append(_row(r["point"], s, res, est))
    summary = {**old, "points": rows}
    (out / "sweep.json").write_text(json.dumps(summary, indent=1) + "\n")
    write_sweep_report(out, summary, est)
    return summary


def _bound(s: Scenario) -> dict:
    """Route-averaged PCRB (filtering, smoothing) of a sweep point, m."""
    from gravfg.bound import route_bound
    from gravfg.maps import GravityDatabase
    from gravfg.trajectory import generate

    db = GravityDatabase.from_config(s.map, base_dir=Path(s.source).parent)
    b = route_bound(s, generate(s.route, s.ins), db)
    return {"filtering": b["filter_rms_m"], "smoothing": b["smoother_rms_m"]}


def sweep_figure(summary: dict, key: str, estimators: list[str], path: Path) -> Path:
    """Route-averaged radial error vs one swept parameter, error bars 1 sigma over flights."""
    grid = summary["grid"]
    others = [k for k in grid if k != key]
    fig, ax = plt.subplots(figsize=(7, 4.2))
    combos = list(itertools.product(*(grid[k] for k in others))) or [()]
    for combo in combos:
        fixed = dict(zip(others, combo, strict=True))
        for e in estimators:
            xs, ms, ss = [], [], []
            for row in summary["points"]:
                if any(row["point"][k] != v for k, v in fixed.items()):
                    continue
                if e in row["estimators"]:
                    xs.append(row["point"][key])
                    ms.append(row["estimators"][e]["mean"])
                    ss.append(row["estimators"][e]["std"])
            if not xs:
                continue
            o = np.argsort(xs)
            lab = LABELS.get(e, e) + ("" if not fixed else f" ({fixed})")
            ax.errorbar(
                np.array(xs)[o],
                np.array(ms)[o] / 1e3,
                np.array(ss)[o] / 1e3,
                marker="o",
                capsize=3,
                color=COLORS.get(e),
                label=lab,
            )
        rows = [r for r in summary["points"] if "bound_m" in r
                and all(r["point"][k] == v for k, v in fixed.items())]  # fmt: skip
        if rows:
            xb = np.array([r["point"][key] for r in rows], float)
            o = np.argsort(xb)
            for kind, style in (("filtering", "k--"), ("smoothing", "k:")):
                yb = np.array([r["bound_m"][kind] for r in rows])[o] / 1e3
                ax.plot(xb[o], yb, style, lw=1.0, label=f"PCRB, {kind} (RMS)")
    xs_all = [v for v in grid[key] if isinstance(v, int | float)]
    if xs_all and min(xs_all) > 0 and max(xs_all) / min(xs_all) >= 50:
        ax.set_xscale("log")
    ax.set_xlabel(key)
    ax.set_ylabel("route-averaged radial error (km)")
    ax.set_title(f"{summary['flights']} flights per point, error bars 1 sigma over flights")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_sweep_report(out: Path, summary: dict, estimators: list[str]) -> Path:
    """``DIR/report.md`` with one figure per swept key and a table of every point."""
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    lines = [
        f"# gravfg sweep: {summary['scenario']}",
        "",
        f"{summary['flights']} flights per point; grid {summary['grid']}",
        "",
    ]
    for key in summary["grid"]:
        p = sweep_figure(summary, key, estimators, figs / f"sweep_{key.replace('.', '_')}.png")
        lines += [f"![{key}]({p.relative_to(out)})", ""]
    est = [e for e in estimators if any(e in r["estimators"] for r in summary["points"])]
    lines += [
        "| point | " + " | ".join(f"{LABELS.get(e, e)} mean ± std (m)" for e in est) + " |",
        "|---|" + "---|" * len(est),
    ]
    for r in summary["points"]:
        cells = [
            f"{r['estimators'][e]['mean']:.0f} ± {r['estimators'][e]['std']:.0f}"
            if e in r["estimators"]
            else ""
            for e in est
        ]
        lines.append(f"| {r['point']} | " + " | ".join(cells) + " |")
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
