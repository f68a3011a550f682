"""A map that cannot tell two tracks apart: one window picks a side, the bank holds both.

The field is that of a buried horizontal line mass along a meridian (a function of the
distance to the line only, so symmetric about it), with a buried sphere beside the line further
on. The aircraft flies parallel to the line, ``OFFSET_M`` to its east, entered with the cold
start's error (5 km, 1 sigma per axis), in the paper's world (the shots come from the very map
the estimators use). Until the sphere every shot fits the mirror track, ``2 OFFSET_M`` to the
west, exactly as well as the true one; the sphere lies under the true track only.

- ``test_line_mass_field_is_its_own_height_derivative``: the layer's analytic height derivative
  against a central difference of its analytic field (default tier);
- ``test_single_window_picks_a_side_the_bank_holds_both`` (slow tier): ``gravfg run
  cold_start_paper`` in a fresh process on this map, eight flights, the online smoother with one
  window and with the bank of three. One window goes to the side its entry error puts it on and
  stays there past the sphere (the mirror on about half the flights); the bank holds a
  hypothesis on the true side wherever the PF's cloud gives it mass, the mirror wherever one
  window went there, and ends on the true track on every flight;
- ``test_on_a_second_seed_the_bank_still_ends_on_the_true_track`` (slow tier): the same with
  ``--seed 2``.

The acquisition policy (``smoother.online_restart``) is off in both runs: it is the mechanism
that hides a wrong side behind the PF's output, and here the windows are under test.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from gravfg.maps.gridio import write_layer
from gravfg.maps.layer import GridLayer
from gravfg.units import EOTVOS

#: Mean Earth radius for the synthetic map's flat distances, m (the map only has to be
#: symmetric in longitude, which it is exactly).
RADIUS_M = 6371000.0
AXIS_LON_DEG = 1.0  #: the line mass's meridian
START_LAT_DEG, END_LAT_DEG = 44.0, 45.5
HEIGHT_M = 3000.0
OFFSET_M = 2500.0  #: the flown line's distance east of the line mass
LINE_DEPTH_M, LINE_PEAK_E = 3000.0, 80.0  #: below the ellipsoid; dg_z/dz above the line
#: The sphere: 0.9 deg (100 km, 1000 s) along the route, under the true track.
SPHERE_LAT_DEG, SPHERE_DEPTH_M, SPHERE_PEAK_E = START_LAT_DEG + 0.9, 4000.0, 60.0
DURATION_S = 1400.0
BEFORE_S = 900.0  #: before the sphere: its signal at the true track is below 1 E until 920 s
FLIGHTS = 8


def _offset_lon_deg() -> float:
    return math.degrees(OFFSET_M / (RADIUS_M * math.cos(math.radians(44.5))))


def line_and_sphere(lat, lon, h):
    """dg_z/dz (z down) of the line mass and the sphere, and its height derivative (up).

    A horizontal line mass at depth ``d`` below the point, ``x`` across it:
    ``K (d^2 - x^2) / (x^2 + d^2)^2``; a sphere at depth ``d``, ``r`` away horizontally:
    ``GM (2 d^2 - r^2) / (r^2 + d^2)^(5/2)``. Both harmonic; ``d`` grows with the height.
    """
    x = (lon - math.radians(AXIS_LON_DEG)) * RADIUS_M * np.cos(lat)
    d = LINE_DEPTH_M + h
    k = LINE_PEAK_E * EOTVOS * (LINE_DEPTH_M + HEIGHT_M) ** 2
    u = x**2 + d**2
    g = k * (d**2 - x**2) / u**2
    g_dh = k * 2 * d * (3 * x**2 - d**2) / u**3
    n = (lat - math.radians(SPHERE_LAT_DEG)) * RADIUS_M
    e = (lon - math.radians(AXIS_LON_DEG + _offset_lon_deg())) * RADIUS_M * np.cos(lat)
    r2 = n**2 + e**2
    ds = SPHERE_DEPTH_M + h
    gm = SPHERE_PEAK_E * EOTVOS * (SPHERE_DEPTH_M + HEIGHT_M) ** 3 / 2
    us = r2 + ds**2
    g = g + gm * (2 * ds**2 - r2) / us**2.5
    g_dh = g_dh + gm * 3 * ds * (3 * r2 - 2 * ds**2) / us**3.5
    return g, g_dh


def symmetric_layer(step_deg: float = 0.004) -> GridLayer:
    """The layer: 0.5 deg either side of the line, 0.3 deg beyond the route's ends."""
    lat = np.radians(np.arange(START_LAT_DEG - 0.3, END_LAT_DEG + 0.3 + step_deg / 2, step_deg))
    lon = np.radians(np.arange(AXIS_LON_DEG - 0.5, AXIS_LON_DEG + 0.5 + step_deg / 2, step_deg))
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    g, g_dh = line_and_sphere(la, lo, HEIGHT_M)
    return GridLayer(name="symmetric", lat=lat, lon=lon, height=HEIGHT_M, height_range=300.0,
                     disturbance=g, disturbance_dh=g_dh)  # fmt: skip


def test_line_mass_field_is_its_own_height_derivative():
    """The analytic height derivative against a 1 m central difference of the field.

    1e-4 relative: the difference's truncation error (d^3 g / dh^3 h^2 / 6 at 6 km depth).
    """
    lat = np.radians(np.linspace(START_LAT_DEG, END_LAT_DEG, 7))[:, None]
    lon = np.radians(AXIS_LON_DEG + np.linspace(-0.2, 0.2, 9))[None, :]
    _, g_dh = line_and_sphere(lat, lon, HEIGHT_M)
    up, _ = line_and_sphere(lat, lon, HEIGHT_M + 1.0)
    down, _ = line_and_sphere(lat, lon, HEIGHT_M - 1.0)
    fd = (up - down) / 2.0
    assert np.allclose(g_dh, fd, rtol=1e-4, atol=1e-6 * EOTVOS)
    # symmetric about the line, and the sphere only east of it
    g_e, _ = line_and_sphere(np.radians(44.2), np.radians(AXIS_LON_DEG + 0.03), HEIGHT_M)
    g_w, _ = line_and_sphere(np.radians(44.2), np.radians(AXIS_LON_DEG - 0.03), HEIGHT_M)
    assert g_e == pytest.approx(g_w, rel=1e-9)


def _run(out: Path, layer: Path, hypotheses: int, seed: int | None = None) -> xr.Dataset:
    lon = AXIS_LON_DEG + _offset_lon_deg()
    sets = {
        "route.start_lat_deg": START_LAT_DEG, "route.start_lon_deg": lon,
        "route.end_lat_deg": END_LAT_DEG, "route.end_lon_deg": lon,
        "route.duration_s": DURATION_S, "map.layers": f"['{layer}']",
        "alignment.position_m": 5000.0, "smoother.online_restart": "false",
        "smoother.online_hypotheses": hypotheses,
    }  # fmt: skip
    argv = [sys.executable, "-m", "gravfg.cli", "run", "cold_start_paper", "--flights",
            str(FLIGHTS), "--estimators", "ins,pf,isam2", "--workers", "2", "--out", str(out),
            "--quiet"]  # fmt: skip
    for key, value in sets.items():
        argv += ["--set", f"{key}={value}"]
    if seed is not None:
        argv += ["--seed", str(seed)]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    json.loads((out / "summary.json").read_text())  # the run finished its report
    return xr.open_dataset(out / "flights.nc")


def _both(tmp_path_factory, seed: int | None) -> dict:
    root = tmp_path_factory.mktemp("symmetric")
    layer = write_layer(symmetric_layer(), root / "symmetric.nc")
    return {h: _run(root / f"bank{h}", layer, h, seed) for h in (1, 3)}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return _both(tmp_path_factory, None)


def _east(ds: xr.Dataset, name: str, f: int, t: float) -> float:
    i = int(np.argmin(np.abs(ds.time.values - t)))
    return float(ds[f"{name}_east_error_m"].values[f, i])


def _hypotheses_east(ds: xr.Dataset, f: int, t: float) -> list[tuple[float, float]]:
    """(weight, east error of its mean, m) of each hypothesis the bank holds at t."""
    i = int(np.argmin(np.abs(ds.time.values - t)))
    base = float(ds["isam2_filtered_east_error_m"].values[f, i])
    out = []
    for h in range(3):
        w = float(ds[f"isam2_hyp{h}_weight"].values[f, i])
        if np.isfinite(w):
            out.append((w, base + float(ds[f"isam2_hyp{h}_east_m"].values[f, i])))
    return out


@pytest.mark.slow
def test_single_window_picks_a_side_the_bank_holds_both(runs):
    """Measured: one window on the mirror on flights 2, 3, 4 and 7, 4.9 km west at the end;
    the bank within 183 m of the true track at the end on all eight (lag-smoothed 104 m),
    holding two hypotheses at 900 s on each, the true side's at weight 0.20-0.82.

    Tolerances: "on a side" is within 1 km of its track (the tracks are 5 km apart; a
    window's cross-track sigma there is 20-40 m); "ends on the true track" is within 300 m
    (the PF's own cross-track sigma after the sphere is 120-160 m).
    """
    single, bank = runs[1], runs[3]
    wrong = _one_window_picks_a_side(single)
    for f in range(FLIGHTS):
        hyps = _hypotheses_east(bank, f, BEFORE_S)
        true_side = [w for w, e in hyps if abs(e) < 1e3]
        assert true_side and max(true_side) >= 0.1, (f, hyps)
        if f in wrong:  # where one window went to the mirror, the bank held it too
            assert any(abs(e - MIRROR_M) < 1e3 for _, e in hyps), (f, hyps)
    _the_bank_ends_on_the_true_track(bank)


MIRROR_M = -2.0 * OFFSET_M
END_S = DURATION_S - 10.0


def _one_window_picks_a_side(single: xr.Dataset) -> list[int]:
    """One window is on a side at 900 s and stays there past the sphere; the mirror's flights."""
    ends = [_east(single, "isam2_filtered", f, END_S) for f in range(FLIGHTS)]
    wrong = [f for f in range(FLIGHTS) if abs(ends[f] - MIRROR_M) < 1e3]
    for f in range(FLIGHTS):
        e_before = _east(single, "isam2_filtered", f, BEFORE_S)
        side = min((0.0, MIRROR_M), key=lambda m: abs(e_before - m))
        assert abs(e_before - side) < 1e3, (f, e_before)
        assert abs(ends[f] - side) < 1e3, (f, e_before, ends[f])
    assert 2 <= len(wrong) <= 6, wrong  # about half of eight
    return wrong


def _the_bank_ends_on_the_true_track(bank: xr.Dataset) -> None:
    for f in range(FLIGHTS):
        assert abs(_east(bank, "isam2_filtered", f, END_S)) < 300.0, f
        assert abs(_east(bank, "isam2", f, END_S - 60.0)) < 300.0, f  # lag-smoothed
        assert abs(_east(bank, "pf", f, END_S)) < 300.0, f  # the PF resolves it too
    assert np.nanmax(bank["isam2_hypotheses"].values) >= 2


@pytest.mark.slow
def test_on_a_second_seed_the_bank_still_ends_on_the_true_track(tmp_path_factory):
    """``--seed 2``: one window on the mirror on flights 1, 4 and 7; the bank within 134 m of
    the true track at the end on all eight (lag-smoothed 158 m). Before the sphere it holds
    both sides on seven: on flight 4 the true side's windows, spawned at each PF prior, fell
    below 1e-3 within 40 s each time (the weights' wandering, docs/modelling.md), so at least
    six of eight is what is held here."""
    runs = _both(tmp_path_factory, 2)
    single, bank = runs[1], runs[3]
    _one_window_picks_a_side(single)
    both = 0
    for f in range(FLIGHTS):
        hyps = _hypotheses_east(bank, f, BEFORE_S)
        both += any(abs(e) < 1e3 for _, e in hyps) and any(abs(e - MIRROR_M) < 1e3 for _, e in hyps)
    assert both >= 6, both
    _the_bank_ends_on_the_true_track(bank)
