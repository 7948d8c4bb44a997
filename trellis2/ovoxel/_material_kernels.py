"""Numba kernels of texture → O-Voxel (voxelisation of PBR materials) and O-Voxel → samples."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ._kernels import _clamp, _lerp, _trunc, _scan_frame

WRAP_REPEAT, WRAP_CLAMP, WRAP_MIRROR = 0, 1, 2
ALPHA_OPAQUE, ALPHA_MASK, ALPHA_BLEND = 0, 1, 2


@njit(cache=True)
def triangle_voxel_pairs(tri, res, vs):
    """Keys ``tri·R³ + voxel`` of every (triangle, voxel) pair the scan-line 4-neighbourhood activates
    (the same voxels :func:`_kernels.scan_crossings` creates), with repeats."""
    cap = 1 << 16
    out = np.empty(cap, dtype=np.int64)
    n = 0
    r3 = np.int64(res) ** 3
    rr = np.int64(res) * np.int64(res)
    vs_d = np.float64(vs)
    rmax = res - 1
    px = np.empty(3)
    py = np.empty(3)
    pz = np.empty(3)
    coord = np.empty(3, dtype=np.int64)
    for f in range(tri.shape[0]):
        for ax2 in range(3):
            ax0 = (ax2 + 1) % 3
            ax1 = (ax2 + 2) % 3
            i0, i1, i2 = _scan_frame(tri, f, ax0, ax1, ax2, px, py, pz)
            start = _clamp(_trunc(py[i0] / vs_d), 0, rmax)
            mid = _clamp(_trunc(py[i1] / vs_d), 0, rmax)
            end = _clamp(_trunc(py[i2] / vs_d), 0, rmax)
            for half in range(2):
                if half == 0:
                    a, b, c = i0, i1, i2
                    r0, r1 = start, mid
                else:
                    a, b, c = i2, i1, i0
                    r0, r1 = mid, end
                for yi in range(r0, r1):
                    y = np.float64(np.float32(yi + 1) * vs)
                    t3x = _lerp(py[a], py[b], y, px[a], px[b])
                    t3z = _lerp(py[a], py[b], y, pz[a], pz[b])
                    t4x = _lerp(py[a], py[c], y, px[a], px[c])
                    t4z = _lerp(py[a], py[c], y, pz[a], pz[c])
                    if t3x > t4x:
                        t3x, t4x = t4x, t3x
                        t3z, t4z = t4z, t3z
                    ls = _clamp(_trunc(t3x / vs_d), 0, rmax)
                    le = _clamp(_trunc(t4x / vs_d), 0, rmax)
                    for xi in range(ls, le):
                        x = np.float64(np.float32(xi + 1) * vs)
                        z = _lerp(t3x, t4x, x, t3z, t4z)
                        zi = _trunc(z / vs_d)
                        if zi < 0 or zi >= res:
                            continue
                        for dx in range(2):
                            for dy in range(2):
                                coord[ax0] = xi + dx
                                coord[ax1] = yi + dy
                                coord[ax2] = zi
                                if n >= out.shape[0]:
                                    grown = np.empty(out.shape[0] * 2, dtype=np.int64)
                                    grown[:n] = out[:n]
                                    out = grown
                                out[n] = f * r3 + coord[0] * rr + coord[1] * res + coord[2]
                                n += 1
    return out[:n]


@njit(cache=True, inline="always")
def _wrap(i, n, mode):
    if mode == WRAP_CLAMP:
        return min(max(i, 0), n - 1)
    if mode == WRAP_MIRROR:
        period = 2 * n
        j = i % period
        if j < 0:
            j += period
        return j if j < n else period - 1 - j
    j = i % n
    if j < 0:
        j += n
    return j


@njit(cache=True)
def _bilinear(tex, off, w, h, ch, u, v, wrap_s, wrap_t, out):
    """Bilinear lookup at ``x = u·W``, ``y = (1−v)·H`` with texel centres at +0.5 (adds into ``out``)."""
    x = u * w - 0.5
    y = (1.0 - v) * h - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    ix = np.int64(x0)
    iy = np.int64(y0)
    for c in range(ch):
        out[c] = 0.0
    for dy in range(2):
        wy = fy if dy else 1.0 - fy
        if wy == 0.0:
            continue
        row = _wrap(iy + dy, h, wrap_t)
        for dx in range(2):
            wx = fx if dx else 1.0 - fx
            if wx == 0.0:
                continue
            col = _wrap(ix + dx, w, wrap_s)
            base = off + (row * w + col) * ch
            for c in range(ch):
                out[c] += wx * wy * tex[base + c]


@njit(cache=True)
def _sample_mip(tex, tex_info, level_info, tid, level, u, v, wrap_s, wrap_t, out, tmp):
    """Trilinear (mip-blended) lookup of texture ``tid``; returns channel values in [0, 255]."""
    first = tex_info[tid, 0]
    nlev = tex_info[tid, 1]
    ch = tex_info[tid, 2]
    if not (level > 0.0) or not np.isfinite(level):     # official: non-finite or <= 0 → base level
        lo, hi, t = 0, 0, 0.0
    elif level >= nlev - 1:
        lo, hi, t = nlev - 1, nlev - 1, 0.0
    else:
        lo = np.int64(np.floor(level))
        hi = min(lo + 1, nlev - 1)
        t = level - lo
    li = first + lo
    _bilinear(tex, level_info[li, 0], level_info[li, 1], level_info[li, 2], ch, u, v, wrap_s, wrap_t, out)
    if hi != lo and t > 0.0:
        lj = first + hi
        _bilinear(tex, level_info[lj, 0], level_info[lj, 1], level_info[lj, 2], ch, u, v, wrap_s, wrap_t, tmp)
        for c in range(ch):
            out[c] = (1.0 - t) * out[c] + t * tmp[c]


@njit(cache=True, parallel=True)
def shade_pairs(seg_start, pair_tri, pair_vox_coord, tri, tri_uv, tri_col, tri_mat, tri_miplen, res, vs,
                mat_f, mat_i, tex, tex_info, level_info):
    """Weighted material average of each voxel over its (triangle, voxel) pairs.

    Pairs are grouped by voxel: those of voxel s are ``seg_start[s]:seg_start[s+1]``. Per pair, the voxel
    centre is projected on the triangle's plane; unclamped barycentrics interpolate UV and vertex colour;
    the weight is ``1 − |plane distance|`` (world units). Returns (S, 6) float64 in [0, 1]:
    base colour RGB, metallic, roughness, alpha.
    """
    ns = seg_start.shape[0] - 1
    out = np.zeros((ns, 6))
    vs_d = np.float64(vs)
    for s in prange(ns):
        acc = np.zeros(6)
        wsum = 0.0
        smp = np.empty(4)
        tmp = np.empty(4)
        for p in range(seg_start[s], seg_start[s + 1]):
            f = pair_tri[p]
            cx = (pair_vox_coord[p, 0] + 0.5) * vs_d
            cy = (pair_vox_coord[p, 1] + 0.5) * vs_d
            cz = (pair_vox_coord[p, 2] + 0.5) * vs_d
            ax, ay, az = np.float64(tri[f, 0, 0]), np.float64(tri[f, 0, 1]), np.float64(tri[f, 0, 2])
            e1x, e1y, e1z = tri[f, 1, 0] - ax, tri[f, 1, 1] - ay, tri[f, 1, 2] - az
            e2x, e2y, e2z = tri[f, 2, 0] - ax, tri[f, 2, 1] - ay, tri[f, 2, 2] - az
            nx = e1y * e2z - e1z * e2y
            ny = e1z * e2x - e1x * e2z
            nz = e1x * e2y - e1y * e2x
            nn = nx * nx + ny * ny + nz * nz
            if nn <= 0.0:
                continue
            qx, qy, qz = cx - ax, cy - ay, cz - az
            dist = (qx * nx + qy * ny + qz * nz) / np.sqrt(nn)
            # barycentrics of the projection (unclamped)
            d00 = e1x * e1x + e1y * e1y + e1z * e1z
            d01 = e1x * e2x + e1y * e2y + e1z * e2z
            d11 = e2x * e2x + e2y * e2y + e2z * e2z
            d20 = qx * e1x + qy * e1y + qz * e1z
            d21 = qx * e2x + qy * e2y + qz * e2z
            den = d00 * d11 - d01 * d01
            b1 = (d11 * d20 - d01 * d21) / den
            b2 = (d00 * d21 - d01 * d20) / den
            b0 = 1.0 - b1 - b2
            w = 1.0 - abs(dist)
            u = b0 * tri_uv[f, 0, 0] + b1 * tri_uv[f, 1, 0] + b2 * tri_uv[f, 2, 0]
            v = b0 * tri_uv[f, 0, 1] + b1 * tri_uv[f, 1, 1] + b2 * tri_uv[f, 2, 1]
            m = tri_mat[f]
            vc0 = (b0 * tri_col[f, 0, 0] + b1 * tri_col[f, 1, 0] + b2 * tri_col[f, 2, 0]) / 255.0
            vc1 = (b0 * tri_col[f, 0, 1] + b1 * tri_col[f, 1, 1] + b2 * tri_col[f, 2, 1]) / 255.0
            vc2 = (b0 * tri_col[f, 0, 2] + b1 * tri_col[f, 1, 2] + b2 * tri_col[f, 2, 2]) / 255.0
            vc3 = (b0 * tri_col[f, 0, 3] + b1 * tri_col[f, 1, 3] + b2 * tri_col[f, 2, 3]) / 255.0
            wrap_s = mat_i[m, 0]
            wrap_t = mat_i[m, 1]
            alpha_mode = mat_i[m, 2]
            bc_tex = mat_i[m, 3]
            mr_tex = mat_i[m, 4]
            r = mat_f[m, 0] * vc0
            g = mat_f[m, 1] * vc1
            b = mat_f[m, 2] * vc2
            a = mat_f[m, 3] * vc3
            if bc_tex >= 0:
                level = np.float64(np.log2(tri_miplen[f] * np.float32(tex_info[bc_tex, 3])))
                _sample_mip(tex, tex_info, level_info, bc_tex, level, u, v, wrap_s, wrap_t, smp, tmp)
                r *= smp[0] / 255.0
                g *= smp[1] / 255.0
                b *= smp[2] / 255.0
                a *= smp[3] / 255.0
            metal = mat_f[m, 4]
            rough = mat_f[m, 5]
            if mr_tex >= 0:
                level = np.float64(np.log2(tri_miplen[f] * np.float32(tex_info[mr_tex, 3])))
                _sample_mip(tex, tex_info, level_info, mr_tex, level, u, v, wrap_s, wrap_t, smp, tmp)
                rough *= smp[1] / 255.0
                metal *= smp[2] / 255.0
            if alpha_mode == ALPHA_OPAQUE:
                a = 1.0
            elif alpha_mode == ALPHA_MASK:
                a = 1.0 if a >= mat_f[m, 6] else 0.0
            acc[0] += w * r
            acc[1] += w * g
            acc[2] += w * b
            acc[3] += w * metal
            acc[4] += w * rough
            acc[5] += w * a
            wsum += w
        if wsum > 0.0:
            for c in range(6):
                out[s, c] = acc[c] / wsum
    return out


@njit(cache=True, parallel=True)
def trilinear_sample(points, sorted_keys, order, feats, res, lo, vs):
    """Trilinear interpolation of voxel features at world points, over existing voxels only, with the
    weights renormalised (0 where no neighbour exists). ``sorted_keys``/``order``: ascending linear keys
    and the feature row of each."""
    n = points.shape[0]
    ch = feats.shape[1]
    out = np.zeros((n, ch))
    nk = sorted_keys.shape[0]
    for p in prange(n):
        q0 = (points[p, 0] - lo[0]) / vs - 0.5
        q1 = (points[p, 1] - lo[1]) / vs - 0.5
        q2 = (points[p, 2] - lo[2]) / vs - 0.5
        b0 = np.int64(np.floor(q0))
        b1 = np.int64(np.floor(q1))
        b2 = np.int64(np.floor(q2))
        wsum = 0.0
        for corner in range(8):
            i = b0 + (corner >> 2)
            j = b1 + ((corner >> 1) & 1)
            k = b2 + (corner & 1)
            if i < 0 or j < 0 or k < 0 or i >= res or j >= res or k >= res:
                continue
            w = (1.0 - abs(q0 - i)) * (1.0 - abs(q1 - j)) * (1.0 - abs(q2 - k))
            if w <= 0.0:
                continue
            key = (i * res + j) * res + k
            pos = np.searchsorted(sorted_keys, key)
            if pos < nk and sorted_keys[pos] == key:
                row = order[pos]
                for c in range(ch):
                    out[p, c] += w * feats[row, c]
                wsum += w
        if wsum > 0.0:
            inv = 1.0 / max(wsum, 1e-12)
            for c in range(ch):
                out[p, c] *= inv
    return out


@njit(cache=True)
def _find_key(sorted_keys, order, key):
    pos = np.searchsorted(sorted_keys, key)
    if pos < sorted_keys.shape[0] and sorted_keys[pos] == key:
        return order[pos]
    return -1


@njit(cache=True, parallel=True)
def trilinear_sample_coherent(points, sorted_keys, order, feats, res, lo, vs, chunk):
    """:func:`trilinear_sample` (same weights, same corner order, so the same floats) for points where
    neighbours tend to share a cell, e.g. the texels of a UV atlas in raster order: each run of ``chunk``
    points keeps the 8 corner rows of the last cell it looked up and only searches on a new cell."""
    n = points.shape[0]
    ch = feats.shape[1]
    out = np.zeros((n, ch))
    nchunks = (n + chunk - 1) // chunk
    for c_i in prange(nchunks):
        rows = np.empty(8, dtype=np.int64)
        cb0 = np.int64(-(1 << 40))
        cb1 = cb0
        cb2 = cb0
        for p in range(c_i * chunk, min(n, (c_i + 1) * chunk)):
            q0 = (points[p, 0] - lo[0]) / vs - 0.5
            q1 = (points[p, 1] - lo[1]) / vs - 0.5
            q2 = (points[p, 2] - lo[2]) / vs - 0.5
            b0 = np.int64(np.floor(q0))
            b1 = np.int64(np.floor(q1))
            b2 = np.int64(np.floor(q2))
            if b0 != cb0 or b1 != cb1 or b2 != cb2:
                cb0, cb1, cb2 = b0, b1, b2
                for corner in range(8):
                    i = b0 + (corner >> 2)
                    j = b1 + ((corner >> 1) & 1)
                    k = b2 + (corner & 1)
                    if i < 0 or j < 0 or k < 0 or i >= res or j >= res or k >= res:
                        rows[corner] = -1
                    else:
                        rows[corner] = _find_key(sorted_keys, order, (i * res + j) * res + k)
            wsum = 0.0
            for corner in range(8):
                row = rows[corner]
                if row < 0:
                    continue
                i = b0 + (corner >> 2)
                j = b1 + ((corner >> 1) & 1)
                k = b2 + (corner & 1)
                w = (1.0 - abs(q0 - i)) * (1.0 - abs(q1 - j)) * (1.0 - abs(q2 - k))
                if w <= 0.0:
                    continue
                for c in range(ch):
                    out[p, c] += w * feats[row, c]
                wsum += w
            if wsum > 0.0:
                inv = 1.0 / max(wsum, 1e-12)
                for c in range(ch):
                    out[p, c] *= inv
    return out
