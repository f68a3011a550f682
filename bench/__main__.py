"""Run every benchmark of the project and print one table: figure, median, target, pass/fail."""

from __future__ import annotations

import argparse
import importlib
import os
import platform
import sys

MODULES = [
    "bench_ins",
    "bench_truth",
    "bench_maps",
    "bench_gradiometer",
    "bench_pf",
    "bench_platform",
    "bench_factors",
    "bench_bound",
    "bench_smoother",
    "bench_error_states",
    "bench_isam2_profile",
    "bench_bank",
    "bench_logs",
    "bench_montecarlo",
    "bench_cost",
]


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def print_table(rows: list[dict]) -> None:
    print(f"machine: {machine()}")
    print("| figure | median | target | pass |")
    print("|---|---|---|---|")
    for r in rows:
        tgt = "" if r.get("target") is None else f"{r['target']:g} {r['unit']}"
        ok = {True: "pass", False: "FAIL", None: ""}[r.get("passed")]
        print(f"| {r['name']} | {r['median']:.4g} {r['unit']} | {tgt} | {ok} |")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m bench",
        description="Run the benchmarks and print one table (figure, median, target, pass); "
        "exit 1 if a figure misses its target. A full run takes about 10 minutes on 2 cores.",
    )
    ap.add_argument("--quick", action="store_true", help="fewer repeats, shorter routes")
    ap.add_argument("--only", nargs="+", choices=MODULES, metavar="MODULE",
                    help=f"run only these ({', '.join(MODULES)})")  # fmt: skip
    args = ap.parse_args(argv)
    quick = args.quick
    rows: list[dict] = []
    for name in args.only or MODULES:
        try:
            mod = importlib.import_module(f"bench.{name}")
        except ImportError as exc:
            print(f"skipping {name}: {exc}", file=sys.stderr)
            continue
        rows += mod.run(quick=quick) if "quick" in mod.run.__code__.co_varnames else mod.run()
    print_table(rows)
    return 0 if all(r.get("passed") is not False for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
