"""`gravfg validate` promises what `gravfg run` does.

Each refusal is checked up front (gravfg.runs.preflight, gravfg.config's cross-checks): exit
code 2, a message naming the key and what would work, no traceback, and (for run and sweep)
nothing computed or written. Each of these scenarios was accepted by ``validate`` before and
then died in a traceback (or, for the pole, flew a 6,270 km error with exit 0).
"""

import contextlib
import io
import math

import pytest
from pyproj import Geod

from gravfg import cli, config
from gravfg.config import ScenarioError
from gravfg.runs import preflight

SHORT = ["--set", "route.duration_s=30"]
MAP_ESTIMATORS = ["--set", 'montecarlo.estimators=["ins","pf"]']


def _cli(*argv: str) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(list(argv))
    return code, err.getvalue()


def _refused(argv: list[str], *needles: str) -> str:
    code, err = _cli(*argv)
    assert code == 2, err
    assert err.startswith("gravfg: error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, err
    return err


def _validate(*sets: str) -> list[str]:
    # a key in ``sets`` replaces the default's (a key given twice with two values is refused)
    given = {s.split("=", 1)[0] for s in sets}
    defaults = [d for d in (SHORT[1], MAP_ESTIMATORS[1]) if d.split("=", 1)[0] not in given]
    argv = ["validate", "liverpool_toulouse"]
    for s in (*defaults, *sets):
        argv += ["--set", s]
    return argv


def _set(**kv) -> list[str]:
    out = []
    for k, v in kv.items():
        out += [f"route.{k}={v}"]
    return out


def test_height_outside_the_maps_band_is_refused_naming_the_band():
    """route.height_m = 0 (in the schema's -400..20000 m) is outside the embedded grid's
    2700..3300 m band: the PF's first map lookup raised OutsideCoverageError; now validate says
    which heights the map serves."""
    _refused(_validate("route.height_m=0"), "[route] key 'height_m' = 0.0", "2700..3300 m")
    assert _cli(*_validate("route.height_m=3250"))[0] == 0


def test_missing_layer_file_is_refused_naming_the_key():
    """A layer file that does not exist: a MapError traceback at the first flight before."""
    _refused(_validate('map.layers=["no_such_layer_xyz"]'), "[map] key 'layers'", "no such")


def test_missing_world_grid_is_refused_naming_the_key():
    """[map_error] truth_database must exist too (the simulator's world)."""
    _refused(
        _validate("map_error.kind=truth_database", "map_error.truth_database=/nope/world.nc"),
        "[map_error] key 'truth_database'",
    )


def test_route_outside_the_map_is_refused():
    """A route that leaves the map's coverage (the embedded grid ends at 8.48 E)."""
    argv = _validate(*_set(end_lon_deg=40.0), "route.duration_s=0")
    _refused(argv, "[map] keys 'database'/'layers'", "does not cover the route", "lon -5.48..8.48")


def test_flying_only_the_covered_part_is_accepted():
    """The same route flown only while it is over the map is accepted (duration_s)."""
    assert _cli(*_validate(*_set(end_lon_deg=40.0), "route.duration_s=600"))[0] == 0


ANTIMERIDIAN = _set(start_lat_deg=50.0, start_lon_deg=179.99, end_lat_deg=50.0, end_lon_deg=-179.5)


def test_antimeridian_with_a_map_estimator_is_refused():
    """A route across lon +-180 with the PF: no layer wraps in longitude."""
    _refused(_validate(*ANTIMERIDIAN), "crosses the antimeridian", "estimators = ['ins']")


def test_antimeridian_with_the_ins_only_is_accepted_and_runs(tmp_path):
    """The unaided INS needs no map: the same route validates and runs to the end."""
    sets = ["--set", 'montecarlo.estimators=["ins"]', *SHORT]
    for s in ANTIMERIDIAN:
        sets += ["--set", s]
    assert _cli("validate", "liverpool_toulouse", *sets)[0] == 0
    code, err = _cli(
        "run", "liverpool_toulouse", *sets, "--flights", "1", "--workers", "1", "--quiet",
        "--out", str(tmp_path / "r"),
    )  # fmt: skip
    assert code == 0, err


def test_empty_estimator_list_is_refused():
    """montecarlo.estimators = []: a run with nothing to run crashed in the summary."""
    _refused(
        ["validate", "liverpool_toulouse", "--set", "montecarlo.estimators=[]"],
        "[montecarlo] key 'estimators' = []",
        "at least one",
    )
    with pytest.raises(ScenarioError, match="'estimators'"):
        preflight.preflight(config.load("liverpool_toulouse"), [])


@pytest.mark.parametrize("n", [1, 9])
def test_too_few_particles_are_refused(n):
    """pf.particles = 1 ran the whole flight, then numpy's LinAlgError (singular covariance)."""
    _refused(_validate(f"pf.particles={n}"), f"[pf] key 'particles' = {n}", ">= 10")


def test_fewest_particles_allowed_run_to_the_end(tmp_path):
    """pf.particles = PF_MIN_PARTICLES is accepted and runs to the end."""
    n = config.PF_MIN_PARTICLES
    code, err = _cli(
        "run", "liverpool_toulouse", *SHORT, "--set", f"pf.particles={n}", "--estimators", "pf",
        "--flights", "1", "--workers", "1", "--quiet", "--out", str(tmp_path / "r"),
    )  # fmt: skip
    assert code == 0, err


def test_memory_beyond_the_machine_is_refused_before_allocating(tmp_path):
    """pf.particles = 1e10 allocated (and failed on) 596 GiB after loading everything; now the
    estimate is refused with the limit and the largest particle count that would fit, and
    nothing is written."""
    out = tmp_path / "r"
    err = _refused(
        ["run", "liverpool_toulouse", *SHORT, "--set", "pf.particles=10000000000",
         "--estimators", "pf", "--flights", "1", "--quiet", "--out", str(out)],
        "[pf] key 'particles'", "GiB", "of this machine's", "expected pf.particles <=",
    )  # fmt: skip
    assert not out.exists()
    fit = int(err.split("expected pf.particles <= ")[1].split()[0].replace(",", ""))
    s = config.load("liverpool_toulouse", {"route.duration_s": 30, "pf.particles": fit})
    preflight.preflight(s, ["pf"])  # the advertised count passes


def test_adaptive_pf_memory_counts_its_ceiling():
    """Under ``pf.adaptive`` the PF may hold ``particles_max`` (a cold start's 20,000), not
    ``particles`` (its floor): the estimate grows with the ceiling by the PF's per-particle
    bytes, and a ceiling beyond the machine is refused naming ``particles_max``, with a count
    that then passes."""
    s = config.load(
        "liverpool_toulouse",
        {"route.duration_s": 30, "pf.adaptive": True, "pf.particles_max": 20000},
    )
    lo = preflight.estimate_memory(s.with_overrides({"pf.particles_max": 500}), ["pf"], 30.0)
    hi = preflight.estimate_memory(s, ["pf"], 30.0)
    assert hi - lo == pytest.approx(preflight.PER_PARTICLE * 19500)
    big = s.with_overrides({"pf.particles_max": 10_000_000_000})
    with pytest.raises(config.ScenarioError, match="key 'particles_max'") as exc:
        preflight.preflight(big, ["pf"])
    msg = str(exc.value)
    assert "pf.particles = " not in msg
    fit = int(msg.split("expected pf.particles_max <= ")[1].split()[0].replace(",", ""))
    preflight.preflight(s.with_overrides({"pf.particles_max": fit}), ["pf"])


def test_run_and_sweep_refuse_before_any_flight(tmp_path):
    """run and sweep call the same checks before anything is computed or written; a sweep
    checks every point."""
    out = tmp_path / "run"
    _refused(
        ["run", "liverpool_toulouse", *SHORT, "--set", "route.height_m=0", "--estimators",
         "pf", "--flights", "1", "--quiet", "--out", str(out)],
        "'height_m'",
    )  # fmt: skip
    assert not out.exists()
    out = tmp_path / "sweep"
    _refused(
        ["sweep", "liverpool_toulouse", "--set", "route.height_m=3000,0", "--fix",
         "route.duration_s=30", "--estimators", "pf", "--flights", "1", "--quiet",
         "--out", str(out)],
        "'height_m' = 0.0",
    )  # fmt: skip
    assert not out.exists()


def test_validate_still_accepts_the_paper_scenario():
    """Every estimator of the paper's scenario over the whole route: accepted."""
    code, err = _cli(
        "validate", "liverpool_toulouse", "--set",
        'montecarlo.estimators=["ins","ellipse_fit","pf","isam2","batch"]',
    )  # fmt: skip
    assert code == 0, err


# ------------------------------------------------------------------ route geometry (item 2)

POLE = _set(start_lat_deg=80.0, start_lon_deg=0.0, end_lat_deg=80.0, end_lon_deg=180.0)


def test_route_over_the_pole_is_refused():
    """(80 N, 0) to (80 N, 180 E): the geodesic crosses the pole after 1117 km, where the run
    went from 18.8 m error at 1115 s to 23.8 km at 1120 s and then 6,270 km, with exit 0."""
    argv = ["validate", "liverpool_toulouse", "--set", 'montecarlo.estimators=["ins"]']
    for s in POLE:
        argv += ["--set", s]
    _refused(argv, "[route]", "reaches latitude 90.0000 deg", "<= 89.0 deg", "singular")


def test_the_flown_part_decides():
    """Only the part flown counts: the same route stopped 100 km before 89 deg is accepted."""
    argv = ["validate", "liverpool_toulouse", "--set", 'montecarlo.estimators=["ins"]']
    for s in POLE:
        argv += ["--set", s]
    assert _cli(*argv, "--set", "route.duration_s=8000")[0] == 0


def _vertex_route(lat_max: float, off_m: float = 150e3) -> dict:
    """A geodesic whose northernmost point (its vertex, heading east) is at ``lat_max``."""
    g = Geod(ellps="WGS84")
    lo0, la0, _ = g.fwd(0.0, lat_max, 270.0, off_m)
    lo1, la1, _ = g.fwd(0.0, lat_max, 90.0, off_m)
    return {
        "route.start_lat_deg": la0,
        "route.start_lon_deg": lo0,
        "route.end_lat_deg": la1,
        "route.end_lon_deg": lo1,
        "route.duration_s": 2 * off_m / 100.0,
    }


def test_pole_limit_just_below_is_accepted_and_just_above_refused(tmp_path):
    """The limit, MAX_ROUTE_LATITUDE_DEG = 89 deg (the end points' own limit), 111 km from the
    pole. Measured (3000 s flights at 100 m/s, 2 flights, Table 1 IMU errors, the route's vertex
    at 1500 s; unaided INS max radial error): vertex at 60 deg 1952 m, 85: 1868, 89: 1855,
    89.5: 1856, 89.9: 1856, 89.99: 1854 (1.1 km from the pole), then 89.999 (111 m): 1631 and
    89.9999 (11 m): 6153; error-free IMU: 1e-5 m at 89 deg, 1 mm at 89.99 deg. The NED
    equations stay accurate until the pole is within the estimate's own position error; 89 deg
    keeps it 111 km away, 19 x the 5.7 km p95 INS error of the full 3-h flight (README)."""
    ok = config.load("liverpool_toulouse", _vertex_route(88.99))
    flown, lat, _ = config.route_max_latitude_deg(ok.route)
    assert 88.98 < lat <= 89.0 and flown == pytest.approx(300e3)
    with pytest.raises(ScenarioError, match=r"reaches latitude 89\.01"):
        config.load("liverpool_toulouse", _vertex_route(89.01))
    # the accepted route flies to the end (a short part of it: the run covers the code path)
    sets = [f"{k}={v}" for k, v in _vertex_route(88.99, 15e3).items()]
    argv = ["run", "liverpool_toulouse", "--estimators", "ins", "--flights", "1", "--quiet",
            "--workers", "1", "--out", str(tmp_path / "r")]  # fmt: skip
    for s in sets:
        argv += ["--set", s]
    code, err = _cli(*argv)
    assert code == 0, err


@pytest.mark.parametrize("budget_km", [math.inf, 5000.0, 2000.0])
def test_highest_latitude_is_the_geodesics_vertex_on_the_flown_part(budget_km):
    """The check against the pole (gravfg.earth.paths.max_latitude_deg) finds Clairaut's vertex
    of the geodesic from (50, 0) to (50, 120), cos(beta_max) = cos(beta_0) sin(az_0) (beta the
    reduced latitude), half way along its 7545 km by symmetry, when that part is flown; a
    shorter flight's highest latitude is where it ends."""
    from gravfg.earth import paths

    geod = Geod(ellps="WGS84")
    az0, _, length = geod.inv(0.0, 50.0, 120.0, 50.0)
    flown, lat, at = paths.max_latitude_deg(((50.0, 0.0), (50.0, 120.0)), budget_km * 1e3)
    assert flown == min(length, budget_km * 1e3)
    b = 1.0 - 1.0 / 298.257223563
    beta0 = math.atan(b * math.tan(math.radians(50.0)))
    beta_max = math.acos(math.cos(beta0) * math.sin(math.radians(az0)))
    vertex = math.degrees(math.atan(math.tan(beta_max) / b))
    if flown > length / 2:
        assert lat == pytest.approx(vertex, abs=1e-9)
        assert at == pytest.approx(length / 2, abs=5.0)  # the 5 m sampling
    else:
        _, lat_end, _ = geod.fwd(0.0, 50.0, az0, flown)
        assert lat == pytest.approx(lat_end, abs=1e-9) and at == pytest.approx(flown)
    # the scenario's own route gives the same numbers (the limit's check uses them)
    over = {"route.start_lat_deg": 50.0, "route.start_lon_deg": 0.0, "route.end_lat_deg": 50.0,
            "route.end_lon_deg": 120.0, "route.duration_s": 0.0 if math.isinf(budget_km)
            else budget_km * 10.0}  # fmt: skip
    route = config.load("liverpool_toulouse", over).route
    assert config.route_max_latitude_deg(route) == (flown, lat, at)


def test_too_short_a_route_is_refused():
    """End points 1e-7 deg apart (1 cm; the identical-point check let it through): a flight of
    floor(0.01 m / 100 m/s) = 0 s, which ``run`` ended in an IndexError traceback (the truth had
    one epoch). Two seconds run to the end for every estimator."""
    _refused(
        ["validate", "liverpool_toulouse", "--set", "route.end_lat_deg=53.4075791",
         "--set", "route.end_lon_deg=-2.967853"],
        "[route] the flown route is", "at least 2 s",
    )  # fmt: skip


def test_felt_gravity_needs_the_vector_along_the_route():
    """[world] imu_gravity = "full" reads the map's gravity disturbance vector even for an
    INS-only run: a route leaving the map is refused up front (before, the truth generation
    failed after the first flight started), naming the key."""
    argv = _validate(*_set(end_lon_deg=40.0), "route.duration_s=0", "world.imu_gravity=full",
                     'montecarlo.estimators=["ins"]')  # fmt: skip
    _refused(
        argv, "[world] key 'imu_gravity'", "disturbance vector", "world.imu_gravity = 'normal'"
    )
    ok = _validate("world.imu_gravity=full", 'montecarlo.estimators=["ins"]')
    assert _cli(*ok)[0] == 0


@pytest.mark.parametrize("name", sorted(p.stem for p in config.SCENARIO_DIR.glob("*.toml")))
def test_every_shipped_scenario_validates_from_a_clone(name):
    """Every shipped scenario, the realistic one included (its felt gravity needs the embedded
    grid's disturbance vector), passes validate with its own estimators on a fresh clone.

    One that reads a land layer with every estimator (``manoeuvres``: the PF, and the IMU feels
    the map's gravity) passes once the layer is built: on a clone without it, validate refuses
    with the command that builds it, and the scenario passes without the layer (the embedded
    grid serves the whole route)."""
    code, err = _cli("validate", name)
    if code != 0 and "gravfg map terrain" in err and config.load(name).map.layers:
        assert "Build the land layer once with" in err, err
        code, err = _cli("validate", name, "--set", "map.layers=[]")
    assert code == 0, err
