"""The sweep figures (route-averaged error against the swept value) and the sweep report.

A paired axis (``a.x+b.y``, :mod:`gravfg.runs.sweep`) is drawn and tabulated under its first
key's name, the x label naming the keys set with it. With the INS among the estimators, the
report states for each other estimator the swept values at which its mean route-averaged error
is below the INS's (the map-accuracy design chart: the accuracy at which the advantage returns).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

pass  # noqa: E402
from gravfg.report.figures import COLORS, LABELS  # noqa: E402  # noqa: E402

#: Line style and marker of each combination of the other axes.
_STYLES = (("-", "o"), ("--", "s"), (":", "^"), ("-.", "D"))


def _short(fixed: dict) -> str:
    """``{'pf.platform': 'model'}`` -> ``pf.platform=model`` (a legend's label)."""
    return ", ".join(f"{k}={v}" for k, v in fixed.items())


def _name(axis: str) -> str:
    return axis.split("+")[0]


def sweep_figure(summary: dict, key: str, estimators: list[str], path: Path) -> Path:
    """Route-averaged radial error vs one swept parameter, error bars 1 sigma over flights.

    ``key``: an axis of ``summary["grid"]``; a paired axis (``a.x+b.y``) is drawn against its
    first key, as the points are labelled.
    """
    axis, key = key, _name(key)
    grid = {_name(a): v for a, v in summary["grid"].items()}
    others = [k for k in grid if k != key]
    values = grid[key]
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in values)

    def xpos(v):  # a categorical axis (e.g. a model's name) is drawn at its index
        return v if numeric else values.index(v)

    with_nees = any("nees_mean" in v for r in summary["points"] for v in r["estimators"].values())
    if with_nees:
        fig, (ax, axn) = plt.subplots(2, 1, figsize=(7, 6.6), sharex=True,
                                      gridspec_kw={"height_ratios": (2, 1)})  # fmt: skip
    else:
        fig, ax = plt.subplots(figsize=(7, 4.2))
        axn = None
    combos = [dict(zip(others, c, strict=True))
              for c in itertools.product(*(grid[k] for k in others))] or [{}]  # fmt: skip
    drawn: list[tuple] = []  # curves already drawn (the INS and the bound repeat across combos)
    for ci, fixed in enumerate(combos):
        style = _STYLES[ci % len(_STYLES)]
        for e in estimators:
            _draw_estimator(ax, axn, summary, key, xpos, e, fixed, combos, style, drawn)
        _draw_bounds(ax, summary, key, xpos, fixed, drawn)
    xs_all = [v for v in grid[key] if isinstance(v, int | float)]
    if numeric and xs_all and min(xs_all) > 0 and max(xs_all) / min(xs_all) >= 50:
        ax.set_xscale("log")
    if not numeric:
        for a in (ax, axn) if with_nees else (ax,):
            a.set_xticks(range(len(values)), [str(v) for v in values])
    paired = axis.split("+")[1:]
    xlabel = key + (f" (= {', '.join(paired)})" if paired else "")
    if with_nees:
        axn.axhline(2.0, color="k", lw=0.8, ls="--", label="consistent (2)")
        axn.set_yscale("log")
        axn.set_ylabel("mean NEES (2 dof)")
        axn.grid(alpha=0.3, which="both")
        axn.set_xlabel(xlabel)
        axn.legend(fontsize=7)
    else:
        ax.set_xlabel(xlabel)
    ax.set_ylabel("route-averaged radial error (km)")
    ax.set_title(f"{summary['flights']} flights per point, error bars 1 sigma over flights")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _at(r: dict, fixed: dict) -> bool:
    """Whether point ``r`` holds the other axes at ``fixed``."""
    return all(r["point"][k] == v for k, v in fixed.items())


def _points(
    summary: dict, key: str, xpos, e: str, fixed: dict, field: str
) -> tuple[np.ndarray, ...]:
    """(x, value, std) of ``e``'s ``field`` over the points at ``fixed``, sorted by x."""
    rows = [r for r in summary["points"] if e in r["estimators"]
            and field in r["estimators"][e] and _at(r, fixed)]  # fmt: skip
    x = np.array([xpos(r["point"][key]) for r in rows], float)
    y = np.array([r["estimators"][e][field] for r in rows], float)
    sd = np.array([r["estimators"][e].get("std", np.nan) for r in rows], float)
    o = np.argsort(x)
    return x[o], y[o], sd[o]


def _draw_estimator(ax, axn, summary, key, xpos, e, fixed, combos, style, drawn) -> None:
    """``e``'s error (and, on ``axn``, its NEES) at ``fixed``, unless already drawn."""
    x, m, sd = _points(summary, key, xpos, e, fixed, "mean")
    if not x.size:
        return
    curve = (e, tuple(x), tuple(m))
    if curve in drawn:  # the same values at every combination (it ignores the others)
        return
    drawn.append(curve)
    same = all(
        np.array_equal(_points(summary, key, xpos, e, c, "mean")[1], m) for c in combos
    )  # it does not depend on the other axes: no combination in its label
    lab = LABELS.get(e, e) + ("" if not fixed or same else f" ({_short(fixed)})")
    line = ax.errorbar(x, m / 1e3, sd / 1e3, marker=style[1], ls=style[0], capsize=3,
                       color=COLORS.get(e), label=lab)  # fmt: skip
    if axn is not None:
        xn, yn, _ = _points(summary, key, xpos, e, fixed, "nees_mean")
        if xn.size:
            axn.plot(xn, yn, marker=style[1], ls=style[0],
                     color=line.lines[0].get_color(), label=lab)  # fmt: skip


def _draw_bounds(ax, summary: dict, key: str, xpos, fixed: dict, drawn: list) -> None:
    """The filtering and smoothing bounds at ``fixed``, unless already drawn."""
    rows = [r for r in summary["points"] if "bound_m" in r and _at(r, fixed)]
    if not rows:
        return
    xb = np.array([xpos(r["point"][key]) for r in rows], float)
    o = np.argsort(xb)
    for kind, bstyle in (("filtering", "k--"), ("smoothing", "k:")):
        yb = np.array([r["bound_m"][kind] for r in rows])[o] / 1e3
        curve = ("bound", kind, tuple(xb[o]), tuple(yb))
        if curve in drawn:
            continue
        drawn.append(curve)
        ax.plot(xb[o], yb, bstyle, lw=1.0, label=f"PCRB, {kind} (RMS)")


def below_ins(summary: dict, estimator: str) -> list[dict]:
    """The points at which ``estimator``'s mean route-averaged error is below the INS's."""
    out = []
    for r in summary["points"]:
        est = r["estimators"]
        if estimator in est and _INS in est and est[estimator]["mean"] < est[_INS]["mean"]:
            out.append(r["point"])
    return out


#: The unaided INS's entry, the reference of the advantage table.
_INS = "ins"


#: An estimator "degrades" where its mean error first exceeds this factor of its value at the
#: axis's smallest point (the tilt requirement: the tilt an estimator tolerates).
DEGRADATION_FACTOR = 1.5


def degradation_point(xs, means, factor: float = DEGRADATION_FACTOR) -> float | None:
    """Where ``means`` (over increasing ``xs``) first exceeds ``factor x means[0]``.

    Linear between the two points that straddle it; None if it never does (the error stays
    within the factor over the whole axis).
    """
    xs = np.asarray(xs, float)
    m = np.asarray(means, float)
    o = np.argsort(xs)
    xs, m = xs[o], m[o]
    limit = factor * m[0]
    above = np.flatnonzero(m > limit)
    if above.size == 0:
        return None
    i = int(above[0])
    if i == 0:
        return float(xs[0])
    return float(xs[i - 1] + (limit - m[i - 1]) / (m[i] - m[i - 1]) * (xs[i] - xs[i - 1]))


def degradation_lines(summary: dict, estimators: list[str]) -> list[str]:
    """Markdown: per numeric axis, estimator and combination of the others, where it degrades."""
    grid = {_name(a): v for a, v in summary["grid"].items()}
    lines: list[str] = []
    for key, values in grid.items():
        if len(values) < 2 or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                      for v in values):  # fmt: skip
            continue
        others = [k for k in grid if k != key]
        rows = []
        for combo in itertools.product(*(grid[k] for k in others)):
            fixed = dict(zip(others, combo, strict=True))
            for e in estimators:
                pts = [(r["point"][key], r["estimators"][e]["mean"]) for r in summary["points"]
                       if e in r["estimators"]
                       and all(r["point"][k] == v for k, v in fixed.items())]  # fmt: skip
                if len(pts) < 2:
                    continue
                x, m = zip(*pts, strict=True)
                d = degradation_point(x, m)
                where = f"{d:.3g}" if d is not None else f"beyond {max(x):g}"
                m0 = m[int(np.argmin(x))]
                lab = LABELS.get(e, e)
                rows.append(f"| {lab} | {_short(fixed) or '-'} | {m0:.0f} | {where} |")
        if rows:
            lines += [
                f"Where each estimator's mean error first exceeds {DEGRADATION_FACTOR:g} x its "
                f"value at the smallest `{key}` (linear between points):",
                "",
                f"| estimator | with | mean error at the smallest (m) | `{key}` where it degrades "
                "|",
                "|---|---|---|---|",
                *rows,
                "",
            ]
    return lines


def advantage_lines(summary: dict, estimators: list[str]) -> list[str]:
    """Markdown: per estimator, where its mean is below the unaided INS's (none without it)."""
    others = [e for e in estimators if e != "ins"]
    if "ins" not in estimators or not others:
        return []
    lines = [
        "Below the unaided INS (mean route-averaged radial error):",
        "",
        "| estimator | points below the INS |",
        "|---|---|",
    ]
    for e in others:
        pts = below_ins(summary, e)
        if len(summary["grid"]) == 1:
            text = ", ".join(str(next(iter(p.values()))) for p in pts)
        else:
            text = "; ".join(str(p) for p in pts)
        lines.append(f"| {LABELS.get(e, e)} | {text or 'none'} |")
    return [*lines, ""]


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
    for axis in summary["grid"]:
        key = _name(axis)
        p = sweep_figure(summary, axis, estimators, figs / f"sweep_{key.replace('.', '_')}.png")
        lines += [f"![{key}]({p.relative_to(out)})", ""]
        if "+" in axis:
            lines += [f"`{key}`: every key of `{axis}` takes the point's value.", ""]
    est = [e for e in estimators if any(e in r["estimators"] for r in summary["points"])]
    lines += advantage_lines(summary, est)
    lines += degradation_lines(summary, est)
    lines += [
        "| point | " + " | ".join(f"{LABELS.get(e, e)} mean ± std (m), NEES" for e in est) + " |",
        "|---|" + "---|" * len(est),
    ]

    def cell(r: dict, e: str) -> str:
        if e not in r["estimators"]:
            return "no usable flight" if not r["estimators"] and r.get("missing_flights") else ""
        v = r["estimators"][e]
        text = f"{v['mean']:.0f} ± {v['std']:.0f}"
        text += f", {v['nees_mean']:.2f}" if "nees_mean" in v else ""
        if r.get("missing_flights"):  # the point's mean is over fewer flights than the others'
            text += f" ({len(v['route_mean_m'])} of {summary['flights']} flights)"
        return text

    for r in summary["points"]:
        cells = [cell(r, e) for e in est]
        lines.append(f"| {r['point']} | " + " | ".join(cells) + " |")
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
