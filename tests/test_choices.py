"""Every scenario choice runs, and the online smoother's failure paths end in its fallback.

The choice keys are read from the schema (:data:`gravfg.config.SECTIONS`: fields of rule kind
``"choice"``, and the ``"bool"`` keys, whose values are as fixed), so a value added there is
flown here without a new test. Each value flies a 30 s flight (20 particles, a PF prior every
10 s) of the estimators that read its section, through the Python API, and must change their
per-epoch outputs from the same flight at the key's default (in the conditions, COMPANIONS
and FILE_CONDITIONS, that its effect needs); a sample of the values also goes through
``gravfg validate`` and ``gravfg run`` in a fresh process.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import warnings
from dataclasses import fields

import gtsam
import numpy as np
import pytest

import gravfg
from gravfg import config
from gravfg.estimators import smoother
from gravfg.estimators.smoother import SmootherError, solve
from gravfg.factors import GaussianMixture2D

#: A flight short enough to fly every value in seconds; the keyframe and prior intervals
#: give it PF priors (every 10 s) and a window that slides (10 s lag).
BASE = {
    "route.duration_s": 30.0,
    "pf.particles": 20,
    "pf.particles_max": 40,
    "mpf.particles": 20,
    "smoother.prior_interval_s": 10.0,
    "smoother.online_keyframe_interval_s": 5.0,
    "smoother.lag_s": 10.0,
}
#: The estimators that read each section's choices (a section not listed configures the
#: simulated world, which every estimator reads). The smoothers run the PF ([pf]) for their
#: priors and the MPF in its place under ``smoother.prior_source = "mpf"``.
READERS = {
    "pf": ("pf", "isam2", "batch"),
    "mpf": ("mpf",),
    "smoother": ("isam2", "batch"),
    "ellipse_fit": ("ellipse_fit",),
    "montecarlo": ("ins",),
}
#: Settings beside every value of a key: what its values need to validate (turbulence is
#: flown banked) or to differ at all (a platform model needs a moving mount; altimeter error
#: states an altimeter error to estimate).
_MOVING = {"gradiometer.mount": "strapdown"}
_ALT_ERROR = {"altimeter.bias_m": 2.0, "altimeter.markov_sigma_m": 1.0}
#: They are also the conditions a value's effect is measured in (the reference flight at the
#: key's default has them too). A resampling scheme needs resampling that can tell schemes
#: apart: 20 particles over 30 s do not fall below N_eff/Np = 0.5 (a threshold of 1 resamples
#: every shot), and on the 25 m cloud the weights are so even that the systematic and the
#: stratified sweeps both keep every particle once (a 2 km cloud). A robust kernel needs
#: residuals beyond its threshold (a gradiometer bias of 50 E the smoother does not model).
#: A map slope fitted over the predicted uncertainty needs an uncertainty that is a fraction
#: of the map's correlation length (told 2 km at the start, not 25 m).
COMPANIONS = {
    ("route", "turbulence"): {"world.attitude": "coordinated"},
    ("pf", "platform"): _MOVING,
    ("mpf", "platform"): _MOVING,
    ("smoother", "platform"): _MOVING,
    ("mpf", "altimeter_error"): _ALT_ERROR,
    ("smoother", "altimeter_error"): _ALT_ERROR,
    ("pf", "resampling"): {"pf.resample_threshold": 1.0, "pf.initial_sigma_pos_m": 2000.0},
    ("mpf", "resampling"): {"mpf.resample_threshold": 1.0},
    ("smoother", "robust"): {"map_error.gradiometer_bias_E": 50.0},
    ("smoother", "online_linearisation"): {
        "alignment.position_m": 2000.0,
        "alignment.height_m": 1.0,
    },
}
#: Conditions of one value alone that need a file, by the fixture that makes it: a world on
#: another grid needs another grid (``truth_database``'s default is the map's own).
FILE_CONDITIONS = {("map_error", "kind", "truth_database"): "world_grid"}


def choice_keys() -> list[tuple[str, str, tuple]]:
    """``(section, key, values)`` of every key with a fixed set of values, from the schema."""
    out = []
    for sec, cls in config.SECTIONS.items():
        for f in fields(cls):
            kind = f.metadata["kind"]
            if kind == "choice":
                out.append((sec, f.name, tuple(f.metadata["choices"])))
            elif kind == "bool":
                out.append((sec, f.name, (False, True)))
    return out


def _default(sec: str, key: str):
    f = next(f for f in fields(config.SECTIONS[sec]) if f.name == key)
    return f.default


def _value_overrides(sec: str, key: str, value) -> dict:
    return {**COMPANIONS.get((sec, key), {}), f"{sec}.{key}": value}


CHOICES = [(sec, key, v) for sec, key, values in choice_keys() for v in values]


def _scenario(overrides: dict, base: dict | None = None) -> config.Scenario:
    return gravfg.load_scenario("liverpool_toulouse", {**(BASE if base is None else base),
                                                       **overrides})  # fmt: skip


@pytest.fixture(scope="module")
def db():
    return gravfg.default_database()


@pytest.fixture(scope="module")
def world_grid(tmp_path_factory) -> dict:
    """``[map_error] truth_database``: the shipped grid with its gradient disturbance 10 %
    stronger (a world the navigation map does not hold exactly)."""
    import xarray as xr

    from gravfg.maps.database import DEFAULT_FILE

    path = tmp_path_factory.mktemp("world") / "world.nc"
    with xr.open_dataset(DEFAULT_FILE) as ds:
        ds = ds.load()
    for var in ("disturbance", "disturbance_dh"):
        ds[var] = ds[var].copy(data=ds[var].values * 1.1)
    ds.to_netcdf(path)
    return {"map_error.truth_database": str(path)}


#: Simulated flights by what the simulator reads (every section but the estimators'): the
#: values of an estimator's own section share one flight.
_FLIGHTS: dict = {}
_ESTIMATOR_SECTIONS = frozenset(READERS)


def _flight(s: config.Scenario, db):
    key = tuple(
        (sec, repr(dataclasses.asdict(getattr(s, sec))))
        for sec in config.SECTIONS
        if sec not in _ESTIMATOR_SECTIONS
    )
    if key not in _FLIGHTS:
        _FLIGHTS[key] = gravfg.simulate_flight(s, 0, db)
    return _FLIGHTS[key]


# ------------------------------------------------------------- the online smoother's failures
def _inject(monkeypatch, plan: dict[int, int], exc: type[Exception] = RuntimeError) -> None:
    """Make the window's update at keyframe k fail its first ``plan[k]`` attempts.

    The failure is a factor whose evaluation raises ``exc`` (gtsam's failures reach Python as
    RuntimeError; the code's own is SmootherError) inside ``ISAM2.update``, as a measurement
    that cannot be evaluated fails: iSAM2 has then already taken the keyframe's variables.
    """
    add = solve.SlidingWindow.add
    calls: dict[int, int] = {}

    def failing_add(self, k, factors, values):
        calls[k] = calls.get(k, 0) + 1
        if calls[k] <= plan.get(k, 0):

            def boom(this, v, jacobians):
                raise exc("injected: indeterminant linear system")

            noise = gtsam.noiseModel.Isotropic.Sigma(1, 1.0)
            factors = [*factors, gtsam.CustomFactor(noise, [gtsam.symbol("x", k)], boom)]
        return add(self, k, factors, values)

    monkeypatch.setattr(solve.SlidingWindow, "add", failing_add)


def _acquisition_ends(monkeypatch) -> None:
    """The PF's priors tight (300 m, one mode) at its own means: its acquisition of a 10 km
    start ends at the first prior (a short flight's real cloud stays kilometres wide)."""
    pf_priors = smoother.pf_priors

    def tight(*a, **kw):
        p = pf_priors(*a, **kw)
        cov = np.diag([300.0**2, 300.0**2])[None]
        mixes = []
        for mix in p.mixtures:
            g = mix.moment_matched()
            mixes.append(GaussianMixture2D(np.ones(1), g.means_ne, cov, g.origin_lla))
        return dataclasses.replace(p, mixtures=mixes)

    monkeypatch.setattr(smoother, "pf_priors", tight)


#: A start the online smoother acquires from the PF (``ACQUISITION_SIGMA_M`` < 10 km).
COLD = {
    "alignment.position_m": 10_000.0,
    "alignment.height_m": 1.0,
    "smoother.online_restart": True,
}
#: Keyframes of BASE's online smoother: every 5 s, 0 .. 6 (30 s); priors at 2, 4, 6.
LAST = 6


@pytest.mark.parametrize(
    ("cold", "plan", "exc"),
    [
        (False, {LAST: 1}, RuntimeError),  # the last keyframe
        (False, {2: 1, 3: 1}, RuntimeError),  # two in a row
        (False, {2: 1, 3: 1}, SmootherError),  # the same, the code's own failure
        (True, {2: 1}, RuntimeError),  # the window's first update: the PF's acquisition ended
        (True, {2: 1, 3: 1}, RuntimeError),  # that, and the next
    ],
    ids=[
        "last-keyframe",
        "two-in-a-row",
        "two-in-a-row-smoother-error",
        "acquisition-end",
        "acquisition-end-and-next",
    ],
)
def test_online_update_failure_drops_the_keyframe_and_flags_it(db, monkeypatch, cold, plan, exc):
    """An update that fails drops its keyframe's measurements (the documented fallback of
    :mod:`gravfg.estimators.smoother.solve`): the flight ends, every output is finite, and
    ``fallback`` is 1 exactly at the epochs of the failed keyframes."""
    s = _scenario(COLD if cold else {})
    _, data = _flight(s, db)
    _inject(monkeypatch, plan, exc)
    if cold:
        _acquisition_ends(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no whole-flight fallback
        est, _ = gravfg.run_estimators(s, data, ["isam2"], db)["isam2"]
    kf = s.smoother.online_keyframe_interval_s
    flagged = {int(t // kf) for t in est.t[est.extra["fallback"] == 1.0]}
    assert flagged == set(plan)
    for a in (est.lla, est.cov_ne, est.extra["filtered_lat"], est.extra["filtered_cov_nn"]):
        assert np.all(np.isfinite(a))
    if cold:
        acq = est.t[est.extra["acquiring"] == 1.0]
        assert acq.max() < 2 * kf and est.extra["restarted"][est.t == 2 * kf] == 1.0


@pytest.mark.parametrize(
    ("cold", "plan"),
    [(False, {0: 1}), (False, {3: 2}), (True, {2: 2})],
    ids=["first-update", "again-without-measurements", "acquisition-end-again"],
)
def test_online_failure_without_recourse_falls_back_to_the_pf(db, monkeypatch, cold, plan):
    """The first update failing, or an update failing again without its measurements, leaves
    nothing to go on: the whole flight is the PF's, every epoch flagged, with a warning."""
    s = _scenario(COLD if cold else {})
    _, data = _flight(s, db)
    _inject(monkeypatch, plan)
    if cold:
        _acquisition_ends(monkeypatch)
    with pytest.warns(UserWarning, match="falling back to the PF solution: isam2"):
        est, _ = gravfg.run_estimators(s, data, ["isam2"], db)["isam2"]
    assert np.all(est.extra["fallback"] == 1.0)
    assert np.all(np.isfinite(est.lla)) and np.all(np.isfinite(est.cov_ne))


# ----------------------------------------------------------------------- every choice runs
def _preflight_or_skip(s: config.Scenario, estimators, db) -> None:
    """The preflight ``gravfg run`` does; a value needing data this checkout lacks skips."""
    from gravfg.runs.preflight import preflight

    try:
        preflight(s, list(estimators), db)
    except config.ScenarioError as exc:
        if "gravfg map build" in str(exc) or "no such" in str(exc).lower():
            pytest.skip(f"needs data this checkout lacks: {exc}")
        raise


def _fly(s: config.Scenario, estimators, db):
    """One flight of ``estimators`` through the API, compared with its truth."""
    truth, data = _flight(s, db)
    with warnings.catch_warnings():
        # a smoother falling back to the PF on a plain flight is a choice that does not work
        warnings.filterwarnings("error", message="smoother failed")
        return gravfg.evaluate_flight(s, data, truth, list(estimators), db)


#: The flights of each scenario and estimator set: a value's reference (the same flight at
#: the key's default) is another value's own flight, so the comparison costs no flight.
_FLOWN: dict = {}


def _flown(s: config.Scenario, estimators, db):
    key = (tuple(estimators), repr(dataclasses.asdict(s)))
    if key not in _FLOWN:
        _FLOWN[key] = _fly(s, estimators, db)
    return _FLOWN[key]


def outputs(ds, estimators) -> dict[str, np.ndarray]:
    """Every per-epoch array of ``estimators`` in ``ds`` (errors, covariances, flags), but
    their wall times (``*_ms``), which differ from one run of the same flight to the next."""
    return {
        v: ds[v].values
        for v in ds.data_vars
        if any(v.startswith(f"{e}_") for e in estimators) and not v.endswith("_ms")
    }


def effect(ds, ref, estimators) -> dict[str, float]:
    """Per estimator, the largest relative difference of any of its per-epoch arrays from
    ``ref``'s (by the largest magnitude in ``ref``'s array). NaN where both are NaN is equal;
    NaN against a number, or an array only one of the two has, is an infinite difference."""
    a, b = outputs(ds, estimators), outputs(ref, estimators)
    out = dict.fromkeys(estimators, 0.0)
    for var in a.keys() | b.keys():
        e = max((e for e in estimators if var.startswith(f"{e}_")), key=len)
        if var not in a or var not in b:
            out[e] = math.inf
            continue
        x, y = np.asarray(a[var], float), np.asarray(b[var], float)
        d = np.where(np.isnan(x) & np.isnan(y), 0.0, np.abs(x - y))
        d = np.where(np.isnan(d), np.inf, d)
        scale = float(np.nanmax(np.abs(y), initial=0.0)) or 1.0
        out[e] = max(out[e], float(d.max(initial=0.0)) / scale)
    return out


#: Relative difference above which a value has an effect: far above rounding (1e-16), and
#: far below the smallest effect measured on these flights (``mpf.feedback = "all"``: 2e-6).
EFFECT_MIN = 1e-9


def radial_effect(ds, ref, estimators) -> dict[str, float]:
    """Per estimator with a position, the largest |difference| of its radial error, m."""
    return {
        e: float(np.nanmax(np.abs(ds[v].values - ref[v].values), initial=0.0))
        for e in estimators
        if (v := f"{e}_radial_error_m") in ds
    }


def test_the_same_flight_flown_again_is_identical(db):
    """Every estimator's outputs repeat exactly for the same scenario and data: a value's
    difference from its key's default below is the value's effect, not the estimators' noise."""
    s = _scenario({})
    first = _flown(s, config.ESTIMATORS, db)
    again = _fly(s, config.ESTIMATORS, db)
    assert effect(again, first, config.ESTIMATORS) == dict.fromkeys(config.ESTIMATORS, 0.0)


@pytest.mark.parametrize(
    ("section", "key", "value"), CHOICES, ids=[f"{s}.{k}={v}" for s, k, v in CHOICES]
)
def test_every_choice_runs_and_matters(request, db, section, key, value):
    """A 30 s flight with each value of each choice key, of the estimators that read it,
    ends with finite errors for every estimator and epoch; a value other than the key's
    default changes the per-epoch outputs of some estimator reading it, against the same
    flight (the same companion settings and conditions) at the default."""
    extra = {}
    if (section, key, value) in FILE_CONDITIONS:
        extra = request.getfixturevalue(FILE_CONDITIONS[section, key, value])
    ds = fly_choice(db, section, key, value, BASE, extra)
    default = _default(section, key)
    if value == default:
        return
    estimators = READERS.get(section, config.ESTIMATORS)
    ref = _flown(_scenario({**_value_overrides(section, key, default), **extra}), estimators, db)
    diff = effect(ds, ref, estimators)
    assert max(diff.values()) > EFFECT_MIN, (
        f"{section}.{key} = {value!r} changes no output of {estimators} from {default!r}: "
        f"relative differences {diff}, radial error (m) {radial_effect(ds, ref, estimators)}"
    )


def fly_choice(db, section: str, key: str, value, base: dict, extra: dict | None = None):
    """One value's flight over ``base`` and ``extra``: finite errors of every estimator
    reading it.

    Returns the flight's dataset (:func:`gravfg.evaluate_flight`).
    """
    s = _scenario({**_value_overrides(section, key, value), **(extra or {})}, base)
    estimators = READERS.get(section, config.ESTIMATORS)
    _preflight_or_skip(s, estimators, db)
    ds = _flown(s, estimators, db) if base is BASE else _fly(s, estimators, db)
    n = int(s.route.duration_s) + 1
    for name in estimators:
        if name == "ellipse_fit":  # a gradient estimate only, once its first window is full
            err = ds["ellipse_fit_dgz_error_E"].values
            assert err.size == n and np.isfinite(err[s.ellipse_fit.window :]).all()
            continue
        for var in (f"{name}_radial_error_m", f"{name}_filtered_radial_error_m"):
            if var in ds:
                err = ds[var].values
                assert err.size == n and np.all(np.isfinite(err)), var
    return ds


def _sample_rows() -> list[dict]:
    """Two rows of every choice key at once, each key off its default (where it has one
    other value, both rows take it; with more, the rows take the first and the last)."""
    rows: list[dict] = [{}, {}]
    for sec, key, values in choice_keys():
        others = [v for v in values if v != _default(sec, key)]
        for row, v in zip(rows, (others[0], others[-1]), strict=True):
            row.update(_value_overrides(sec, key, v))
    return rows


def _gravfg(*args: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "gravfg.cli", *args], capture_output=True, text=True, cwd=cwd
    )


def test_every_choice_off_its_default_runs_from_the_command_line(tmp_path):
    """``gravfg validate`` then ``gravfg run`` of every estimator, with every choice key off its
    default at once (each at its last value): exit 0, and every estimator's summary finite.
    (The other row, each key at its first other value: tests/test_slow_choices.py.)"""
    cli_run_every_estimator(tmp_path, _sample_rows()[1])


def cli_run_every_estimator(tmp_path, row: dict) -> None:
    """``gravfg validate`` and ``gravfg run`` of every estimator with ``row`` over BASE."""
    sets = [a for k, v in {**BASE, **row}.items()
            for a in ("--set", f"{k}={json.dumps(v)}")]  # fmt: skip
    every = ",".join(config.ESTIMATORS)
    out = _gravfg("validate", "liverpool_toulouse", *sets, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    out = _gravfg("run", "liverpool_toulouse", "--estimators", every, "--flights", "1",
                  "--workers", "1", "--quiet", "--out", str(tmp_path / "run"), *sets,
                  cwd=tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "Traceback" not in out.stderr
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    for name in config.ESTIMATORS:
        if name != "ellipse_fit":  # (a gradient estimate: no position error)
            rms = summary["estimators"][name]["radial_error_m"]["rms"]
            assert math.isfinite(rms), name


def test_a_cloud_on_one_line_has_infinite_nees_and_draws(tmp_path):
    """A PF cloud resampled onto a few particles on one line (a moving axis's ablation in
    moderate turbulence: the sample row above) has a covariance singular to rounding, whose
    determinant rounds to either sign: its NEES is inf, not a LinAlgError, and the report's
    NEES figure draws around it."""
    import xarray as xr

    from gravfg.analysis import metrics
    from gravfg.report.figures import nees_figure

    line = np.array([[6674.440417671643, -596.1945216738671],
                     [-596.1945216738671, 53.255087382730444]])  # fmt: skip
    ok = np.diag([100.0, 100.0])
    v = metrics.nees(np.ones((2, 2)), np.stack([line, ok]))
    assert v[0] == np.inf and v[1] == pytest.approx(0.02)
    ds = xr.Dataset(
        {"pf_nees": (("flight", "time"), [[1.0, np.inf, 3.0]])}, coords={"time": [0.0, 1.0, 2.0]}
    )
    assert nees_figure(ds, ["pf"], tmp_path / "nees.png").stat().st_size > 1000
