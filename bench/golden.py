"""Bit-for-bit check of a refactor: one short flight's every array, before and after.

``python -m bench.golden write FILE.npz`` simulates flight 1 of the paper's scenario over
400 s, runs every estimator and stores every simulated array (truth, IMU, altimeter, shots) and
every per-epoch result; ``python -m bench.golden compare A.npz B.npz`` lists the arrays that
differ. A pure move of code changes none but the measured times (``*_update_ms``, wall times).
The restructure along the data flow was checked this way (only ``isam2_update_ms`` differed).
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np

#: Arrays that measure time on the machine, not the computation.
TIMINGS = ("isam2_update_ms", "isam2_marginalise_ms")


def arrays(duration_s: float = 400.0, flight: int = 1) -> dict[str, np.ndarray]:
    """Every simulated array and every estimator output of one short flight."""
    import gravfg

    s = gravfg.load_scenario("liverpool_toulouse", {"route.duration_s": duration_s})
    db = gravfg.default_database()
    truth, data = gravfg.simulate_flight(s, flight, db)
    out: dict[str, np.ndarray] = {}
    for obj, prefix in ((truth, "truth"), (data, "data")):
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if isinstance(v, np.ndarray):
                out[f"{prefix}_{f.name}"] = v
            elif dataclasses.is_dataclass(v):
                for g in dataclasses.fields(v):
                    w = getattr(v, g.name)
                    if isinstance(w, np.ndarray):
                        out[f"{prefix}_{f.name}_{g.name}"] = w
    ds = gravfg.run_flight(s, flight, list(gravfg.ESTIMATORS), db)
    for k in ds.data_vars:
        out[f"ds_{k}"] = ds[k].values
    return out


def compare(a: dict, b: dict, rtol: float = 0.0) -> list[str]:
    """Names of the arrays that are missing on one side or differ (NaN equal to NaN).

    With ``rtol > 0`` an array differs when some element differs by more than ``rtol`` times
    the array's largest magnitude (a change of rounding, not of the computation, passes).
    """
    bad = sorted(set(a) ^ set(b))
    for k in sorted(set(a) & set(b)):
        x, y = a[k], b[k]
        if np.array_equal(x, y, equal_nan=True):
            continue
        if rtol > 0 and x.shape == y.shape and x.dtype.kind == y.dtype.kind == "f":
            if np.array_equal(np.isnan(x), np.isnan(y)):
                ok = ~np.isnan(x)
                scale = float(np.max(np.abs(x[ok]), initial=0.0))
                if np.all(np.abs(x[ok] - y[ok]) <= rtol * scale):
                    continue
        bad.append(k)
    return bad


def largest_differences(a: dict, b: dict, names: list[str]) -> dict[str, float]:
    """The largest element difference of each named array over its largest magnitude."""
    out = {}
    for k in names:
        if k in a and k in b and a[k].shape == b[k].shape and a[k].dtype.kind == "f":
            ok = ~(np.isnan(a[k]) | np.isnan(b[k]))
            scale = float(np.max(np.abs(a[k][ok]), initial=0.0)) or 1.0
            out[k] = float(np.max(np.abs(a[k][ok] - b[k][ok]), initial=0.0)) / scale
    return out


def main(argv: list[str]) -> int:
    if len(argv) == 2 and argv[0] == "write":
        np.savez(argv[1], **arrays())
        print(f"wrote {argv[1]}")
        return 0
    if len(argv) in (3, 5) and argv[0] == "compare":
        rtol = 0.0
        if len(argv) == 5:
            if argv[3] != "--rtol":
                return _usage()
            rtol = float(argv[4])
        a, b = dict(np.load(argv[1])), dict(np.load(argv[2]))
        bad = compare(a, b, rtol)
        real = [k for k in bad if not k.endswith(TIMINGS)]
        print(f"{len(a)} arrays; differ: {bad or 'none'}")
        for k, d in largest_differences(a, b, real).items():
            print(f"  {k}: largest difference {d:.3g} of its largest magnitude")
        return 1 if real else 0
    return _usage()


def _usage() -> int:
    print(
        "usage: python -m bench.golden write FILE.npz | compare A.npz B.npz [--rtol R]",
        file=sys.stderr,
    )
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
