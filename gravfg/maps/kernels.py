"""The numba interpolation kernels that serve a grid layer: dg_z/dz and the disturbance vector.

:func:`layer_kernel` serves dg_z/dz (value and horizontal gradient), :func:`vector_kernel` the
gravity disturbance vector ``grad T`` (NED).
"""

from __future__ import annotations

from numba import njit

# ---------------------------------------------------------------------------- numba kernels
_FAST = {"contract", "reassoc", "arcp", "nsz"}  # no 'nnan': NaN inputs must stay NaN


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
    lat0, dlat, lon0, dlon, h0, hr = geom[0], geom[1], geom[2], geom[3], geom[4], geom[5]
    nlat = fields.shape[0]
    nlon = fields.shape[1]
    for k in range(lat.size):
        if which[k] >= 0:
            continue
        fy = (lat[k] - lat0) / dlat
        fx = (lon[k] - lon0) / dlon
        if not (fy >= 1.0 and fy <= nlat - 2 and fx >= 1.0 and fx <= nlon - 2):
            continue
        if land_only:
            if land[int(fy + 0.5), int(fx + 0.5)] == 0:
                continue
        dh = h[k] - h0
        if not abs(dh) <= hr:
            which[k] = -2
            continue
        iy = min(int(fy), nlat - 3)
        ix = min(int(fx), nlon - 3)
        ty = fy - iy
        tx = fx - ix
        # Catmull-Rom weights and their derivatives
        t2 = tx * tx
        t3 = t2 * tx
        wx0 = 0.5 * (-t3 + 2.0 * t2 - tx)
        wx1 = 0.5 * (3.0 * t3 - 5.0 * t2 + 2.0)
        wx2 = 0.5 * (-3.0 * t3 + 4.0 * t2 + tx)
        wx3 = 0.5 * (t3 - t2)
        dx0 = 0.5 * (-3.0 * t2 + 4.0 * tx - 1.0)
        dx1 = 0.5 * (9.0 * t2 - 10.0 * tx)
        dx2 = 0.5 * (-9.0 * t2 + 8.0 * tx + 1.0)
        dx3 = 0.5 * (3.0 * t2 - 2.0 * tx)
        t2 = ty * ty
        t3 = t2 * ty
        wy0 = 0.5 * (-t3 + 2.0 * t2 - ty)
        wy1 = 0.5 * (3.0 * t3 - 5.0 * t2 + 2.0)
        wy2 = 0.5 * (-3.0 * t3 + 4.0 * t2 + ty)
        wy3 = 0.5 * (t3 - t2)
        dy0 = 0.5 * (-3.0 * t2 + 4.0 * ty - 1.0)
        dy1 = 0.5 * (9.0 * t2 - 10.0 * ty)
        dy2 = 0.5 * (-9.0 * t2 + 8.0 * ty + 1.0)
        dy3 = 0.5 * (3.0 * t2 - 2.0 * ty)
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
    lat0, dlat, lon0, dlon, h0, hr = geom[0], geom[1], geom[2], geom[3], geom[4], geom[5]
    nlat = vfields.shape[0]
    nlon = vfields.shape[1]
    for k in range(lat.size):
        if which[k] >= 0:
            continue
        fy = (lat[k] - lat0) / dlat
        fx = (lon[k] - lon0) / dlon
        if not (fy >= 1.0 and fy <= nlat - 2 and fx >= 1.0 and fx <= nlon - 2):
            continue
        if land_only:
            if land[int(fy + 0.5), int(fx + 0.5)] == 0:
                continue
        dh = h[k] - h0
        if not abs(dh) <= hr:
            which[k] = -2
            continue
        iy = min(int(fy), nlat - 3)
        ix = min(int(fx), nlon - 3)
        ty = fy - iy
        tx = fx - ix
        t2 = tx * tx
        t3 = t2 * tx
        wx0 = 0.5 * (-t3 + 2.0 * t2 - tx)
        wx1 = 0.5 * (3.0 * t3 - 5.0 * t2 + 2.0)
        wx2 = 0.5 * (-3.0 * t3 + 4.0 * t2 + tx)
        wx3 = 0.5 * (t3 - t2)
        dx0 = 0.5 * (-3.0 * t2 + 4.0 * tx - 1.0)
        dx1 = 0.5 * (9.0 * t2 - 10.0 * tx)
        dx2 = 0.5 * (-9.0 * t2 + 8.0 * tx + 1.0)
        dx3 = 0.5 * (3.0 * t2 - 2.0 * tx)
        t2 = ty * ty
        t3 = t2 * ty
        wy0 = 0.5 * (-t3 + 2.0 * t2 - ty)
        wy1 = 0.5 * (3.0 * t3 - 5.0 * t2 + 2.0)
        wy2 = 0.5 * (-3.0 * t3 + 4.0 * t2 + ty)
        wy3 = 0.5 * (t3 - t2)
        dy0 = 0.5 * (-3.0 * t2 + 4.0 * ty - 1.0)
        dy1 = 0.5 * (9.0 * t2 - 10.0 * ty)
        dy2 = 0.5 * (-9.0 * t2 + 8.0 * ty + 1.0)
        dy3 = 0.5 * (3.0 * t2 - 2.0 * ty)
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
