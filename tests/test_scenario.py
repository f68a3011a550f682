"""Scenario loading: every bad input is a ScenarioError naming file, key, value, expectation."""

import tomllib

import pytest

from gravfg import cli, config
from gravfg.config import ScenarioError


def _paper_dict():
    return tomllib.loads(config.resolve_path("liverpool_toulouse").read_text())


def _write(tmp_path, data):
    s = config.from_dict(data)
    p = tmp_path / "s.toml"
    p.write_text(config.to_toml(s))
    return p


def test_paper_values(paper):
    r = paper.route
    assert (r.start_lat_deg, r.start_lon_deg) == (53.407579, -2.967853)
    assert (r.end_lat_deg, r.end_lon_deg) == (43.604652, 1.444209)
    assert (r.height_m, r.speed_mps, paper.ins.rate_hz) == (3000.0, 100.0, 100.0)
    assert paper.ins.accel_bias == pytest.approx(30 * 9.80665e-6)
    assert paper.ins.gyro_bias == pytest.approx(0.05e-6)
    assert paper.pf.particles == 500 and paper.pf.gain == 0.05
    assert paper.gradiometer.pulse_separation_s == 0.16
    with pytest.raises(AttributeError):
        paper.route.height_m = 1.0  # frozen


def test_roundtrip(paper, tmp_path):
    p = tmp_path / "x.toml"
    p.write_text(config.to_toml(paper))
    again = config.load(p)
    assert again.to_dict() == paper.to_dict()


@pytest.mark.parametrize(
    ("mutate", "words"),
    [
        (lambda d: d["route"].update(bogus=1), ["[route]", "unknown", "bogus"]),
        (lambda d: d.update(extra_section={}), ["unknown top-level", "extra_section"]),
        (lambda d: d["route"].pop("height_m"), ["[route]", "missing", "height_m"]),
        (lambda d: d.pop("route"), ["missing required section [route]"]),
        (lambda d: d["route"].update(speed_mps="fast"), ["speed_mps", "'fast'", "number"]),
        (lambda d: d["route"].update(speed_mps=0.0), ["speed_mps", "0.0", "[1.0, 1000.0]"]),
        (lambda d: d["route"].update(speed_mps=-100.0), ["speed_mps", "-100.0"]),
        (
            lambda d: d["route"].update(start_lat_deg=95.0),
            ["start_lat_deg", "95.0", "[-89.0, 89.0]"],
        ),
        (
            lambda d: d["altimeter"].update(loop_time_constant_s=0),
            ["loop_time_constant_s", "> 0"],
        ),
        (lambda d: d["route"].update(duration_s=-5.0), ["duration_s", ">= 0"]),
        (lambda d: d["ins"].update(accel_noise_ug_rthz=-1.0), ["accel_noise_ug_rthz", ">= 0"]),
        (lambda d: d["ins"].update(gyro_bias_urad_s=True), ["gyro_bias_urad_s", "number", "bool"]),
        (lambda d: d["pf"].update(particles=10.5), ["particles", "integer"]),
        (lambda d: d["pf"].update(resampling="magic"), ["resampling", "'magic'", "systematic"]),
        (
            lambda d: d["gradiometer"].update(failure_probability=1.5),
            ["failure_probability", "[0, 1)"],
        ),
        (lambda d: d["route"].update(end_lat_deg=53.407579, end_lon_deg=-2.967853), ["identical"]),
        (lambda d: d.update(seed=-1), ["seed", "-1", "integer >= 0"]),
        (lambda d: d.update(route=5), ["[route]", "table"]),
        (lambda d: d["montecarlo"].update(estimators=["ins", "kalman"]), ["kalman", "estimators"]),
        (lambda d: d["gradiometer"].update(rate_hz=0.3), ["rate_hz", "whole number of seconds"]),
    ],
)
def test_bad_values_name_file_key_value(tmp_path, mutate, words):
    d = _paper_dict()
    mutate(d)
    p = tmp_path / "bad.toml"
    import json

    # write via a tiny TOML emitter that tolerates invalid values
    lines = []
    for k, v in d.items():
        if not isinstance(v, dict):
            lines.append(f"{k} = {json.dumps(v)}")
    for k, v in d.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            lines += [f"{kk} = {json.dumps(vv)}" for kk, vv in v.items()]
    p.write_text("\n".join(lines).replace("true", "true"))
    with pytest.raises(ScenarioError) as exc:
        config.load(p)
    msg = str(exc.value)
    assert str(p) in msg
    for w in words:
        assert w in msg, msg


def test_not_toml(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("[route\nx = 1")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        config.load(p)


def test_missing_file():
    with pytest.raises(ScenarioError, match="no such scenario"):
        config.load("/nonexistent/x.toml")


def test_overrides_are_validated(paper):
    s = paper.with_overrides({"pf.particles": 100, "gradiometer.phase_noise_rad": 0.005})
    assert s.pf.particles == 100 and s.gradiometer.phase_noise_rad == 0.005
    with pytest.raises(ScenarioError, match="particles"):
        paper.with_overrides({"pf.particles": 0})
    with pytest.raises(ScenarioError, match=r"unknown section \[nope\]"):
        paper.with_overrides({"nope.x": 1})
    with pytest.raises(ScenarioError, match="unknown key 'partcles'"):
        paper.with_overrides({"pf.partcles": 1})


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("pf.particles=100", ("pf.particles", 100)),
        ("gradiometer.phase_noise_rad=1e-3", ("gradiometer.phase_noise_rad", 1e-3)),
        ("pf.resampling=residual", ("pf.resampling", "residual")),
        ('pf.resampling="stratified"', ("pf.resampling", "stratified")),
        ("montecarlo.estimators=['ins','pf']", ("montecarlo.estimators", ["ins", "pf"])),
        ("seed=7", ("seed", 7)),
    ],
)
def test_parse_override(text, expected):
    assert config.parse_override(text) == expected


@pytest.mark.parametrize("text", ["pf.particles", "=3", "a.b.c=1", "pf.particles=", "pf.x=1 2 3"])
def test_parse_override_rejects(text):
    with pytest.raises(ScenarioError):
        config.parse_override(text)


def test_cli_validate(capsys, tmp_path):
    assert cli.main(["validate", "liverpool_toulouse"]) == 0
    bad = tmp_path / "b.toml"
    bad.write_text('name = "x"\nseed = 1\n[route]\nstart_lat_deg = 1.0\n')
    assert cli.main(["validate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "missing required key" in err and str(bad) in err
    assert cli.main(["validate", "liverpool_toulouse", "--set", "route.speed_mps=-1"]) == 2


@pytest.mark.parametrize(
    "over, key",
    [
        ({"smoother.online_keyframe_interval_s": 2.5}, "online_keyframe_interval_s"),
        (
            {"smoother.keyframe_interval_s": 1.0, "smoother.online_keyframe_interval_s": 7.0},
            "prior_interval_s",
        ),
    ],
)
def test_online_keyframes_must_fit_the_keyframes_and_the_priors(over, key):
    """Online keyframes: a whole number of keyframes, a whole number of them per prior."""
    from gravfg.config import ScenarioError

    with pytest.raises(ScenarioError, match=f"key '{key}'"):
        config.load("liverpool_toulouse", over)


def test_altimeter_loop_faster_than_its_readings_is_refused():
    """A damping loop whose time constant is below the altimeter's interval over-corrects
    (k_h = 2 T / tau > 2) and diverges; 1e-320 s divided by zero (found by tests/test_fuzz)."""
    with pytest.raises(ScenarioError, match="key 'loop_time_constant_s' = 1e-320"):
        config.load("liverpool_toulouse", {"altimeter.loop_time_constant_s": 1e-320})
    config.load("liverpool_toulouse", {"altimeter.loop_time_constant_s": 1.0})  # deadbeat: ok


def _refusal(capsys, setting: str) -> str:
    assert cli.main(["validate", "liverpool_toulouse", "--set", setting]) == 2
    err = capsys.readouterr().err
    assert err.startswith("gravfg: error: ") and "Traceback" not in err, err
    return err


@pytest.mark.parametrize(
    "key, sections",
    [
        ("shot_noise", ("mpf", "smoother")),
        ("altimeter_error", ("mpf", "smoother")),
        ("gravity_disturbance", ("mpf", "smoother")),
        ("platform", ("pf", "mpf", "smoother")),
    ],
)
def test_an_estimator_model_key_is_explained_alike_in_every_section(capsys, key, sections):
    """A model key the estimators share offers the same values in the same order, explained
    in the same words, whichever section a bad value is given in."""
    told = set()
    for sec in sections:
        err = _refusal(capsys, f"{sec}.{key}=bogus")
        assert f"[{sec}]: key '{key}' = 'bogus': expected one of [" in err, err
        told.add(err.split("expected one of ", 1)[1])
    assert len(told) == 1, told


def test_the_map_error_models_are_explained_alike_where_offered(capsys):
    """``map_error``: each section offers its own models ([mpf] two, [pf] three, [smoother]
    four), each named with the same meaning in every section that offers it."""
    meanings: dict[str, set[str]] = {}
    for sec, offered in (
        ("pf", config.MAP_ERROR_MODELS),
        ("mpf", config.MPF_MAP_ERROR_MODELS),
        ("smoother", (*config.MAP_ERROR_MODELS, "markov2")),
    ):
        err = _refusal(capsys, f"{sec}.map_error=bogus")
        assert f"expected one of {list(offered)} (" in err, err
        explained = err.rstrip("\n").removesuffix(")").split(f"{list(offered)} (", 1)[1]
        said = explained.split(": ", 1)[1].replace(", or ", ", ").split(", ")
        assert [s.split(" ", 1)[0] for s in said] == list(offered), said
        for value, text in zip(offered, said, strict=True):
            meanings.setdefault(value, set()).add(text)
    assert all(len(m) == 1 for m in meanings.values()), meanings
