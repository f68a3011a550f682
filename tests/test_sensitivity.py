"""gravfg sensitivity: the rows, the fraction outside the 99 % ellipse, the command end to end."""

import json

import numpy as np
import pytest
from scipy import stats

from gravfg import cli, config
from gravfg.analysis import metrics
from gravfg.config import ScenarioError
from gravfg.runs import sensitivity

FAST = {"route.duration_s": 60, "pf.particles": 20}


def _write(tmp_path, name, overrides):
    """A scenario file: the paper's, short and cheap, with ``overrides``."""
    s = config.load("liverpool_toulouse").with_overrides({"name": name, **FAST, **overrides})
    p = tmp_path / f"{name}.toml"
    p.write_text(config.to_toml(s))
    return p


REALISTIC = {
    "altimeter.noise_m": 3.0,
    "altimeter.bias_m": 2.0,
    "map_error.kind": "random_field",
    "map_error.amplitude_E": 2.0,
}


@pytest.fixture
def pair(tmp_path):
    return _write(tmp_path, "base", {}), _write(tmp_path, "real", REALISTIC)


def test_rows_isolate_each_source(pair):
    base, real = (config.load(p) for p in pair)
    rows = {r.name: r for r in sensitivity.build_rows(base, real)}
    assert list(rows) == ["paper", *sensitivity.SOURCES, "all"]
    assert rows["paper"].overrides == {} and rows["paper"].same_as is None
    for name in ("alignment", "imu_gravity", "attitude"):  # keys equal in both: not run
        assert rows[name].same_as == "paper"
    assert rows["altimeter"].overrides == {"altimeter.noise_m": 3.0, "altimeter.bias_m": 2.0}
    assert rows["map"].overrides == {"map_error.kind": "random_field", "map_error.amplitude_E": 2.0}
    assert rows["all"].overrides == REALISTIC and rows["all"].same_as is None
    for r in rows.values():  # each row differs from the baseline exactly in its keys
        s = sensitivity.row_scenario(base, r)
        assert set(sensitivity.scenario_diff(base, s)) == set(r.overrides)
    # the "all" row is the realistic scenario
    assert sensitivity.scenario_diff(sensitivity.row_scenario(base, rows["all"]), real) == {}


def test_one_source_makes_all_the_same_row(tmp_path):
    base = config.load(_write(tmp_path, "b", {}))
    real = config.load(_write(tmp_path, "r", {"altimeter.noise_m": 2.0}))
    rows = {r.name: r for r in sensitivity.build_rows(base, real)}
    assert rows["altimeter"].same_as is None
    assert rows["all"].same_as == "altimeter"
    assert rows["map"].same_as == "paper"


def test_a_whole_section_source_and_a_key_source(tmp_path):
    base = config.load(_write(tmp_path, "b", {}))
    real = config.load(_write(tmp_path, "r", {"world.attitude": "coordinated"}))
    rows = {r.name: r for r in sensitivity.build_rows(base, real)}
    assert rows["attitude"].overrides == {"world.attitude": "coordinated"}
    assert rows["imu_gravity"].same_as == "paper"


def test_an_unclassified_difference_is_refused(tmp_path):
    base = config.load(_write(tmp_path, "b", {}))
    real = config.load(_write(tmp_path, "r", {"altimeter.noise_m": 2.0, "pf.particles": 30}))
    with pytest.raises(ScenarioError, match=r"pf\.particles: 20 -> 30"):
        sensitivity.build_rows(base, real)
    seed = config.load(_write(tmp_path, "s", {"seed": 7}))
    with pytest.raises(ScenarioError, match="seed"):
        sensitivity.build_rows(base, seed)


def test_fraction_outside_against_chi2():
    q = stats.chi2.ppf(0.99, 2)
    assert q == pytest.approx(9.21, abs=5e-3)
    v = np.array([[q - 1e-9, q + 1e-9], [np.nan, 0.0]])
    assert metrics.fraction_outside(v) == pytest.approx(1 / 3)
    assert np.isnan(metrics.fraction_outside(np.full(3, np.nan)))
    for level, dof in ((0.9, 3), (0.5, 1)):
        x = np.linspace(0, 20, 2001)
        assert metrics.fraction_outside(x, level, dof) == pytest.approx(
            np.mean(x > stats.chi2.ppf(level, dof))
        )
    with pytest.raises(ValueError):
        metrics.fraction_outside(x, 1.0)
    # a consistent Gaussian estimator: 1 % of its epochs outside its own 99 % ellipse
    rng = np.random.default_rng(3)
    n = 200_000
    a = rng.normal(size=(2, 2))
    cov = a @ a.T + 0.5 * np.eye(2)
    err = rng.multivariate_normal(np.zeros(2), cov, size=n)
    f = metrics.fraction_outside(metrics.nees(err, np.broadcast_to(cov, (n, 2, 2))))
    assert abs(f - 0.01) < 5 * np.sqrt(0.01 * 0.99 / n)
    # an overconfident one (covariance a quarter of the truth) is outside far more often
    g = metrics.fraction_outside(metrics.nees(err, np.broadcast_to(cov / 4, (n, 2, 2))))
    assert g == pytest.approx(stats.chi2.sf(q / 4, 2), abs=0.01)


def _argv(pair, out, *extra):
    base, real = pair
    return [
        "sensitivity",
        str(real),
        "--baseline",
        str(base),
        "--flights",
        "2",
        "--estimators",
        "ins,pf",
        "--workers",
        "1",
        "--quiet",
        "--out",
        str(out),
        *extra,
    ]


def test_end_to_end_resume_and_report(pair, tmp_path, capsys):
    out = tmp_path / "sens"
    argv = _argv(pair, out, "--set", "gradiometer.phase_noise_rad=0.001")
    assert cli.main(argv) == 0
    err = capsys.readouterr().err
    s = json.loads((out / "sensitivity.json").read_text())
    assert [r["row"] for r in s["rows"]] == ["paper", *sensitivity.SOURCES, "all"]
    assert s["flights"] == {"ins": 2, "pf": 2}
    assert s["overrides"] == {"gradiometer.phase_noise_rad": 0.001}
    ran = {r["row"]: r for r in s["rows"] if r["same_as"] is None}
    assert list(ran) == ["paper", "altimeter", "map", "all"]
    for r in ran.values():
        assert set(r["cells"]) == {"ins", "pf"}
        ins, pf = r["cells"]["ins"], r["cells"]["pf"]
        assert ins["flights"] == pf["flights"] == 2
        assert ins["rms_m"] > 0 and ins["nees_mean"] is None and ins["fraction_outside"] is None
        assert pf["rms_m"] > 0 and pf["nees_mean"] > 0 and 0 <= pf["fraction_outside"] <= 1
    # the INS does not see the map error; the PF does
    assert ran["map"]["cells"]["ins"] == ran["paper"]["cells"]["ins"]
    assert ran["map"]["cells"]["pf"] != ran["paper"]["cells"]["pf"]
    # every row's directory is an ordinary run of the row's scenario
    meta = json.loads((out / "rows" / "altimeter" / "pf" / "run.json").read_text())
    assert meta["scenario"]["altimeter"]["noise_m"] == 3.0
    assert meta["scenario"]["gradiometer"]["phase_noise_rad"] == 0.001
    assert meta["scenario"]["map_error"]["kind"] == "none"
    rep = (out / "report.md").read_text()
    assert "gravfg sensitivity " in rep and "--set gradiometer.phase_noise_rad=0.001" in rep
    assert "| row | ins (2 flights) | pf (2 flights) |" in rep
    assert "| alignment | same as paper | same as paper |" in rep
    assert " / n/a / n/a" in rep and " %" in rep
    assert "| row | ins (2 flights) | pf (2 flights) |" in err  # the table on stderr
    assert "![sensitivity](figures/sensitivity.png)" in rep  # the figure, drawn from the json
    assert (out / "figures" / "sensitivity.png").stat().st_size > 10_000

    flights = sorted((out / "rows").glob("*/*/flights/flight_*.nc"))
    assert len(flights) == 4 * 2 * 2
    mtimes = [f.stat().st_mtime_ns for f in flights]
    assert cli.main(argv) == 0  # resume: nothing recomputed
    assert [f.stat().st_mtime_ns for f in flights] == mtimes
    assert json.loads((out / "sensitivity.json").read_text())["rows"] == s["rows"]

    (out / "report.md").unlink()
    assert cli.main(["report", str(out)]) == 0  # rebuilt from the flight files
    assert [f.stat().st_mtime_ns for f in flights] == mtimes
    assert json.loads((out / "sensitivity.json").read_text())["rows"] == s["rows"]
    assert (out / "report.md").read_text() == rep


def _refused(capsys, argv, *words):
    code = cli.main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("gravfg: error:") and err.count("\n") == 1, err
    for w in words:
        assert w in err, (w, err)


@pytest.mark.parametrize(
    "change, words",
    [
        (["--flights", "0"], ["--flights 0", "positive"]),
        (["--flights-isam2", "3"], ["--flights-isam2 3", "isam2 is not among"]),
        (["--estimators", "ins,kalman"], ["--estimators", "kalman"]),
        (["--set", "altimeter.noise_m=-1"], ["noise_m"]),
        (["--set", "pf.nope=1"], ["nope"]),
        (["--workers", "0"], ["--workers 0"]),
    ],
)
def test_bad_input_exits_2(capsys, pair, tmp_path, change, words):
    out = tmp_path / "never"
    _refused(capsys, [*_argv(pair, out), *change], *words)
    assert not out.exists()


def test_bad_scenarios_and_dirs_exit_2(capsys, pair, tmp_path):
    out = tmp_path / "never"
    argv = _argv(pair, out)
    bad = list(argv)
    bad[1] = "no_such_scenario"
    _refused(capsys, bad, "no_such_scenario", "no such scenario")
    bad = list(argv)
    bad[3] = str(tmp_path / "nope.toml")
    _refused(capsys, bad, "nope.toml")
    bad = list(argv)
    bad[3] = str(_write(tmp_path, "other", {"pf.particles": 40}))
    _refused(capsys, bad, "pf.particles: 40 -> 20", "outside every error source")
    assert not out.exists()
    afile = tmp_path / "afile"
    afile.write_text("keep me\n")
    _refused(capsys, [*argv[:-1], str(afile)], "is a file")
    run_dir = tmp_path / "a_run"
    (run_dir / "flights").mkdir(parents=True)
    (run_dir / "run.json").write_text("{}\n")
    _refused(capsys, [*argv[:-1], str(run_dir)], "gravfg run", "another")
    assert afile.read_text() == "keep me\n"


def test_flights_isam2_zero_is_refused(capsys, pair, tmp_path):
    from gravfg.estimators import registry

    if "isam2" not in registry.available_estimators():
        pytest.skip("no gtsam")
    out = tmp_path / "never"
    argv = [*_argv(pair, out), "--estimators", "ins,isam2", "--flights-isam2", "0"]
    _refused(capsys, argv, "--flights-isam2 0", "positive")
    assert not out.exists()


def test_report_draws_isam2_both_outputs_and_partial_cells(tmp_path):
    """The rendering alone: iSAM2's two outputs, its own flights, a half-finished cell."""
    from gravfg.report.sensitivity import table_lines, write_sensitivity_report

    c = {"flights": 2, "rms_m": 12.34, "nees_mean": 1.5, "fraction_outside": 0.0125}
    summary = {
        "command": "gravfg sensitivity x",
        "realistic": "r",
        "baseline": "b",
        "sources": {"altimeter": ["altimeter"]},
        "overrides": {},
        "estimators": ["ins", "ellipse_fit", "isam2"],
        "flights": {"ins": 2, "ellipse_fit": 2, "isam2": 1},
        "level": 0.99,
        "nees_threshold": 9.21,
        "rows": [
            {
                "row": "paper",
                "overrides": {},
                "same_as": None,
                "cells": {
                    "ins": {**c, "nees_mean": None, "fraction_outside": None},
                    "isam2": {**c, "flights": 1},
                    "isam2_filtered": c,
                },
            },
            {
                "row": "altimeter",
                "overrides": {"altimeter.bias_m": 1.0},
                "same_as": "paper",
                "cells": {},
            },  # fmt: skip
            {"row": "all", "overrides": {"altimeter.bias_m": 1.0}, "same_as": None, "cells": {}},
        ],
    }
    lines = table_lines(summary)
    assert lines[0] == "| row | ins (2 flights) | isam2 (1 flight) | isam2_filtered (1 flight) |"
    assert lines[2] == (
        "| paper | 12.3 / n/a / n/a | 12.3 / 1.50 / 1.2 % | 12.3 / 1.50 / 1.2 % (2 flights) |"
    )
    assert lines[3] == "| altimeter | same as paper | same as paper | same as paper |"
    assert lines[4] == "| all | not run yet | not run yet | not run yet |"
    text = write_sensitivity_report(tmp_path, summary).read_text()
    assert "ellipse fit estimates no position" in text
    assert "`altimeter.bias_m = 1.0`" in text


@pytest.mark.parametrize("text", ["not json", "[]", '{"rows": []}'])
def test_report_refuses_a_corrupt_sensitivity_json(capsys, tmp_path, text):
    out = tmp_path / "sens"
    out.mkdir()
    (out / "sensitivity.json").write_text(text)
    _refused(
        capsys, ["report", str(out)], "sensitivity.json: corrupt", "run the gravfg sensitivity"
    )
    assert (out / "sensitivity.json").read_text() == text


# The estimators' model of the errors: a second dimension, before / after.
MODELLED = {**REALISTIC, "pf.map_error": "white", "smoother.map_error": "markov"}


def test_model_keys_are_the_second_dimension_not_rows(tmp_path):
    base = config.load(_write(tmp_path, "b", {}))
    real = config.load(_write(tmp_path, "r", MODELLED))
    rows = {r.name: r for r in sensitivity.build_rows(base, real)}  # not refused
    for r in rows.values():  # no row carries an estimator setting: each is the "before" world
        assert not any(k.startswith(("pf.", "smoother.")) for k in r.overrides)
    assert rows["all"].overrides == REALISTIC
    model = sensitivity.model_overrides(base, real)
    assert model == {"pf.map_error": "white", "smoother.map_error": "markov"}
    after = sensitivity.row_scenario(base, rows["map"], model)
    assert after.pf.map_error == "white" and after.map_error.kind == "random_field"
    assert sensitivity.row_scenario(base, rows["map"]).pf.map_error == "ignore"
    assert sensitivity.parse_models(None, True) == ["before", "after"]
    assert sensitivity.parse_models(None, False) == ["before"]
    assert sensitivity.parse_models("after,before", True) == ["before", "after"]
    assert sensitivity.parse_models("after", True) == ["after"]
    for text, differ, words in (
        ("after", False, "agree"),
        ("before,later", True, "'later'"),
        ("before,before", True, "twice"),
    ):
        with pytest.raises(ScenarioError, match=words):
            sensitivity.parse_models(text, differ)
    # a difference outside the sources and the model keys is still refused, by name
    stray = config.load(_write(tmp_path, "s", {**MODELLED, "smoother.lag_s": 30.0}))
    with pytest.raises(ScenarioError, match=r"smoother\.lag_s: 60\.0 -> 30\.0") as exc:
        sensitivity.build_rows(base, stray)
    assert "pf.map_error" not in str(exc.value).split("model keys")[0]


def test_before_after_end_to_end_reuses_an_old_before_directory(tmp_path, capsys):
    base = _write(tmp_path, "base", {})
    real = _write(tmp_path, "real", {"map_error.kind": "random_field", "pf.map_error": "white"})
    out = tmp_path / "sens"
    argv = _argv((base, real), out)
    argv[argv.index("2")] = "1"  # one flight a cell
    # a directory of the layout without models: "before" alone, its json without the models
    assert cli.main([*argv, "--models", "before"]) == 0
    old = json.loads((out / "sensitivity.json").read_text())
    for k in ("models", "model_overrides", "model_keys", "model_blind"):
        old.pop(k)
    for r in old["rows"]:
        assert "cells_after" not in r
    (out / "sensitivity.json").write_text(json.dumps(old))
    assert cli.main(["report", str(out)]) == 0  # an old json is still read
    assert not (out / "after").exists()
    before = sorted((out / "rows").glob("*/*/flights/flight_*.nc"))
    assert len(before) == 2 * 2  # rows paper and map (all is the same as map), ins and pf
    mtimes = [f.stat().st_mtime_ns for f in before]

    assert cli.main(argv) == 0  # default: both models, the estimators' settings differ
    capsys.readouterr()
    assert [f.stat().st_mtime_ns for f in before] == mtimes  # "before" reused, not recomputed
    assert sorted((out / "rows").glob("*/*/flights/flight_*.nc")) == before
    after = sorted((out / "after").glob("*/*/flights/flight_*.nc"))
    assert [f.relative_to(out / "after").parts[:2] for f in after] == [
        ("map", "pf"),
        ("paper", "pf"),
    ]  # the INS reads no model key: before only
    meta = json.loads((out / "after" / "map" / "pf" / "run.json").read_text())
    assert meta["scenario"]["pf"]["map_error"] == "white"
    assert meta["scenario"]["map_error"]["kind"] == "random_field"
    s = json.loads((out / "sensitivity.json").read_text())
    assert s["models"] == ["before", "after"]
    assert s["model_overrides"] == {"pf.map_error": "white"}
    ran = {r["row"]: r for r in s["rows"] if r["same_as"] is None}
    assert list(ran) == ["paper", "map"]
    for r in ran.values():
        assert set(r["cells"]) == {"ins", "pf"} and set(r["cells_after"]) == {"pf"}
        assert r["cells_after"]["pf"]["flights"] == 1
    # the old cells are the old measurement's
    assert {r["row"]: r["cells"] for r in s["rows"]} == {
        r["row"]: r["cells"] for r in json.loads(json.dumps(old))["rows"]
    }
    # the world's map error, modelled as white noise, changes the PF's result
    assert ran["map"]["cells_after"]["pf"] != ran["map"]["cells"]["pf"]
    rep = (out / "report.md").read_text()
    assert "| row | ins (1 flight) | pf before (1 flight) | pf after (1 flight) |" in rep
    assert '`pf.map_error = "white"`' in rep
    assert "| all | same as map | same as map | same as map |" in rep
    assert (out / "figures" / "sensitivity.png").stat().st_size > 10_000

    everything = sorted(out.glob("*/*/*/flights/flight_*.nc"))
    stamps = [f.stat().st_mtime_ns for f in everything]
    assert cli.main(argv) == 0  # resume both: nothing recomputed
    (out / "report.md").unlink()
    assert cli.main(["report", str(out)]) == 0
    assert [f.stat().st_mtime_ns for f in everything] == stamps
    assert json.loads((out / "sensitivity.json").read_text())["rows"] == s["rows"]
    assert (out / "report.md").read_text() == rep

    # "after" when the estimators agree is refused, naming why
    capsys.readouterr()
    _refused(capsys, [*_argv(pair_of(tmp_path), tmp_path / "n"), "--models", "after"], "agree")
    _refused(capsys, [*argv, "--models", "now"], "--models", "'now'")


def pair_of(tmp_path):
    return _write(tmp_path, "b2", {}), _write(tmp_path, "r2", REALISTIC)
