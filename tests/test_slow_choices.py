"""Pairwise combinations of the ``[pf]`` and ``[smoother]`` choices fly (slow tier).

Every pair of values of two choice keys (rule kind ``"choice"`` or ``"bool"`` in
:data:`gravfg.config.SECTIONS`, read from the schema) meets in at least one flight of an
all-pairs design built here by a deterministic greedy generator, not the full product (a few
tens of flights instead of 12 million). The gradiometer's mount is a factor too: the
``platform`` keys do something only on a moving axis. Each combination flies 300 s (PF priors
every 60 s, the online window sliding after 60 s) of the PF and both smoothers, which run the
PF, or the MPF under ``smoother.prior_source = "mpf"``, for their priors.
"""

from __future__ import annotations

import itertools
import math
import warnings

import numpy as np
import pytest
from test_choices import CHOICES, _sample_rows, choice_keys, cli_run_every_estimator, fly_choice

import gravfg

#: The flight: the paper's route, shortened; an altimeter with errors for its error states.
BASE = {
    "route.duration_s": 300.0,
    "pf.particles": 200,
    "pf.particles_max": 1000,
    "altimeter.bias_m": 2.0,
    "altimeter.markov_sigma_m": 1.0,
}
SECTIONS = ("pf", "smoother")
#: Keys of the simulated world in the design beside the estimators' own.
WORLD = ("gradiometer.mount",)
ESTIMATORS = ["pf", "isam2", "batch"]


def factors() -> list[tuple[str, tuple]]:
    """``("section.key", values)`` of the design: the sections' choice keys, then WORLD's."""
    keys = {f"{sec}.{key}": values for sec, key, values in choice_keys()}
    return [(k, v) for k, v in keys.items() if k.split(".")[0] in SECTIONS] + [
        (k, keys[k]) for k in WORLD
    ]


def all_pairs(design: list[tuple[str, tuple]]) -> list[dict]:
    """A covering array of strength 2: every pair of values of two factors in some row.

    Greedy and deterministic: each row starts from the first uncovered pair (in factor and
    value order) and gives every other factor, in order, the value covering the most pairs
    still uncovered with the factors already set (the first such value on a tie).
    """
    values = [v for _, v in design]
    m = len(design)
    uncovered = {
        (i, a, j, b)
        for i, j in itertools.combinations(range(m), 2)
        for a in range(len(values[i]))
        for b in range(len(values[j]))
    }
    rows = []
    while uncovered:
        i, a, j, b = min(uncovered)
        row = {i: a, j: b}
        for p in range(m):
            if p not in row:
                gains = [_gain(uncovered, row, p, c) for c in range(len(values[p]))]
                row[p] = gains.index(max(gains))
        uncovered -= {(p, row[p], q, row[q]) for p, q in itertools.combinations(range(m), 2)}
        rows.append({design[p][0]: values[p][row[p]] for p in range(m)})
    return rows


def _gain(uncovered: set, row: dict, p: int, c: int) -> int:
    """Pairs still uncovered that value ``c`` of factor ``p`` covers with ``row``'s values."""
    return sum(((p, c, q, r) if p < q else (q, r, p, c)) in uncovered for q, r in row.items())


DESIGN = all_pairs(factors())


def test_the_design_covers_every_pair_in_fewer_flights_than_the_product():
    """Every pair of values of two factors meets in some row; the rows are deterministic
    and far fewer than the full product (the default suite: this takes milliseconds)."""
    design = factors()
    for (k1, v1), (k2, v2) in itertools.combinations(design, 2):
        for a, b in itertools.product(v1, v2):
            assert any(r[k1] == a and r[k2] == b for r in DESIGN), (k1, a, k2, b)
    assert DESIGN == all_pairs(factors())
    product = math.prod(len(v) for _, v in design)
    largest = sorted(len(v) for _, v in design)[-2:]
    assert largest[0] * largest[1] <= len(DESIGN) <= 2 * largest[0] * largest[1] < product


@pytest.fixture(scope="module")
def db():
    return gravfg.default_database()


_FLIGHTS: dict = {}


@pytest.mark.slow
@pytest.mark.parametrize("row", range(len(DESIGN)), ids=[f"row{i}" for i in range(len(DESIGN))])
def test_pairwise_choices_fly(db, row):
    """Each combination: the PF and both smoothers fly the 300 s to the end, every epoch's
    error finite, no smoother falling back to the PF for the whole flight."""
    over = DESIGN[row]
    s = gravfg.load_scenario("liverpool_toulouse", {**BASE, **over})
    mount = over["gradiometer.mount"]
    if mount not in _FLIGHTS:
        _FLIGHTS[mount] = gravfg.simulate_flight(s, 0, db)
    truth, data = _FLIGHTS[mount]
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="smoother failed")
        ds = gravfg.evaluate_flight(s, data, truth, ESTIMATORS, db)
    n = int(s.route.duration_s) + 1
    for var in (f"{e}_radial_error_m" for e in [*ESTIMATORS, "isam2_filtered"]):
        err = ds[var].values
        assert err.size == n and np.all(np.isfinite(err)), (var, over)
        assert np.max(err) < 5e4, (var, over)  # (a diverged filter is not an output)


@pytest.mark.slow
def test_every_choice_at_its_first_other_value_runs_from_the_command_line(tmp_path):
    """The default suite's command-line row with each key at its first value other than its
    default: ``gravfg validate`` and ``gravfg run`` of every estimator, exit 0, finite."""
    cli_run_every_estimator(tmp_path, _sample_rows()[0])


#: Every choice's flight of the default suite, ten times longer, with 10 times the particles
#: and the shipped intervals (priors every 60 s, a 60 s lag).
LONG = {
    "route.duration_s": 300.0,
    "pf.particles": 200,
    "pf.particles_max": 1000,
    "mpf.particles": 200,
}


@pytest.mark.slow
@pytest.mark.parametrize(
    ("section", "key", "value"), CHOICES, ids=[f"{s}.{k}={v}" for s, k, v in CHOICES]
)
def test_every_choice_flies_300_s(db, section, key, value):
    """Each value of each choice key: 300 s of the estimators that read it, every epoch's
    error finite."""
    fly_choice(db, section, key, value, LONG)
