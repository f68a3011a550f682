"""Review fixes: one source for each constant and rule, no silent fallbacks or shims.

Each test fails on the code before its fix (the item's name is in the test's name).
"""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from gravfg import config

SHORT = {"route.duration_s": 120, "pf.particles": 50}


@pytest.fixture(scope="module")
def short():
    return config.load("liverpool_toulouse", SHORT)


@pytest.fixture(scope="module")
def sim(short, db):
    from gravfg.runs.runner import simulate_flight

    return simulate_flight(short, 0, db)


# ------------------------------------------------------------------ A2
def test_A2_pf_prior_inflation_defaults_to_the_scenario(short, db, sim):
    """The PF mixture priors' covariance inflation (the double-counting guard) has one source,
    ``smoother.prior_inflation``: pf_priors without an explicit inflation uses the scenario's
    value, not a module constant."""
    from gravfg.estimators.smoother import priors

    _, data = sim
    s = short.with_overrides({"smoother.prior_inflation": 3.0})
    assert priors.pf_priors(s, data, db, np.random.default_rng(0)).inflation == 3.0
    assert not hasattr(priors, "PRIOR_INFLATION")


# ------------------------------------------------------------------ A3
def test_A3_bias_prior_is_the_level_flight_equivalent_bias():
    """In level flight the simulator's constant error b + M f, f = (0, 0, -g), has per-axis
    sigma hypot(b, m g) (x, y) and hypot(b, s g) (z): the smoother's B(0) prior and the bound's
    initial bias covariance are both that one formula (scale and misalignment chosen unequal,
    40 ppm and 5 micro-rad, so that the axes differ: 30.4 / 30.4 / 50 micro-g)."""
    from gravfg import earth
    from gravfg.estimators.smoother.imu_model import ImuNoise
    from gravfg.sim.imu import ImuErrors

    s = config.load(
        "liverpool_toulouse",
        {"ins.accel_scale_ppm": 40.0, "ins.accel_nonorthogonality_urad": 5.0},
    )
    g = float(earth.normal_gravity(np.radians(s.route.start_lat_deg), s.route.height_m))
    f = np.array([0.0, 0.0, -g])
    rng = np.random.default_rng(1)
    draws = np.empty((20000, 3))
    for i in range(draws.shape[0]):
        e = ImuErrors.draw(s.ins, rng)
        draws[i] = e.accel_bias + e.accel_M @ f
    want = draws.std(axis=0)
    noise = ImuNoise.from_config(s.ins, g)
    got = np.asarray(noise.bias_prior().sigmas())
    np.testing.assert_allclose(got[:3], want, rtol=0.03)
    assert got[2] > 1.5 * got[0]  # the axes do differ
    np.testing.assert_allclose(got[3:], s.ins.gyro_bias, rtol=1e-12)
    # the bound's initial covariance uses the same sigmas
    accel, gyro = s.ins.level_flight_bias_sigmas(g)
    np.testing.assert_allclose(got, np.r_[accel, gyro], rtol=1e-12)


# ------------------------------------------------------------------ A4 + A5
def _config_fallbacks() -> list[str]:
    """``getattr(x, "<config key>", default)`` and ``d.get("<config key>", default)`` calls in
    gravfg/, where ``<config key>`` is a field of any scenario section."""
    import gravfg

    keys = {f.name for cls in config.SECTIONS.values() for f in dataclasses.fields(cls)}
    pkg = Path(gravfg.__file__).resolve().parent
    hits = []
    for p in sorted(pkg.rglob("*.py")):
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            if isinstance(f, ast.Name) and f.id == "getattr" and len(node.args) == 3:
                key = node.args[1]
            elif (
                isinstance(f, ast.Attribute)
                and f.attr in ("get", "pop", "setdefault")
                and len(node.args) == 2
            ):
                key = node.args[0]
            else:
                continue
            if isinstance(key, ast.Constant) and key.value in keys:
                hits.append(f"{p.relative_to(pkg.parent)}:{node.lineno} {key.value}")
    return hits


def test_A4_A5_no_fallback_defaults_on_validated_config():
    """A validated scenario section always holds every key, so the schema's default is the only
    default: no getattr(section, key, default) or dict.get(key, default) that could silently
    pick another one (graph.py fell back to shot_noise "isotropic" where the schema says
    "signal")."""
    hits = _config_fallbacks()
    assert hits == [], hits


# ------------------------------------------------------------------ B3c
def test_B3c_pf_class_defaults_are_the_schemas():
    """BootstrapPF's defaults are the scenario schema's [pf] defaults (one source): in particular
    its default feedback does not feed the attitude correction back into the INS (the "all"
    setting drifts to 34 km against 0.55 km), and it equals config.Pf().feedback."""
    import inspect

    from gravfg.estimators.pf import ATT, FEEDBACK_PARTS, POS, VEL, BootstrapPF

    class _Model:
        def initial(self, n, rng):
            return np.zeros((n, 8))

    cfg = config.Pf()
    pf = BootstrapPF(_Model(), 4, np.random.default_rng(0))
    assert np.all(pf.mask[ATT] == 0.0)
    assert np.all(pf.mask[POS] == 1.0) and np.all(pf.mask[VEL] == 1.0)
    ref = BootstrapPF(_Model(), 4, np.random.default_rng(0), feedback=cfg.feedback)
    np.testing.assert_array_equal(pf.mask, ref.mask)
    assert (pf.scheme, pf.threshold, pf.gain) == (cfg.resampling, cfg.resample_threshold, cfg.gain)
    defaults = {k: p.default for k, p in inspect.signature(BootstrapPF).parameters.items()}
    assert defaults["feedback"] == cfg.feedback
    choices = next(f for f in dataclasses.fields(config.Pf) if f.name == "feedback")
    assert set(FEEDBACK_PARTS) == set(choices.metadata["choices"])


# ------------------------------------------------------------------ B4a
def test_B4a_unused_route_key_is_gone_and_efficiency_is_documented():
    """route.waypoint_interval_s was read by nothing (the truth is sampled exactly on the
    geodesic), so it is not a key any more, not even in the shipped scenarios; the kept
    gradiometer.efficiency says that it cancels in the normalised signals."""
    assert "waypoint_interval_s" not in {f.name for f in dataclasses.fields(config.Route)}
    eff = next(f for f in dataclasses.fields(config.Gradiometer) if f.name == "efficiency")
    assert "cancels" in eff.metadata["doc"] and "provenance" in eff.metadata["doc"]
    for p in sorted(config.SCENARIO_DIR.glob("*.toml")):
        assert "waypoint_interval_s" not in p.read_text(encoding="utf-8"), p
        config.load(p)
    with pytest.raises(config.ScenarioError, match="waypoint_interval_s"):
        config.load("liverpool_toulouse", {"route.waypoint_interval_s": 1.0})


def test_B4a_old_files_with_the_retired_key_still_load(tmp_path):
    """Logs' scenario_toml and run.json written before the removal hold waypoint_interval_s:
    the key is dropped with a warning naming it, not rejected (else every old log and run
    directory would become unreadable), and the scenario is otherwise the same."""
    new = config.load("liverpool_toulouse")
    d = new.to_dict()
    d["route"]["waypoint_interval_s"] = 1.0
    with pytest.warns(config.RetiredKeyWarning, match=r"\[route\].*waypoint_interval_s"):
        s = config.from_dict(d, "run.json")
    assert s.to_dict() == new.to_dict()
    p = tmp_path / "old.toml"
    p.write_text(config.to_toml(new).replace("[route]\n", "[route]\nwaypoint_interval_s = 1.0\n"))
    with pytest.warns(config.RetiredKeyWarning, match="waypoint_interval_s"):
        assert config.load(p).to_dict() == new.to_dict()


# ------------------------------------------------------------------ B4b
def test_B4b_no_dead_code():
    """Every top-level function, class, UPPER_CASE constant and method of gravfg is referenced
    (loaded by name or attribute) somewhere in gravfg/, tests/ or bench/: code nobody calls is
    code nobody checks. (Matched by name, so a collision such as Problem.cost against
    BatchResult.cost escapes it; module dunders like __getattr__ are exempt.)"""
    import gravfg

    repo = Path(gravfg.__file__).resolve().parent.parent
    used: set[str] = set()
    defs: list[tuple[str, str]] = []
    for root in ("gravfg", "tests", "bench"):
        for p in sorted((repo / root).rglob("*.py")):
            tree = ast.parse(p.read_text(encoding="utf-8"))
            for node in ast.walk(tree):
                if isinstance(node, ast.Name) and not isinstance(node.ctx, ast.Store):
                    used.add(node.id)
                elif isinstance(node, ast.Attribute):
                    used.add(node.attr)
            if root != "gravfg":
                continue
            where = p.relative_to(repo)
            for node in tree.body:
                if isinstance(node, ast.FunctionDef | ast.ClassDef):
                    if not (node.name.startswith("__") and node.name.endswith("__")):
                        defs.append((f"{where}:{node.lineno}", node.name))
                    if isinstance(node, ast.ClassDef):
                        defs += [
                            (f"{where}:{m.lineno}", f"{node.name}.{m.name}")
                            for m in node.body
                            if isinstance(m, ast.FunctionDef) and not m.name.startswith("__")
                        ]
                elif isinstance(node, ast.Assign | ast.AnnAssign):
                    targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                    for t in targets:
                        if isinstance(t, ast.Name) and t.id.lstrip("_").isupper():
                            defs.append((f"{where}:{node.lineno}", t.id))
    dead = [f"{where} {name}" for where, name in defs if name.split(".")[-1] not in used]
    assert dead == [], dead
    # the ones the review found, which the name match alone would not all catch
    from gravfg.estimators.smoother import graph, imu_model

    assert not hasattr(graph.Problem, "cost") and not hasattr(graph.Problem, "linear_terms")
    assert not hasattr(imu_model, "poses_to_arrays") and not hasattr(imu_model, "ned_rotation")


# ------------------------------------------------------------------ B4c
def test_B4c_flight_files_without_checksum_or_run_key_are_bad(tmp_path):
    """No compatibility shim: a flight file lacking its checksum or its run key cannot be shown
    to hold this run's intact results, so check_flight reports it as bad (it used to accept a
    file without checksum as good, and a file without run key as this run's)."""
    from gravfg.runs.store import check_flight, write_flight

    ds = xr.Dataset(
        {"ins_radial_error_m": ("time", np.zeros(3))},
        coords={"time": ("time", np.arange(3.0))},
        attrs={"flight": 0, "ins_wall_s": 1.0, "run_key": "k"},
    )
    p = tmp_path / "flight_0000.nc"
    cs = write_flight(ds, {"flight": 1.0}, p)
    assert check_flight(p, 0, ["ins"], "k") == (cs, None)
    with xr.open_dataset(p) as d:
        good = d.load()
    for attr in ("checksum", "run_key"):
        old = good.copy()
        old.attrs = {k: v for k, v in good.attrs.items() if k != attr}
        q = tmp_path / f"no_{attr}.nc"
        old.to_netcdf(q)
        checksum, problem = check_flight(q, 0, ["ins"], "k")
        assert checksum is None and attr in problem, (attr, problem)


def test_B4c_a_run_recomputes_and_reports_a_flight_without_checksum(tmp_path):
    """A resumed run treats a flight file whose checksum attribute was removed as a bad file:
    reported, recomputed (it gets its checksum back), results identical; flights.nc then
    carries the flights' digest, so the summary/report stamp is never skipped."""
    from gravfg.runs import montecarlo, store

    s = config.load("liverpool_toulouse", {"route.duration_s": 30.0})
    out = tmp_path / "run"
    with montecarlo.run(s, 2, ["ins"], out, workers=1, progress=False) as res:
        ref = res["ins_radial_error_m"].values.copy()
    f0 = out / "flights" / "flight_0000.nc"
    with xr.open_dataset(f0, decode_times=False) as d:
        old = d.load()
    old.attrs.pop("checksum")
    old.to_netcdf(f0)
    lines: list[str] = []
    with montecarlo.run(s, 2, ["ins"], out, workers=1, progress=False, log=lines.append) as res:
        np.testing.assert_array_equal(res["ins_radial_error_m"].values, ref)
        assert store.outputs_key(res, s, ["ins"])
    assert any("flight 0" in m and "no checksum" in m and "recomputing" in m for m in lines)
    with xr.open_dataset(f0, decode_times=False) as d:
        assert "checksum" in d.attrs
