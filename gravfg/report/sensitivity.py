"""The sensitivity report: rows (error sources) x estimators, drawn from ``sensitivity.json``.

It computes nothing: every number comes from :mod:`gravfg.runs.sensitivity`. With both models
(``before``: the baseline's estimator settings; ``after``: the realistic scenario's)
each estimator has a ``before`` and an ``after`` column side by side, and the figure draws
``before`` hollow and ``after`` filled; an estimator that reads no model key (the INS) has one
column. A directory with ``before`` alone draws exactly the table and figure without models.
"""

from __future__ import annotations

import json
from pathlib import Path


def _flights(n) -> str:
    return f"{n} flight" + ("" if n == 1 else "s")


def _num(x: float | None, fmt: str) -> str:
    return "n/a" if x is None else format(x, fmt)


def cell_text(cell: dict | None, flights: int | None = None) -> str:
    """``RMS m / NEES / % outside`` of one cell (``n/a`` where the estimator has no covariance).

    ``flights``: the column's planned flights; a cell holding another number says so.
    """
    if cell is None:
        return "not run yet"
    frac = cell.get("fraction_outside")
    text = f"{_num(cell.get('rms_m'), '.1f')} / {_num(cell.get('nees_mean'), '.2f')} / " + (
        "n/a" if frac is None else f"{100 * frac:.1f} %"
    )
    if flights is not None and cell.get("flights") != flights:
        text += f" ({_flights(cell.get('flights'))})"
    return text


def columns(summary: dict) -> list[str]:
    """The table's columns: every output with a position (``isam2`` adds ``isam2_filtered``)."""
    held = [n for r in summary["rows"] for k in _cell_keys(r) for n in (r.get(k) or {})]
    cols = []
    for e in summary["estimators"]:
        for n in [e, f"{e}_filtered"] if e == "isam2" else [e]:
            if e == "ellipse_fit" and n not in held:
                continue  # no position estimate: nothing to tabulate
            cols.append(n)
    return cols


def models(summary: dict) -> list[str]:
    """The models a summary holds (``["before"]`` for a directory without models)."""
    return list(summary.get("models") or ["before"])


def _cells_key(model: str) -> str:
    return "cells" if model == "before" else f"cells_{model}"


def _cell_keys(row: dict) -> list[str]:
    """The keys of a row's cells, whichever models it was flown with."""
    return [k for k in row if k == "cells" or k.startswith("cells_")]


def model_columns(summary: dict) -> list[tuple[str, str]]:
    """``(output, model)`` per table column: each output's models side by side.

    An output of an estimator in ``summary["model_blind"]`` (the INS) has its ``before``
    column only, whichever models were flown: it reads no model key, so ``before`` is all
    of it (with ``after`` alone too).
    """
    ms = models(summary)
    blind = set(summary.get("model_blind") or [])
    cols: list[tuple[str, str]] = []
    for c in columns(summary):
        cols += [(c, "before")] if c.removesuffix("_filtered") in blind else [(c, m) for m in ms]
    return cols


def table_lines(summary: dict) -> list[str]:
    """The markdown table: one line per row of the sensitivity, one column per output and model.

    With one model the header names the outputs alone (``pf (2 flights)``); with both, each
    output's ``before`` and ``after`` side by side (``pf before (2 flights)``).
    """
    cols = model_columns(summary)
    tagged = models(summary) != ["before"]  # name the model where it is not the baseline's alone
    blind = set(summary.get("model_blind") or [])
    planned = {n: summary["flights"][n.removesuffix("_filtered")] for n, _ in cols}

    def head(n: str, m: str) -> str:
        tag = f" {m}" if tagged and n.removesuffix("_filtered") not in blind else ""
        return f"{n}{tag} ({_flights(planned[n])})"

    lines = [
        "| row | " + " | ".join(head(n, m) for n, m in cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    for r in summary["rows"]:
        if r.get("same_as"):
            cells = [f"same as {r['same_as']}"] * len(cols)
        else:
            cells = [cell_text((r.get(_cells_key(m)) or {}).get(n), planned[n]) for n, m in cols]
        lines.append(f"| {r['row']} | " + " | ".join(cells) + " |")
    return lines


def sensitivity_figure(summary: dict, path: str | Path) -> Path | None:
    """Draw RMS and mean NEES per row and estimator (log scales), from ``summary`` alone.

    Left: each estimator's RMS radial error, the unaided INS's as the reference line of each
    row; right: its mean NEES, with 2 (consistent, 2 dof) marked. With one model, bars; with
    both, markers: ``before`` hollow, ``after`` filled, joined per row (crosses for an estimator
    that reads no model key, the INS). Rows "same as" another
    are drawn with that row's values. None when no row has a value to draw.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = columns(summary)
    rows = summary["rows"]
    by_name = {r["row"]: r for r in rows}

    def value(r, c, key, model="before"):
        src = by_name.get(r["same_as"], r) if r.get("same_as") else r
        cell = (src.get(_cells_key(model)) or {}).get(c)
        v = None if cell is None else cell.get(key)
        return float("nan") if v is None else float(v)

    names = [r["row"] for r in rows]
    y = list(range(len(rows)))
    fig, (ax_r, ax_n) = plt.subplots(1, 2, figsize=(11, 0.55 * len(rows) + 1.8), sharey=True)
    drawn = False
    width = 0.8 / max(len(cols), 1)
    both = len(models(summary)) > 1
    blind = set(summary.get("model_blind") or [])
    for j, c in enumerate(cols):
        off = [k - 0.4 + width * (j + 0.5) for k in y]
        if not both:
            m = "before" if c.removesuffix("_filtered") in blind else models(summary)[0]
            rms = [value(r, c, "rms_m", m) for r in rows]
            nees = [value(r, c, "nees_mean", m) for r in rows]
            if any(v == v for v in rms):
                ax_r.barh(off, rms, height=width, label=c)
                drawn = True
            if c != "ins" and any(v == v for v in nees):
                ax_n.barh(off, nees, height=width, label=c, color=f"C{j}")
            continue
        # both models: before hollow, after filled, joined by a line per row
        for m in models(summary):
            if m == "after" and c.removesuffix("_filtered") in blind:
                continue
            rms = [value(r, c, "rms_m", m) for r in rows]
            nees = [value(r, c, "nees_mean", m) for r in rows]
            one = c.removesuffix("_filtered") in blind  # one model only: its own marker
            style = {
                "marker": "x" if one else "o",
                "ls": "none",
                "color": f"C{j}",
                "markerfacecolor": "none" if m == "before" else f"C{j}",
                "label": c if one else f"{c} {m}",
            }
            if any(v == v for v in rms):
                ax_r.plot(rms, off, **style)
                drawn = True
            if c != "ins" and any(v == v for v in nees):
                ax_n.plot(nees, off, **style)
        if c.removesuffix("_filtered") not in blind:
            for k, r in enumerate(rows):
                for ax, key in ((ax_r, "rms_m"), (ax_n, "nees_mean")):
                    xs = [value(r, c, key, m) for m in ("before", "after")]
                    if all(v == v for v in xs):
                        ax.plot(xs, [off[k]] * 2, color=f"C{j}", lw=0.8, alpha=0.6)
    if not drawn:
        plt.close(fig)
        return None
    ax_r.set_xscale("log")
    ax_r.set_xlabel("RMS radial error, m")
    ax_r.set_yticks(y, names)
    ax_r.invert_yaxis()
    ax_r.grid(True, axis="x", which="both", alpha=0.3)
    ax_n.set_xscale("log")
    ax_n.axvline(2.0, color="k", ls="--", lw=1, label="consistent (2)")
    ax_n.set_xlabel("mean NEES (2 dof)")
    handles, labels = ax_r.get_legend_handles_labels()
    h_n, l_n = ax_n.get_legend_handles_labels()
    k = l_n.index("consistent (2)")
    handles.append(h_n[k])  # the "consistent" line
    labels.append(l_n[k])
    ncol = len(labels) if len(labels) <= 6 else (len(labels) + 1) // 2
    fig.legend(handles, labels, loc="lower center", ncol=ncol, fontsize=8, frameon=False)
    ax_n.grid(True, axis="x", which="both", alpha=0.3)
    fig.suptitle(
        f"{summary['realistic']}: each error source alone, and all (vs {summary['baseline']})"
        + ("\nhollow: estimators before (baseline's settings), filled: after" if both else "")
    )
    fig.tight_layout(rect=(0, 0.06 if ncol == len(labels) else 0.1, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _models_lines(summary: dict) -> list[str]:
    """The paragraph saying which estimator settings the columns were flown with (none: before)."""
    ms = models(summary)
    if "after" not in ms:
        return []
    settings = (
        ", ".join(
            f"`{k} = {json.dumps(v)}`" for k, v in (summary.get("model_overrides") or {}).items()
        )
        or "none"
    )
    if len(ms) > 1:
        text = (
            "Models: `before` flies each row with the baseline's estimator settings; `after` "
            f"the same world with the realistic scenario's ({settings})."
        )
        blind = " flown before only."
    else:
        text = (
            "Models: `after` alone: each row is flown with the realistic scenario's estimator "
            f"settings ({settings})."
        )
        blind = " its column is the baseline's, the same flights."
    if summary.get("model_blind"):
        text += f" {', '.join(summary['model_blind'])} reads none of these settings:" + blind
    return [text, ""]


def write_sensitivity_report(out: str | Path, summary: dict) -> Path:
    """Write ``DIR/report.md``: the command, the table, what each row and cell means."""
    out = Path(out)
    thr = summary["nees_threshold"]
    pct = 100 * summary["level"]
    flights = ", ".join(f"{e} {n}" for e, n in summary["flights"].items())
    lines = [
        f"# gravfg sensitivity: {summary['realistic']} against {summary['baseline']}",
        "",
        "```",
        summary["command"],
        "```",
        "",
        f"Flights per cell: {flights}"
        + (" (isam2_filtered: isam2's flights)." if "isam2" in summary["flights"] else "."),
        "",
        f"Cells: RMS radial error (m) / mean NEES of the horizontal error / % of epochs "
        f"outside the estimator's own {pct:g} % ellipse (NEES > {thr:.2f}, the chi-square(2) "
        f"{pct:g} % quantile; a consistent estimator has {100 - pct:g} % outside). `n/a`: the "
        "estimator reports no covariance (the unaided INS).",
        "",
        *_models_lines(summary),
        *table_lines(summary),
        "",
        *(
            ["![sensitivity](figures/sensitivity.png)", ""]
            if sensitivity_figure(summary, out / "figures" / "sensitivity.png")
            else []
        ),
        "Rows: `paper` is the baseline; each source row is the baseline with only that "
        "source's keys taken from the realistic scenario; `all` is the realistic scenario. "
        "A row `same as X` has the same scenario as row X and was not run."
        + (
            " The ellipse fit estimates no position: it has no column."
            if "ellipse_fit" in summary["estimators"] and "ellipse_fit" not in columns(summary)
            else ""
        ),
        "",
        "| row | overrides of the baseline |",
        "|---|---|",
    ]
    for r in summary["rows"]:
        ov = ", ".join(f"`{k} = {json.dumps(v)}`" for k, v in r["overrides"].items()) or "none"
        lines.append(f"| {r['row']} | {ov} |")
    lines += [
        "",
        "Sources: " + "; ".join(f"{n} = {m}" for n, m in summary["sources"].items()) + ".",
    ]
    if summary.get("overrides"):
        sets = ", ".join(f"`{k} = {json.dumps(v)}`" for k, v in summary["overrides"].items())
        lines += ["", f"Every row with `--set` {sets}."]
    path = out / "report.md"
    tmp = path.with_name(".report.md.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
    return path
