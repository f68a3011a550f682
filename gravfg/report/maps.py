"""The paper's Figure 2 for a scenario: (a) map of the disturbance, (b) profile along the route.

(a) the dg_z/dz disturbance as served by the database around the route (the serving layer's
value at every pixel), the coastline (0.5 contour of the global-land-mask on the map grid), the
route, and the outline of each high-resolution layer's served area; (b) the total dg_z/dz along
the route against distance, coloured by the serving layer.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from gravfg.maps.database import GravityDatabase

_COLOURS = ["tab:red", "tab:orange", "tab:green", "tab:purple", "tab:blue"]


def route_points(route, spacing_m: float = 1000.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points along the scenario's geodesic route.

    Returns latitude (deg), longitude (deg) and distance from the start (m), shape (n,).
    """
    from pyproj import Geod

    geod = Geod(ellps="WGS84")
    lon0, lat0, lon1, lat1 = route.start_lon_deg, route.start_lat_deg, route.end_lon_deg, \
        route.end_lat_deg  # fmt: skip
    total = geod.inv(lon0, lat0, lon1, lat1)[2]
    n = max(int(total // spacing_m), 1)
    mid = geod.npts(lon0, lat0, lon1, lat1, n - 1) if n > 1 else []
    lon = np.array([lon0, *[p[0] for p in mid], lon1])
    lat = np.array([lat0, *[p[1] for p in mid], lat1])
    return lat, lon, np.linspace(0.0, total, lat.size)


def figure2(scenario, db: GravityDatabase, out_dir: str | Path) -> list[Path]:
    """Draw Figure 2 for ``scenario`` with database ``db`` into ``out_dir``.

    Returns
    -------
    list of Path
        ``figure2a_map.png`` and ``figure2b_profile.png``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from gravfg.maps.landmask import land_mask_grid

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    r = scenario.route
    h = r.height_m
    lat, lon, dist = route_points(r)
    names = db.layer_names
    colours = {i: _COLOURS[i % len(_COLOURS)] for i in range(len(names) - 1)}
    colours[len(names) - 1] = "tab:blue"

    # (a) map
    pad = 0.5
    s, n_ = lat.min() - pad, lat.max() + pad
    w, e = (
        lon.min() - pad / math.cos(math.radians(lat.mean())),
        lon.max() + pad / math.cos(math.radians(lat.mean())),
    )
    span = max(n_ - s, e - w)
    step = max(span / 400.0, 1.0 / 240.0)
    glat = np.arange(s, n_ + step / 2, step)
    glon = np.arange(w, e + step / 2, step)
    yy, xx = np.meshgrid(np.radians(glat), np.radians(glon), indexing="ij")
    v = db.evaluate(yy, xx, h, gradient=False, strict=False)
    land = land_mask_grid(glat, glon)
    fig, ax = plt.subplots(figsize=(7, 7 * (n_ - s) / max(e - w, 1e-6) * 0.75 + 1.5))
    dist_e = v.disturbance * 1e9
    lim = np.nanpercentile(np.abs(dist_e), 99) if np.isfinite(dist_e).any() else 1.0
    im = ax.pcolormesh(glon, glat, dist_e, cmap="RdBu_r", vmin=-lim, vmax=lim, shading="auto")
    fig.colorbar(im, ax=ax, label=f"dg_z/dz disturbance at {h:.0f} m (E)", shrink=0.8)
    ax.contour(glon, glat, land, levels=[0.5], colors="k", linewidths=0.6)
    handles = [Line2D([], [], color="k", lw=0.6, label="coastline (global-land-mask)"),
               Line2D([], [], color="m", lw=2, label="route")]  # fmt: skip
    for i in range(len(names) - 1):
        served = (v.layer == i).astype(float)
        if served.any():
            ax.contour(glon, glat, served, levels=[0.5], colors=colours[i], linewidths=1.2,
                       linestyles="--")  # fmt: skip
        handles.append(Line2D([], [], color=colours[i], ls="--", label=f"{names[i]} (served)"))
    if np.any(v.layer < 0):
        ax.contourf(glon, glat, (v.layer < 0).astype(float), levels=[0.5, 1.5], colors="0.8")
        handles.append(Line2D([], [], color="0.8", lw=6, label="no coverage"))
    ax.plot(lon, lat, "m-", lw=2)
    ax.plot([lon[0]], [lat[0]], "mo")
    ax.set_xlabel("longitude (deg)")
    ax.set_ylabel("latitude (deg)")
    ax.set_aspect(1.0 / math.cos(math.radians(lat.mean())))
    ax.set_title(f"(a) {scenario.name}: gravity database ({', '.join(names)})")
    ax.legend(handles=handles, loc="lower left", fontsize=8)
    pa = out / "figure2a_map.png"
    fig.tight_layout()
    fig.savefig(pa, dpi=130)
    plt.close(fig)

    # (b) profile
    pv = db.evaluate(np.radians(lat), np.radians(lon), h, gradient=False, strict=False)
    fig, ax = plt.subplots(figsize=(9, 4))
    km = dist / 1e3
    g_e = pv.dgz_dz * 1e9
    for i, name in enumerate(names):
        sel = np.where(pv.layer == i, g_e, np.nan)
        if np.isfinite(sel).any():
            ax.plot(km, sel, color=colours[i], lw=1.0, label=name)
    ax.set_xlabel("distance along route (km)")
    ax.set_ylabel(f"dg_z/dz at {h:.0f} m (E)")
    ax.set_title(f"(b) {scenario.name}: vertical gravity gradient along the route")
    ax.legend(title="serving layer", fontsize=8)
    ax.grid(alpha=0.3)
    pb = out / "figure2b_profile.png"
    fig.tight_layout()
    fig.savefig(pb, dpi=130)
    plt.close(fig)
    return [pa, pb]
