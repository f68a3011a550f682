"""The numba interpolation kernel that serves a grid layer (value and horizontal gradient)."""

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
