"""The numba interpolation kernels that serve a grid layer: dg_z/dz, the vector, the tensor.

:func:`layer_kernel` serves dg_z/dz (value and horizontal gradient), :func:`vector_kernel` the
gravity disturbance vector ``grad T`` (NED), :func:`tensor_kernel` its gradient tensor.
"""

from __future__ import annotations

import math

from numba import njit

# ---------------------------------------------------------------------------- numba kernels
_FAST = {"contract", "reassoc", "arcp", "nsz"}  # no 'nnan': NaN inputs must stay NaN


@njit(cache=True, fastmath=_FAST, inline="always")
def _cell(lat, lon, h, geom, nlat, nlon, land, land_only):
    """Where one point falls in a layer's grid: the kernels' common start.

    Returns ``(status, iy, ix, ty, tx, dh)``: status 1 served (cell ``iy, ix``, fractions
    ``ty, tx``, height above the grid ``dh``), 0 not covered (outside the grid's interior or,
    with ``land_only``, over sea), -1 covered but outside the height range.
    """
    lat0, dlat, lon0, dlon, h0, hr = geom[0], geom[1], geom[2], geom[3], geom[4], geom[5]
    fy = (lat - lat0) / dlat
    fx = (lon - lon0) / dlon
    inside, iy, ix, ty, tx = _grid_cell(fy, fx, nlat, nlon)
    if not inside:
        return 0, 0, 0, 0.0, 0.0, 0.0
    if land_only:
        if land[int(fy + 0.5), int(fx + 0.5)] == 0:
            return 0, 0, 0, 0.0, 0.0, 0.0
    dh = h - h0
    if not abs(dh) <= hr:
        return -1, 0, 0, 0.0, 0.0, dh
    return 1, iy, ix, ty, tx, dh


@njit(cache=True, fastmath=_FAST, inline="always")
def _grid_cell(fy, fx, ny, nx):
    """The Catmull-Rom cell of the fractional grid position ``(fy, fx)`` (row, column).

    The one cell lookup of every map kernel and of the map-error field
    (:class:`gravfg.sim.maperror.CatmullRomGrid`). Returns ``(inside, iy, ix, ty, tx)``:
    ``inside`` when the 4 x 4 stencil, rows ``iy - 1 .. iy + 2`` and columns ``ix - 1 .. ix +
    2``, lies in the ``ny x nx`` grid (``1 <= fy <= ny - 2``, likewise ``fx``; False for NaN);
    ``ty, tx`` the fractions in the cell, in [0, 1]. Inlined into each caller, so it is
    compiled with the caller's floating-point flags.
    """
    if not (fy >= 1.0 and fy <= ny - 2 and fx >= 1.0 and fx <= nx - 2):
        return False, 0, 0, 0.0, 0.0
    iy = min(int(fy), ny - 3)
    ix = min(int(fx), nx - 3)
    return True, iy, ix, fy - iy, fx - ix


@njit(cache=True, fastmath=_FAST, inline="always")
def _catmull_rom(t):
    """Catmull-Rom weights of the 4 nodes at fraction ``t`` and their derivatives in ``t``.

    The one set of weights of every map kernel and of the map-error field; inlined, as
    :func:`_grid_cell`.
    """
    t2 = t * t
    t3 = t2 * t
    return (
        0.5 * (-t3 + 2.0 * t2 - t),
        0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
        0.5 * (-3.0 * t3 + 4.0 * t2 + t),
        0.5 * (t3 - t2),
        0.5 * (-3.0 * t2 + 4.0 * t - 1.0),
        0.5 * (9.0 * t2 - 10.0 * t),
        0.5 * (-9.0 * t2 + 8.0 * t + 1.0),
        0.5 * (3.0 * t2 - 2.0 * t),
    )


@njit(cache=True, fastmath=_FAST)
def layer_kernel(
    lat, lon, h, geom, fields, normal, rows, land, land_only, index, gradient, out, which
):
    """Serve the points not yet served (``which < 0``) that this layer covers.

    Parameters
    ----------
    lat, lon, h : ndarray, shape (n,)
        rad, rad, m.
    geom : ndarray, shape (6,)
        lat0, dlat, lon0, dlon (rad), grid height (m), height range (m).
    fields : ndarray of float32, shape (nlat, nlon, 2)
        Disturbance at the grid height (s^-2) and its height derivative (s^-2/m).
    normal : ndarray, shape (2, nlat)
        Normal gradient at the grid height on each row and its height derivative.
    rows : ndarray, shape (3, nlat)
        R_N, R_E (m) and cos(lat) on each row, interpolated linearly (relative error < 1e-8
        at arc-minute spacing).
    land : ndarray of uint8, shape (nlat, nlon) or (1, 1)
        Land mask (used when ``land_only``).
    index : int
        Layer number written into ``which``.
    gradient : bool
        Also fill the horizontal gradient.
    out : ndarray, shape (4, n)
        dgz_dz, disturbance, d_north, d_east (written for the points served here).
    which : ndarray of int64, shape (n,)
        Serving layer per point (-1 = none yet; -2 = covered but outside the height range).
    """
    dlat, dlon = geom[1], geom[3]
    nlat = fields.shape[0]
    nlon = fields.shape[1]
    for k in range(lat.size):
        if which[k] >= 0:
            continue
        status, iy, ix, ty, tx, dh = _cell(lat[k], lon[k], h[k], geom, nlat, nlon, land,
                                           land_only)  # fmt: skip
        if status <= 0:
            if status < 0:
                which[k] = -2
            continue
        wx0, wx1, wx2, wx3, dx0, dx1, dx2, dx3 = _catmull_rom(tx)
        wy0, wy1, wy2, wy3, dy0, dy1, dy2, dy3 = _catmull_rom(ty)
        v = 0.0
        vy = 0.0
        vx = 0.0
        for a in range(4):
            row = iy - 1 + a
            c = ix - 1
            f0 = fields[row, c, 0] + dh * fields[row, c, 1]
            f1 = fields[row, c + 1, 0] + dh * fields[row, c + 1, 1]
            f2 = fields[row, c + 2, 0] + dh * fields[row, c + 2, 1]
            f3 = fields[row, c + 3, 0] + dh * fields[row, c + 3, 1]
            sv = (wx0 * f0 + wx1 * f1) + (wx2 * f2 + wx3 * f3)
            sx = (dx0 * f0 + dx1 * f1) + (dx2 * f2 + dx3 * f3)
            if a == 0:
                wa, da = wy0, dy0
            elif a == 1:
                wa, da = wy1, dy1
            elif a == 2:
                wa, da = wy2, dy2
            else:
                wa, da = wy3, dy3
            v += wa * sv
            vy += da * sv
            vx += wa * sx
        r0 = iy - 1
        n0 = normal[0, r0] + dh * normal[1, r0]
        n1 = normal[0, r0 + 1] + dh * normal[1, r0 + 1]
        n2 = normal[0, r0 + 2] + dh * normal[1, r0 + 2]
        n3 = normal[0, r0 + 3] + dh * normal[1, r0 + 3]
        out[0, k] = (wy0 * n0 + wy1 * n1) + (wy2 * n2 + wy3 * n3) + v
        out[1, k] = v
        if gradient:
            ny = (dy0 * n0 + dy1 * n1) + (dy2 * n2 + dy3 * n3)
            r_n = rows[0, iy] + ty * (rows[0, iy + 1] - rows[0, iy])
            r_e = rows[1, iy] + ty * (rows[1, iy + 1] - rows[1, iy])
            cl = rows[2, iy] + ty * (rows[2, iy + 1] - rows[2, iy])
            out[2, k] = (vy + ny) / (dlat * (r_n + h[k]))
            out[3, k] = vx / (dlon * (r_e + h[k]) * cl)
        which[k] = index


@njit(cache=True, fastmath=_FAST)
def vector_kernel(lat, lon, h, geom, vfields, rows, land, land_only, index, out, which):
    """Serve the gravity disturbance vector at the points not yet served (``which < 0``).

    Bicubic (Catmull-Rom, as :func:`layer_kernel`) lookup of ``dg_north``, ``dg_east``,
    ``dg_down`` at the grid height, then a Taylor step in ``z = -(h - h0)`` (down) with the
    curl-free relations of ``grad T`` in the local geodetic frame:

        d(dg_N)/dz = d(dg_D)/dx_N + dg_N/(R_N + h0)
        d(dg_E)/dz = d(dg_D)/dx_E + dg_E/(R_E + h0)
        d(dg_D)/dz = T_zz

    where the horizontal derivatives (at constant height) are the exact derivatives of the
    interpolated fields, ``T_zz`` is the layer's ``disturbance`` (``dg_z/dz`` disturbance, z
    down), and the ``dg/R`` terms are the turning of the local frame along the meridian and
    the parallel (all three are ``n_i . Hess(T) . n_D``; the frame terms are 0.002 mGal at
    300 m). The second-order term follows from the same relations and the stored height
    derivative at no extra lookup: ``d2(dg_N)/dz2 = dT_zz/dx_N``, ``d2(dg_E)/dz2 =
    dT_zz/dx_E``, ``d2(dg_D)/dz2 = -dT_zz/dh``; over the Alps at +-300 m it halves the error
    of the first-order step (0.18 -> 0.08 mGal, what remains being the 1' interpolation).

    Parameters
    ----------
    lat, lon, h : ndarray, shape (n,)
        rad, rad, m.
    geom : ndarray, shape (6,)
        lat0, dlat, lon0, dlon (rad), grid height (m), height range (m).
    vfields : ndarray of float32, shape (nlat, nlon, 5)
        dg_north, dg_east, dg_down (m s^-2), the disturbance T_zz (s^-2) at the grid height and
        its height derivative (s^-2 m^-1, h up).
    rows : ndarray, shape (3, nlat)
        R_N, R_E (m) and cos(lat) on each row.
    land : ndarray of uint8, shape (nlat, nlon) or (1, 1)
        Land mask (used when ``land_only``).
    index : int
        Layer number written into ``which``.
    out : ndarray, shape (3, n)
        North, east, down (m s^-2), written for the points served here.
    which : ndarray of int64, shape (n,)
        Serving layer per point (-1 = none yet; -2 = covered but outside the height range).
    """
    dlat, dlon, h0 = geom[1], geom[3], geom[4]
    nlat = vfields.shape[0]
    nlon = vfields.shape[1]
    for k in range(lat.size):
        if which[k] >= 0:
            continue
        status, iy, ix, ty, tx, dh = _cell(lat[k], lon[k], h[k], geom, nlat, nlon, land,
                                           land_only)  # fmt: skip
        if status <= 0:
            if status < 0:
                which[k] = -2
            continue
        wx0, wx1, wx2, wx3, dx0, dx1, dx2, dx3 = _catmull_rom(tx)
        wy0, wy1, wy2, wy3, dy0, dy1, dy2, dy3 = _catmull_rom(ty)
        vn = 0.0
        ve = 0.0
        vd = 0.0
        vd_y = 0.0
        vd_x = 0.0
        tzz = 0.0
        tzz_y = 0.0
        tzz_x = 0.0
        tzz_h = 0.0
        for a in range(4):
            row = iy - 1 + a
            c = ix - 1
            if a == 0:
                wa, da = wy0, dy0
            elif a == 1:
                wa, da = wy1, dy1
            elif a == 2:
                wa, da = wy2, dy2
            else:
                wa, da = wy3, dy3
            sn = (wx0 * vfields[row, c, 0] + wx1 * vfields[row, c + 1, 0]) + (
                wx2 * vfields[row, c + 2, 0] + wx3 * vfields[row, c + 3, 0]
            )
            se = (wx0 * vfields[row, c, 1] + wx1 * vfields[row, c + 1, 1]) + (
                wx2 * vfields[row, c + 2, 1] + wx3 * vfields[row, c + 3, 1]
            )
            f0 = vfields[row, c, 2]
            f1 = vfields[row, c + 1, 2]
            f2 = vfields[row, c + 2, 2]
            f3 = vfields[row, c + 3, 2]
            sd = (wx0 * f0 + wx1 * f1) + (wx2 * f2 + wx3 * f3)
            sdx = (dx0 * f0 + dx1 * f1) + (dx2 * f2 + dx3 * f3)
            g0 = vfields[row, c, 3]
            g1 = vfields[row, c + 1, 3]
            g2 = vfields[row, c + 2, 3]
            g3 = vfields[row, c + 3, 3]
            st = (wx0 * g0 + wx1 * g1) + (wx2 * g2 + wx3 * g3)
            stx = (dx0 * g0 + dx1 * g1) + (dx2 * g2 + dx3 * g3)
            sth = (wx0 * vfields[row, c, 4] + wx1 * vfields[row, c + 1, 4]) + (
                wx2 * vfields[row, c + 2, 4] + wx3 * vfields[row, c + 3, 4]
            )
            vn += wa * sn
            ve += wa * se
            vd += wa * sd
            vd_y += da * sd
            vd_x += wa * sdx
            tzz += wa * st
            tzz_y += da * st
            tzz_x += wa * stx
            tzz_h += wa * sth
        r_n = rows[0, iy] + ty * (rows[0, iy + 1] - rows[0, iy])
        r_e = rows[1, iy] + ty * (rows[1, iy + 1] - rows[1, iy])
        cl = rows[2, iy] + ty * (rows[2, iy + 1] - rows[2, iy])
        # horizontal derivatives of dg_D at the grid height (metres on the grid's surface)
        m_n = 1.0 / (dlat * (r_n + h0))
        m_e = 1.0 / (dlon * (r_e + h0) * cl)
        dz = -dh
        hz = 0.5 * dz * dz
        out[0, k] = vn + dz * (vd_y * m_n + vn / (r_n + h0)) + hz * tzz_y * m_n
        out[1, k] = ve + dz * (vd_x * m_e + ve / (r_e + h0)) + hz * tzz_x * m_e
        out[2, k] = vd + dz * tzz - hz * tzz_h
        which[k] = index


@njit(cache=True, fastmath=_FAST, inline="always")
def _row(f, row, c, k, w0, w1, w2, w3):
    """One row's 4-node weighted sum of field ``k`` from column ``c``."""
    a = w0 * f[row, c, k] + w1 * f[row, c + 1, k]
    return a + (w2 * f[row, c + 2, k] + w3 * f[row, c + 3, k])


@njit(cache=True, fastmath=_FAST)
def tensor_kernel(lat, lon, h, geom, vfields, dfields, rows, land, land_only, index, out, which):
    """Serve the gravity disturbance gradient tensor at the points not yet served.

    The tensor ``T_ij = n_i . Hess(T) . n_j`` (i, j in north, east, down; s^-2). The
    horizontal derivatives come from ``dfields``, the derivatives of the stored vector and of
    ``T_zz`` along the grid's rows and columns *at the nodes*, by 7-point (sixth-order) central
    differences (:func:`gravfg.maps.layer.node_derivatives`), interpolated by the same
    Catmull-Rom weights as the values: the derivative of the Catmull-Rom interpolant itself is
    a 3-point difference at the nodes, 1.9 E off GeographicLib over the Alps at 1' against
    0.05 E for this. In four parts:

    * at the grid height ``h0``: ``d(dg_N)/dx_N``, ``d(dg_E)/dx_E``, ``d(dg_N)/dx_E``,
      ``d(dg_E)/dx_N`` (metres on the grid's surface);
    * carried to ``h`` by a Taylor step in ``z = h0 - h``: the sum ``NN + EE`` with the stored
      ``disturbance_dh`` (Laplace: ``d(NN + EE)/dz = -d(DD)/dz``), the difference ``NN - EE``
      and ``NE`` curl-free (``d(NN)/dz = d2(dg_D)/dx_N2``, ``d(NE)/dz = d2(dg_D)/dx_N dx_E``:
      the Catmull-Rom derivatives of the node derivatives of ``dg_D``); the frame terms of
      the step (``T/R``, < 0.002 E over 300 m) are dropped;
    * ``ND``, ``ED``: horizontal derivatives of ``dg_D`` at ``h`` through the vector's Taylor
      step (:func:`vector_kernel`: ``dg_D(h) = dg_D + dz T_zz - dz^2/2 dT_zz/dh``);
    * ``DD``: the layer's ``disturbance`` at ``h`` (``T_zz + (h - h0) dT_zz/dh``, as
      :func:`layer_kernel` serves it);

    plus the turning of the local frame along the meridian and the parallel, with the vector
    ``dg`` at ``h`` and ``R + h`` (up to 0.2 E on the corridor): ``NN -= dg_D/(R_N+h)``,
    ``EE -= (tan(lat) dg_N + dg_D)/(R_E+h)``, ``NE += tan(lat) dg_E/(R_E+h)``,
    ``ND += dg_N/(R_N+h)``, ``ED += dg_E/(R_E+h)`` (from ``d n_N/dx_N = n_D/(R_N+h)``,
    ``d n_N/dx_E = -tan(lat) n_E/(R_E+h)``, ``d n_E/dx_E = (tan(lat) n_N + n_D)/(R_E+h)``,
    ``d n_D/dx_N = -n_N/(R_N+h)``, ``d n_D/dx_E = -n_E/(R_E+h)``, ``d n_E/dx_N = 0``).

    Parameters
    ----------
    lat, lon, h : ndarray, shape (n,)
        rad, rad, m.
    geom, vfields, rows, land, land_only, index
        As :func:`vector_kernel`.
    dfields : ndarray of float32, shape (nlat, nlon, 8)
        Per grid step (not per metre), at the nodes: d/dy and d/dx of ``dg_north``, of
        ``dg_east``, of ``dg_down`` and of ``T_zz``, in that order (y along the latitude
        axis, x along the longitude axis).
    out : ndarray, shape (7, n)
        NN, EE, DD, NE (from ``d(dg_N)/dx_E``), EN (from ``d(dg_E)/dx_N``), ND, ED, s^-2,
        written for the points served here. NE and EN are the same component estimated from
        the two horizontal components of the vector (they differ by the interpolation error).
    which : ndarray of int64, shape (n,)
        Serving layer per point (-1 = none yet; -2 = covered but outside the height range).
    """
    dlat, dlon, h0 = geom[1], geom[3], geom[4]
    nlat = vfields.shape[0]
    nlon = vfields.shape[1]
    for k in range(lat.size):
        if which[k] >= 0:
            continue
        status, iy, ix, ty, tx, dh = _cell(lat[k], lon[k], h[k], geom, nlat, nlon, land,
                                           land_only)  # fmt: skip
        if status <= 0:
            if status < 0:
                which[k] = -2
            continue
        wx0, wx1, wx2, wx3, dx0, dx1, dx2, dx3 = _catmull_rom(tx)
        wy0, wy1, wy2, wy3, dy0, dy1, dy2, dy3 = _catmull_rom(ty)
        vn = 0.0
        ve = 0.0
        vd = 0.0
        tzz = 0.0
        th = 0.0
        th_y = 0.0
        th_x = 0.0
        nn0 = 0.0
        ne0 = 0.0
        en0 = 0.0
        ee0 = 0.0
        vd_y = 0.0
        vd_x = 0.0
        vd_yy = 0.0
        vd_xx = 0.0
        vd_xy = 0.0
        vd_yx = 0.0
        tzz_y = 0.0
        tzz_x = 0.0
        for a in range(4):
            row = iy - 1 + a
            c = ix - 1
            if a == 0:
                wa, da = wy0, dy0
            elif a == 1:
                wa, da = wy1, dy1
            elif a == 2:
                wa, da = wy2, dy2
            else:
                wa, da = wy3, dy3
            vn += wa * _row(vfields, row, c, 0, wx0, wx1, wx2, wx3)
            ve += wa * _row(vfields, row, c, 1, wx0, wx1, wx2, wx3)
            vd += wa * _row(vfields, row, c, 2, wx0, wx1, wx2, wx3)
            tzz += wa * _row(vfields, row, c, 3, wx0, wx1, wx2, wx3)
            s = _row(vfields, row, c, 4, wx0, wx1, wx2, wx3)
            th += wa * s
            th_y += da * s
            th_x += wa * _row(vfields, row, c, 4, dx0, dx1, dx2, dx3)
            nn0 += wa * _row(dfields, row, c, 0, wx0, wx1, wx2, wx3)
            ne0 += wa * _row(dfields, row, c, 1, wx0, wx1, wx2, wx3)
            en0 += wa * _row(dfields, row, c, 2, wx0, wx1, wx2, wx3)
            ee0 += wa * _row(dfields, row, c, 3, wx0, wx1, wx2, wx3)
            s = _row(dfields, row, c, 4, wx0, wx1, wx2, wx3)
            vd_y += wa * s
            vd_yy += da * s
            vd_yx += wa * _row(dfields, row, c, 4, dx0, dx1, dx2, dx3)
            s = _row(dfields, row, c, 5, wx0, wx1, wx2, wx3)
            vd_x += wa * s
            vd_xy += da * s
            vd_xx += wa * _row(dfields, row, c, 5, dx0, dx1, dx2, dx3)
            tzz_y += wa * _row(dfields, row, c, 6, wx0, wx1, wx2, wx3)
            tzz_x += wa * _row(dfields, row, c, 7, wx0, wx1, wx2, wx3)
        r_n = rows[0, iy] + ty * (rows[0, iy + 1] - rows[0, iy])
        r_e = rows[1, iy] + ty * (rows[1, iy + 1] - rows[1, iy])
        cl = rows[2, iy] + ty * (rows[2, iy + 1] - rows[2, iy])
        tl = math.tan(lat[k])
        # metres per grid step on the grid's surface (h0) and at the point's height (h)
        m_n = 1.0 / (dlat * (r_n + h0))
        m_e = 1.0 / (dlon * (r_e + h0) * cl)
        rn_h = r_n + h[k]
        re_h = r_e + h[k]
        mh_n = 1.0 / (dlat * rn_h)
        mh_e = 1.0 / (dlon * re_h * cl)
        dz = -dh
        hz = 0.5 * dz * dz
        # the vector at h (vector_kernel's Taylor step), for the frame terms
        g_n = vn + dz * (vd_y * m_n + vn / (r_n + h0)) + hz * tzz_y * m_n
        g_e = ve + dz * (vd_x * m_e + ve / (r_e + h0)) + hz * tzz_x * m_e
        g_d = vd + dz * tzz - hz * th
        # height step of the horizontal block: the sum by Laplace, the rest curl-free
        dif_z = vd_yy * m_n * m_n - vd_xx * m_e * m_e
        ne_z = 0.5 * (vd_xy + vd_yx) * m_n * m_e
        out[0, k] = nn0 * m_n + 0.5 * dz * (th + dif_z) - g_d / rn_h
        out[1, k] = ee0 * m_e + 0.5 * dz * (th - dif_z) - (tl * g_n + g_d) / re_h
        out[2, k] = tzz + dh * th
        out[3, k] = ne0 * m_e + dz * ne_z + tl * g_e / re_h
        out[4, k] = en0 * m_n + dz * ne_z
        out[5, k] = (vd_y + dz * tzz_y - hz * th_y) * mh_n + g_n / rn_h
        out[6, k] = (vd_x + dz * tzz_x - hz * th_x) * mh_e + g_e / re_h
        which[k] = index
