"""Property-based tests (hypothesis) of the scenario loader and the ``--set`` parser.

The contract (docs/architecture.md, Conventions): any malformed input gives a :class:`ScenarioError`
whose message says where (file, key) and why; never another exception (a traceback for the user) and
never a silent default. Purpose of each test is in its docstring.
"""

import contextlib
import copy
import dataclasses
import io
import math

import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from gravfg import cli, config
from gravfg.config import ScenarioError
from gravfg.runs.sweep import parse_sweep

BASE = config.load("liverpool_toulouse").to_dict()
FIELDS = [(sec, f) for sec, cls in config.SECTIONS.items() for f in dataclasses.fields(cls)]

scalars = st.one_of(
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.text(max_size=12),
)
values = st.recursive(
    scalars,
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=6,
)
idents = st.from_regex(r"[a-z][a-z0-9_]{0,10}", fullmatch=True)

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _toml(v) -> str:
    """A TOML literal of a finite scalar."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        esc = (
            "\\" + c if c in '"\\' else f"\\u{ord(c):04x}" if ord(c) < 32 or ord(c) == 127 else c
            for c in v
        )
        return '"' + "".join(esc) + '"'
    return repr(v)


@SETTINGS
@given(st.text(max_size=40))
def test_parse_override_any_text(text):
    """Any text either parses to a key of one or two non-empty parts, or is a ScenarioError
    quoting the argument."""
    try:
        key, _ = config.parse_override(text)
    except ScenarioError as exc:
        assert "--set" in str(exc) and repr(text) in str(exc)
        return
    parts = key.split(".")
    assert 1 <= len(parts) <= 2 and all(parts)
    assert key == text.split("=", 1)[0].strip()


@SETTINGS
@given(
    idents,
    idents,
    st.one_of(
        st.integers(-(2**63), 2**63 - 1),
        st.floats(allow_nan=False, allow_infinity=False),
        st.booleans(),
        st.text(alphabet=st.characters(codec="utf-8", exclude_categories=["Cs"]), max_size=12),
    ),
)
def test_parse_override_round_trips_toml_values(sec, key, value):
    """A TOML value comes back exactly (type and value): nothing is coerced silently."""
    k, v = config.parse_override(f"{sec}.{key}={_toml(value)}")
    assert k == f"{sec}.{key}" and type(v) is type(value) and v == value


@SETTINGS
@given(idents)
def test_bare_words_are_strings(word):
    """An unquoted word that is not a TOML value (`pf.resampling=residual`) is that string."""
    assume(word not in ("true", "false", "inf", "nan"))
    assert config.parse_override(f"pf.resampling={word}") == ("pf.resampling", word)


@SETTINGS
@given(idents, st.integers(0, 9))
def test_value_with_trailing_lines_is_rejected(key, n):
    """A value with more TOML after a newline is malformed, not the first line."""
    with pytest.raises(ScenarioError):
        config.parse_override(f"pf.particles=1\n{key} = {n}")


@SETTINGS
@given(st.dictionaries(st.text(max_size=12), values, max_size=6))
def test_from_dict_arbitrary_tables(data):
    """Any table (as TOML could give) is a Scenario or a ScenarioError, nothing else."""
    try:
        config.from_dict(data, "x.toml")
    except ScenarioError as exc:
        assert str(exc).startswith("x.toml")


@SETTINGS
@given(st.sampled_from(FIELDS), values)
def test_one_bad_value_is_named_or_kept_exactly(field, value):
    """One key of the paper's scenario set to anything: either rejected with a message naming
    the key (or its section, for cross-checks), or accepted and stored as given (no clamping,
    no default)."""
    sec, f = field
    data = copy.deepcopy(BASE)
    data[sec][f.name] = value
    try:
        s = config.from_dict(data, "x.toml")
    except ScenarioError as exc:
        msg = str(exc)
        assert msg.startswith("x.toml") and (f"'{f.name}'" in msg or f"[{sec}]" in msg), msg
        return
    stored = getattr(getattr(s, sec), f.name)
    if isinstance(value, float) and math.isnan(value):
        pytest.fail(f"NaN accepted for {sec}.{f.name}")
    if f.metadata["kind"] == "lon" and value > 180:
        value -= 360  # the documented wrap of the 0..360 convention (config.Route)
    assert stored == value


@SETTINGS
@given(st.sampled_from(FIELDS), values)
def test_overrides_go_through_the_same_validation(field, value):
    """`--set` values are validated exactly as file values are (same outcome)."""
    sec, f = field
    data = copy.deepcopy(BASE)
    data[sec][f.name] = value
    try:
        direct = config.from_dict(data, "x.toml")
    except ScenarioError:
        direct = None
    try:
        via = config.from_dict(
            config.apply_overrides(BASE, {f"{sec}.{f.name}": value}, "x.toml"), "x.toml"
        )
    except ScenarioError:
        via = None
    assert (direct is None) == (via is None)
    if direct is not None:
        assert direct == via


@pytest.mark.parametrize(
    "sec,key",
    [
        (sec, f.name)
        for sec, f in FIELDS
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ],
)
def test_missing_required_key_is_named(sec, key):
    """A required key left out is an error naming it (never a default)."""
    data = copy.deepcopy(BASE)
    del data[sec][key]
    with pytest.raises(ScenarioError, match=f"missing required key '{key}'"):
        config.from_dict(data, "x.toml")


@SETTINGS
@given(st.sampled_from(list(config.SECTIONS)), idents)
def test_unknown_keys_are_rejected(sec, key):
    """A misspelt key is an error listing it and the known keys (not ignored)."""
    assume(key not in BASE[sec])
    data = copy.deepcopy(BASE)
    data[sec][key] = 1
    with pytest.raises(ScenarioError, match=f"unknown key.*{key}"):
        config.from_dict(data, "x.toml")
    with pytest.raises(ScenarioError, match=f"unknown key '{key}'"):
        config.apply_overrides(BASE, {f"{sec}.{key}": 1}, "x.toml")


# keys made of dots and real names, so that '..', 'pf.', '.x', 'a.b.c' are drawn every run
# (plain text finds them only by chance: '..' once raised ValueError from tuple unpacking)
dotted_keys = st.lists(
    st.sampled_from(["", ".", "pf", "particles", "route", "seed", " ", "x"]), max_size=5
).map("".join)
override_keys = st.one_of(st.text(max_size=15), dotted_keys, st.integers(), st.none())


@SETTINGS
@given(st.dictionaries(override_keys, scalars, max_size=3))
@example({"..": 0})
@example({".": 0})
@example({"pf.": 0})
@example({".particles": 0})
@example({"pf.particles.x": 0})
@example({"": 0})
@example({0: 0})
def test_apply_overrides_arbitrary_keys(overrides):
    """Any override keys (malformed ones too: '..', 'pf.', 'a.b.c', non-strings) give a dict
    or a ScenarioError naming the source, never another exception."""
    try:
        config.apply_overrides(BASE, overrides, "x.toml")
    except ScenarioError as exc:
        assert str(exc).startswith("x.toml")


@SETTINGS
@given(st.binary(max_size=200))
def test_load_garbage_file(tmp_path_factory, blob):
    """A file that is not a valid scenario (random bytes) is a ScenarioError naming it."""
    p = tmp_path_factory.mktemp("g") / "bad.toml"
    p.write_bytes(blob)
    with pytest.raises(ScenarioError) as exc:
        config.load(p)
    assert str(p) in str(exc.value)


@SETTINGS
@given(st.lists(st.text(max_size=30), max_size=3))
def test_parse_sweep_any_text(items):
    """`gravfg sweep --set` lists: a grid of lists, or a ScenarioError."""
    try:
        grid = parse_sweep(items)
    except ScenarioError:
        return
    assert grid and all(isinstance(v, list) and v for v in grid.values())


@settings(max_examples=40, deadline=None)
@given(st.text(max_size=30))
def test_cli_validate_never_tracebacks(text):
    """`gravfg validate SCENARIO --set TEXT`: exit 0, or exit 2 with an error line (ours, or
    argparse's for a value that looks like an option, e.g. '-:'); never an exception."""
    buf = io.StringIO()
    with contextlib.redirect_stderr(buf), contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(["validate", "liverpool_toulouse", "--set", text])
    err = buf.getvalue()
    assert code in (0, 2)
    if code == 2:
        assert err.startswith("gravfg: error: ") or "error: argument --set" in err


@settings(max_examples=20, deadline=None)
@given(
    st.sampled_from([(s, f) for s, f in FIELDS if f.metadata["kind"] != "int_pos"]),
    st.integers(10**309, 10**320),
)
def test_huge_integer_is_a_scenario_error(field, value):
    """An integer too large for a float is a ScenarioError, not an OverflowError."""
    sec, f = field
    assume(f.metadata["kind"] in ("pos", "nonneg", "range", "prob"))
    data = copy.deepcopy(BASE)
    data[sec][f.name] = value
    with pytest.raises(ScenarioError):
        config.from_dict(data, "x.toml")
