"""Numba kernels of the mesh → O-Voxel conversion.

Everything here works on *validated* inputs (finite float32 coordinates relative to the aabb minimum,
in-range indices): the public wrappers in :mod:`trellis2.ovoxel.convert` check them first, so no kernel can
index out of bounds. Every voxel coordinate a kernel writes is range-checked against the grid before use.

The scan-line, face-box and boundary-DDA kernels reproduce the official converter's arithmetic (float32
inputs, double-precision scan lines, ``int()`` truncation, clamps, closed/strict comparisons) so that the
voxel set, its order and the flags are identical. The quadrics are accumulated as the official code does
them too: float32 4×4 plane and line quadrics in world units relative to the aabb minimum, summed in
float32 in the official order. That is what makes the dual vertices reproducible: where a voxel's
unconstrained minimum leaves the voxel, the official box-constrained choice among nearly equal candidates
is decided by the float32 rounding of these sums (see :func:`solve_dual_vertices`).

Per-voxel arrays are indexed in first-touch order, which is the official output order.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_BIG = 1 << 30



@njit(cache=True, inline="always")
def _trunc(v):
    """C++ ``int(v)`` (truncation toward zero) with saturation instead of undefined behaviour."""
    if v != v:
        return -_BIG
    if v > 1.0e9:
        return _BIG
    if v < -1.0e9:
        return -_BIG
    return int(v)


@njit(cache=True, inline="always")
def _clamp(i, lo, hi):
    if i < lo:
        return lo
    if i > hi:
        return hi
    return i


@njit(cache=True, inline="always")
def _lerp(a, b, t, va, vb):
    if a == b:
        return va
    alpha = (t - a) / (b - a)
    return (1.0 - alpha) * va + alpha * vb


@njit(cache=True, inline="always")
def _slot(key, shift):
    return np.int64((np.uint64(key) * _GOLDEN) >> shift)


# ---------------------------------------------------------------------------------------------------------
# Voxel map: a hash table of 4x4x4 bricks (brick key → brick id) plus a dense (bricks, 64) table of voxel
# indices. Consecutive lookups mostly hit the same or a neighbouring brick, which keeps the working set in
# cache (a flat hash of voxel keys scatters every access). Empty entries are 0 (stored values are +1) so
# the tables come from lazily zeroed memory.
# ---------------------------------------------------------------------------------------------------------
BRICK_SHIFT = 2
BRICK_VOX = 64

# per-voxel accumulator (float32, world units relative to the aabb minimum): 0..9 the upper triangle of the
# 4x4 quadric (q00 q01 q02 q03 q11 q12 q13 q22 q23 q33), 10..12 sum of crossing points, 13 crossing count
ACC_SIZE = 14
ACC_PSUM = 10
ACC_CNT = 13


@njit(cache=True, inline="always")
def _brick_key(x, y, z, nb):
    return ((x >> BRICK_SHIFT) * nb + (y >> BRICK_SHIFT)) * nb + (z >> BRICK_SHIFT)


@njit(cache=True, inline="always")
def _brick_local(x, y, z):
    return ((x & 3) << 4) | ((y & 3) << 2) | (z & 3)


@njit(cache=True)
def map_lookup(bkeys, bvals, bvox, bshift, bmask, nb, x, y, z):
    """Index of voxel (x, y, z) (coordinates in range), or -1 when it is not active."""
    key1 = _brick_key(x, y, z, nb) + 1
    s = _slot(key1, bshift)
    while True:
        k = bkeys[s]
        if k == key1:
            return bvox[bvals[s], _brick_local(x, y, z)] - 1
        if k == 0:
            return -1
        s = (s + 1) & bmask


@njit(cache=True, inline="always")
def _plane_quadric_f32(planes, f, out):
    """The official float32 plane quadric ``[n; d][n; d]ᵀ`` of triangle ``f`` (float32 products: the
    float64 product of two float32 values rounded once) into ``out`` in the accumulator layout."""
    n0 = planes[f, 0]
    n1 = planes[f, 1]
    n2 = planes[f, 2]
    d = planes[f, 3]
    out[0] = np.float32(n0 * n0)
    out[1] = np.float32(n0 * n1)
    out[2] = np.float32(n0 * n2)
    out[3] = np.float32(n0 * d)
    out[4] = np.float32(n1 * n1)
    out[5] = np.float32(n1 * n2)
    out[6] = np.float32(n1 * d)
    out[7] = np.float32(n2 * n2)
    out[8] = np.float32(n2 * d)
    out[9] = np.float32(d * d)


@njit(cache=True, inline="always")
def _scan_frame(tri, f, ax0, ax1, ax2, px, py, pz):
    """Triangle ``f`` in the scan frame of lattice axis ``ax2`` (columns ``ax0``, rows ``ax1``, depth
    ``ax2``) into ``px/py/pz``, and its vertex order by row coordinate: a stable insertion sort of 3, as
    the official ``std::sort``, so ties pick the same rows (shared by every scan-line kernel)."""
    for k in range(3):
        px[k] = np.float64(tri[f, k, ax0])
        py[k] = np.float64(tri[f, k, ax1])
        pz[k] = np.float64(tri[f, k, ax2])
    i0, i1, i2 = 0, 1, 2
    if py[i1] < py[i0]:
        i0, i1 = i1, i0
    if py[2] < py[i1]:
        if py[2] < py[i0]:
            i0, i1, i2 = 2, i0, i1
        else:
            i1, i2 = 2, i1
    return i0, i1, i2


@njit(cache=True)
def scan_crossings(tri, planes, res, vs, keys, acc, flags, bkeys, bvals, bvox, x_lo=0, x_hi=-1, stamps=None):
    """Scan-line crossings of every triangle with the three families of interior lattice lines.

    ``tri``: (F, 3, 3) float32 vertex positions relative to the aabb minimum. ``planes``: (F, 4) float64
    copies of the float32 unit normal and offset of each triangle's plane (``n·x + d = 0``, world units
    relative to the aabb minimum). ``vs``: float32 voxel size.
    Output buffers (zero-filled, allocated by the caller): ``keys`` (cap,) int64 linear keys ``x·R²+y·R+z``,
    ``acc`` (cap, ACC_SIZE) float32, ``flags`` (cap,) uint8 (bit a: the axis-a edge at the max corner is
    crossed), and the voxel map ``bkeys``/``bvals`` (power-of-two brick hash table) and ``bvox`` (bricks,
    64). Voxels are numbered in first-touch order.

    Returns ``(n_voxels, n_bricks)``, or ``(-1, -1)`` if a buffer was too small (the caller retries with
    larger buffers; the hot loop never reallocates).

    Only voxels with ``x_lo <= x < x_hi`` are created (default: all), so disjoint x-slabs can be scanned in
    parallel; each voxel still sees its crossings in the serial order, so its sums are bitwise those of a
    serial run. With ``stamps`` given, ``stamps[v]`` receives the position of the voxel's first touch in
    the serial touch order (triangle, axis, half, row, column, dx, dy), from which the slabs' voxel lists
    merge back into the serial first-touch order (:func:`merge_slabs`).
    """
    if x_hi < 0:
        x_hi = res
    record = stamps is not None
    inv_vs_f = np.float32(1.0) / vs
    nb = (res + 3) >> BRICK_SHIFT
    vcap = keys.shape[0]
    bcap = bvox.shape[0]
    bsize = bkeys.shape[0]
    bits = 0
    while (1 << bits) < bsize:
        bits += 1
    bshift = np.uint64(64 - bits)
    bmask = bsize - 1
    if 2 * bcap > bsize:
        return -1, -1
    n = 0
    nbricks = 0
    last_bk = -1
    last_b = -1

    rr = np.int64(res) * np.int64(res)
    vs_d = np.float64(vs)
    rmax = res - 1
    py = np.empty(3, dtype=np.float64)
    px = np.empty(3, dtype=np.float64)
    pz = np.empty(3, dtype=np.float64)
    order = np.empty(3, dtype=np.int64)
    coord = np.empty(3, dtype=np.int64)
    wpt = np.empty(3, dtype=np.float32)
    q = np.empty(10, dtype=np.float32)

    for f in range(tri.shape[0]):
        # touched voxels have x within one voxel of the triangle's x-extent: skip triangles off the slab
        tx_lo = min(tri[f, 0, 0], min(tri[f, 1, 0], tri[f, 2, 0])) * inv_vs_f
        tx_hi = max(tri[f, 0, 0], max(tri[f, 1, 0], tri[f, 2, 0])) * inv_vs_f
        if tx_hi < x_lo - 2 or tx_lo > x_hi + 1:
            continue
        _plane_quadric_f32(planes, f, q)
        for ax2 in range(3):
            ax0 = (ax2 + 1) % 3
            ax1 = (ax2 + 2) % 3
            i0, i1, i2 = _scan_frame(tri, f, ax0, ax1, ax2, px, py, pz)
            order[0] = i0
            order[1] = i1
            order[2] = i2
            start = _clamp(_trunc(py[i0] / vs_d), 0, rmax)
            mid = _clamp(_trunc(py[i1] / vs_d), 0, rmax)
            end = _clamp(_trunc(py[i2] / vs_d), 0, rmax)
            for half in range(2):
                if half == 0:
                    a, b, c = order[0], order[1], order[2]
                    r0, r1 = start, mid
                else:
                    a, b, c = order[2], order[1], order[0]
                    r0, r1 = mid, end
                if ax1 == 0:   # rows run along x: only rows whose voxels (yi, yi+1) meet the slab
                    r0 = max(r0, x_lo - 1)
                    r1 = min(r1, x_hi)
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
                    if ax0 == 0:   # columns run along x
                        ls = max(ls, x_lo - 1)
                        le = min(le, x_hi)
                    for xi in range(ls, le):
                        x = np.float64(np.float32(xi + 1) * vs)
                        z = _lerp(t3x, t4x, x, t3z, t4z)
                        zi = _trunc(z / vs_d)
                        if zi < 0 or zi >= res:
                            continue
                        if ax2 == 0 and (zi < x_lo or zi >= x_hi):
                            continue
                        wpt[ax0] = np.float32(x)
                        wpt[ax1] = np.float32(y)
                        wpt[ax2] = np.float32(z)
                        for dx in range(2):
                            for dy in range(2):
                                coord[ax0] = xi + dx
                                coord[ax1] = yi + dy
                                coord[ax2] = zi
                                cx = coord[0]
                                if cx < x_lo or cx >= x_hi:
                                    continue
                                cy = coord[1]
                                cz = coord[2]
                                bk = _brick_key(cx, cy, cz, nb)
                                if bk == last_bk:
                                    bi = last_b
                                else:
                                    key1 = bk + 1
                                    s = _slot(key1, bshift)
                                    while bkeys[s] != key1 and bkeys[s] != 0:
                                        s = (s + 1) & bmask
                                    if bkeys[s] == 0:
                                        if nbricks >= bcap:
                                            return -1, -1
                                        bkeys[s] = key1
                                        bvals[s] = nbricks
                                        bi = nbricks
                                        nbricks += 1
                                    else:
                                        bi = bvals[s]
                                    last_bk = bk
                                    last_b = bi
                                loc = _brick_local(cx, cy, cz)
                                v = bvox[bi, loc] - 1
                                if v < 0:
                                    if n >= vcap:
                                        return -1, -1
                                    v = n
                                    bvox[bi, loc] = n + 1
                                    keys[n] = cx * rr + cy * res + cz
                                    if record:
                                        stamps[n] = (((((f * 3 + ax2) * 2 + half) * res + yi) * res + xi) * 4
                                                     + dx * 2 + dy)
                                    n += 1
                                for k in range(10):
                                    acc[v, k] += q[k]
                                acc[v, ACC_PSUM] += wpt[0]
                                acc[v, ACC_PSUM + 1] += wpt[1]
                                acc[v, ACC_PSUM + 2] += wpt[2]
                                acc[v, ACC_CNT] += np.float32(1.0)
                                if dx == 0 and dy == 0:
                                    flags[v] |= np.uint8(1 << ax2)
    return n, nbricks


@njit(cache=True, inline="always")
def _dot3(a0, a1, a2, b0, b1, b2):
    # Eigen's unrolled reduction order for 3-vectors: a0*b0 + (a1*b1 + a2*b2)
    return a0 * b0 + (a1 * b1 + a2 * b2)


@njit(cache=True)
def _edge_setup(out, o, na, nb, va, vb, vsa, vsb):
    zero = np.float32(0.0)
    out[o] = na
    out[o + 1] = nb
    ma = na if na > zero else zero
    mb = nb if nb > zero else zero
    out[o + 2] = -(na * va + nb * vb) + (ma * vsa + mb * vsb)


@njit(cache=True)
def _face_term_slab(tri, normals, planes, res, vs, bkeys, bvals, bshift, bmask, bvox, nb, acc, x_lo, x_hi):
    """Add each triangle's plane quadric to every active voxel it overlaps.

    The overlap test is the official conservative triangle/box test (plane through the box, then the
    three edge tests in each of the XY, YZ and ZX projections, box min corner ``p = vs·idx``), evaluated
    in float32 exactly as there. Candidates are enumerated per column along the dominant normal axis
    (only the few voxels the plane can cross) instead of the whole bounding box; the test decides.
    Only voxels with ``x_lo <= x < x_hi`` are touched, so disjoint slabs can run in parallel.
    """
    zero = np.float32(0.0)
    one = np.float32(1.0)
    c = np.empty(3, dtype=np.float32)
    lo = np.empty(3, dtype=np.int64)
    hi = np.empty(3, dtype=np.int64)
    e = np.empty((3, 3), dtype=np.float32)
    cst = np.empty(27, dtype=np.float32)
    idx = np.empty(3, dtype=np.int64)
    nf = np.empty(3, dtype=np.float64)
    q = np.empty(10, dtype=np.float32)
    for f in range(tri.shape[0]):
        n0 = normals[f, 0]
        n1 = normals[f, 1]
        n2 = normals[f, 2]
        if n0 == zero and n1 == zero and n2 == zero:
            continue  # degenerate triangle: its quadric is zero
        for a in range(3):
            e[0, a] = tri[f, 1, a] - tri[f, 0, a]
            e[1, a] = tri[f, 2, a] - tri[f, 1, a]
            e[2, a] = tri[f, 0, a] - tri[f, 2, a]
        for a in range(3):
            mn = min(tri[f, 0, a], min(tri[f, 1, a], tri[f, 2, a])) / vs
            mx = max(tri[f, 0, a], max(tri[f, 1, a], tri[f, 2, a])) / vs + one
            lo[a] = max(_trunc(mn), 0)
            hi[a] = min(_trunc(mx), res)
        lo[0] = max(lo[0], x_lo)
        hi[0] = min(hi[0], x_hi)
        if lo[0] >= hi[0]:
            continue
        c[0] = vs if n0 > zero else zero
        c[1] = vs if n1 > zero else zero
        c[2] = vs if n2 > zero else zero
        v0x = tri[f, 0, 0]
        v0y = tri[f, 0, 1]
        v0z = tri[f, 0, 2]
        d1 = _dot3(n0, n1, n2, c[0] - v0x, c[1] - v0y, c[2] - v0z)
        d2 = _dot3(n0, n1, n2, (vs - c[0]) - v0x, (vs - c[1]) - v0y, (vs - c[2]) - v0z)
        mul_xy = np.float32(-1.0) if n2 < zero else one
        mul_yz = np.float32(-1.0) if n0 < zero else one
        mul_zx = np.float32(-1.0) if n1 < zero else one
        for k in range(3):  # edge k starts at vertex k
            vx = tri[f, k, 0]
            vy = tri[f, k, 1]
            vz = tri[f, k, 2]
            _edge_setup(cst, 9 * k + 0, -mul_xy * e[k, 1], mul_xy * e[k, 0], vx, vy, vs, vs)
            _edge_setup(cst, 9 * k + 3, -mul_yz * e[k, 2], mul_yz * e[k, 1], vy, vz, vs, vs)
            _edge_setup(cst, 9 * k + 6, -mul_zx * e[k, 0], mul_zx * e[k, 2], vz, vx, vs, vs)

        an0, an1, an2 = abs(n0), abs(n1), abs(n2)
        if an0 >= an1 and an0 >= an2:
            ak = 0
        elif an1 >= an2:
            ak = 1
        else:
            ak = 2
        ai = (ak + 1) % 3
        aj = (ak + 2) % 3
        nf[0] = n0
        nf[1] = n1
        nf[2] = n2
        vs_d = np.float64(vs)
        nk_vs = nf[ak] * vs_d
        plo = min(-np.float64(d1), -np.float64(d2))
        phi = max(-np.float64(d1), -np.float64(d2))
        _plane_quadric_f32(planes, f, q)
        for ii in range(lo[ai], hi[ai]):
            for jj in range(lo[aj], hi[aj]):
                sfix = nf[ai] * (ii * vs_d) + nf[aj] * (jj * vs_d)
                ka = (plo - sfix) / nk_vs
                kb = (phi - sfix) / nk_vs
                if ka > kb:
                    ka, kb = kb, ka
                k0 = max(lo[ak], _trunc(np.floor(ka)) - 1)
                k1 = min(hi[ak], _trunc(np.ceil(kb)) + 2)
                for kk in range(k0, k1):
                    idx[ai] = ii
                    idx[aj] = jj
                    idx[ak] = kk
                    p0 = np.float32(idx[0]) * vs
                    p1 = np.float32(idx[1]) * vs
                    p2 = np.float32(idx[2]) * vs
                    ndp = _dot3(n0, n1, n2, p0, p1, p2)
                    if (ndp + d1) * (ndp + d2) > zero:
                        continue
                    ok = True
                    for ed in range(3):
                        o = 9 * ed
                        if cst[o] * p0 + cst[o + 1] * p1 + cst[o + 2] < zero:
                            ok = False
                            break
                        if cst[o + 3] * p1 + cst[o + 4] * p2 + cst[o + 5] < zero:
                            ok = False
                            break
                        if cst[o + 6] * p2 + cst[o + 7] * p0 + cst[o + 8] < zero:
                            ok = False
                            break
                    if not ok:
                        continue
                    v = map_lookup(bkeys, bvals, bvox, bshift, bmask, nb, idx[0], idx[1], idx[2])
                    if v >= 0:
                        for k in range(10):
                            acc[v, k] += q[k]


@njit(cache=True, parallel=True)
def face_term(tri, normals, planes, res, vs, bkeys, bvals, bshift, bmask, bvox, nb, acc, slab_bounds):
    """:func:`_face_term_slab` over the x-slabs ``slab_bounds[s]:slab_bounds[s+1]`` in parallel (each voxel
    belongs to one slab, so no two threads write the same accumulator; the summation order per voxel is
    the triangle order, as in a serial run)."""
    for s in prange(slab_bounds.shape[0] - 1):
        _face_term_slab(tri, normals, planes, res, vs, bkeys, bvals, bshift, bmask, bvox, nb, acc,
                        slab_bounds[s], slab_bounds[s + 1])


@njit(cache=True)
def _line_quadric_f32(d, v0x, v0y, v0z, w, a, out):
    """The official float32 line quadric of a boundary segment, times ``w`` (float32), into ``out`` in the
    accumulator layout: ``A = I − float(d dᵀ)``, ``b = −A v0``, ``c = v0ᵀ A v0`` with Eigen's evaluation
    order for fixed-size 3-vectors (``x0 + (x1 + x2)``)."""
    one = np.float32(1.0)
    zero = np.float32(0.0)
    for r in range(3):
        for cc in range(3):
            a[r, cc] = (one if r == cc else zero) - np.float32(d[r] * d[cc])
    b0 = -(a[0, 0] * v0x + (a[0, 1] * v0y + a[0, 2] * v0z))
    b1 = -(a[1, 0] * v0x + (a[1, 1] * v0y + a[1, 2] * v0z))
    b2 = -(a[2, 0] * v0x + (a[2, 1] * v0y + a[2, 2] * v0z))
    r0 = v0x * a[0, 0] + (v0y * a[1, 0] + v0z * a[2, 0])
    r1 = v0x * a[0, 1] + (v0y * a[1, 1] + v0z * a[2, 1])
    r2 = v0x * a[0, 2] + (v0y * a[1, 2] + v0z * a[2, 2])
    c = r0 * v0x + (r1 * v0y + r2 * v0z)
    out[0] = w * a[0, 0]
    out[1] = w * a[0, 1]
    out[2] = w * a[0, 2]
    out[3] = w * b0
    out[4] = w * a[1, 1]
    out[5] = w * a[1, 2]
    out[6] = w * b1
    out[7] = w * a[2, 2]
    out[8] = w * b2
    out[9] = w * c


@njit(cache=True)
def boundary_term(seg, weight, res, vs, bkeys, bvals, bshift, bmask, bvox, nb, acc):
    """Add ``weight`` (float32) × the squared-distance quadric of each boundary segment's line to the voxels
    it passes through.

    ``seg``: (S, 2, 3) float32 endpoints relative to the aabb minimum. The voxel walk is the official 3-D
    DDA from the first endpoint (same float32/double mix, same tie-breaking, same stop test).
    """
    inf = np.inf
    cur = np.empty(3, dtype=np.int64)
    step = np.empty(3, dtype=np.int64)
    tmax = np.empty(3, dtype=np.float64)
    tdelta = np.empty(3, dtype=np.float64)
    d = np.empty(3, dtype=np.float64)
    a32 = np.empty((3, 3), dtype=np.float32)
    q32 = np.empty(10, dtype=np.float32)
    vs_d = np.float64(vs)
    for si in range(seg.shape[0]):
        for k in range(3):
            d[k] = np.float64(seg[si, 1, k] - seg[si, 0, k])
        # Eigen's vectorised double reduction order for a 3-vector: (d0² + d1²) + d2²
        length = np.sqrt((d[0] * d[0] + d[1] * d[1]) + d[2] * d[2])
        if length < 1e-6:
            continue
        for k in range(3):
            d[k] /= length
        _line_quadric_f32(d, seg[si, 0, 0], seg[si, 0, 1], seg[si, 0, 2], np.float32(weight), a32, q32)
        for k in range(3):
            cur[k] = _trunc(np.floor(seg[si, 0, k] / vs))
            step[k] = 1 if d[k] > 0.0 else -1
            if d[k] == 0.0:
                tmax[k] = inf
                tdelta[k] = inf
            else:
                border = vs * np.float32(cur[k] + (1 if step[k] > 0 else 0))
                tmax[k] = np.float64(border - seg[si, 0, k]) / d[k]
                tdelta[k] = vs_d / abs(d[k])
        while True:
            if (0 <= cur[0] < res) and (0 <= cur[1] < res) and (0 <= cur[2] < res):
                v = map_lookup(bkeys, bvals, bvox, bshift, bmask, nb, cur[0], cur[1], cur[2])
                if v >= 0:
                    for k in range(10):
                        acc[v, k] += q32[k]
            if tmax[0] < tmax[1]:
                ax = 0 if tmax[0] < tmax[2] else 2
            else:
                ax = 1 if tmax[1] < tmax[2] else 2
            if tmax[ax] > length:
                break
            cur[ax] += step[ax]
            tmax[ax] += tdelta[ax]


# ---------------------------------------------------------------------------------------------------------
# x-slab parallel pipeline: every slab owns the voxels with x in [bounds[s], bounds[s+1]) and its own map
# ---------------------------------------------------------------------------------------------------------
@njit(cache=True, parallel=True)
def scan_slabs(tri, planes, res, vs, bounds, keys, acc, flags, stamps, bkeys, bvals, bvox):
    """:func:`scan_crossings` of every slab in parallel into its row of the (S, ...) buffers. Returns the
    voxel count of each slab (-1 where a buffer was too small)."""
    ns = bounds.shape[0] - 1
    counts = np.zeros(ns, dtype=np.int64)
    for s in prange(ns):
        n, _ = scan_crossings(tri, planes, res, vs, keys[s], acc[s], flags[s], bkeys[s], bvals[s], bvox[s],
                              bounds[s], bounds[s + 1], stamps[s])
        counts[s] = n
    return counts


@njit(cache=True, parallel=True)
def face_slabs(tri, normals, planes, res, vs, bounds, bkeys, bvals, bshift, bmask, bvox, nb, acc):
    for s in prange(bounds.shape[0] - 1):
        _face_term_slab(tri, normals, planes, res, vs, bkeys[s], bvals[s], bshift, bmask, bvox[s], nb, acc[s],
                        bounds[s], bounds[s + 1])


@njit(cache=True, parallel=True)
def boundary_slabs(seg, weight, res, vs, bounds, bkeys, bvals, bshift, bmask, bvox, nb, acc):
    # each slab walks every segment; voxels of other slabs are absent from its map, so they are skipped
    for s in prange(bounds.shape[0] - 1):
        boundary_term(seg, weight, res, vs, bkeys[s], bvals[s], bshift, bmask, bvox[s], nb, acc[s])


@njit(cache=True)
def merge_slabs(counts, stamps, keys, flags, dv):
    """Concatenate the slabs' voxels in serial first-touch order (k-way merge by first-touch stamp)."""
    ns = counts.shape[0]
    total = 0
    for s in range(ns):
        total += counts[s]
    okeys = np.empty(total, dtype=np.int64)
    oflags = np.empty(total, dtype=np.uint8)
    odv = np.empty((total, 3), dtype=np.float32)
    head = np.zeros(ns, dtype=np.int64)
    for i in range(total):
        best = -1
        best_stamp = 0
        for s in range(ns):
            if head[s] < counts[s]:
                st = stamps[s, head[s]]
                if best < 0 or st < best_stamp:
                    best = s
                    best_stamp = st
        h = head[best]
        okeys[i] = keys[best, h]
        oflags[i] = flags[best, h]
        odv[i, 0] = dv[best, h, 0]
        odv[i, 1] = dv[best, h, 1]
        odv[i, 2] = dv[best, h, 2]
        head[best] = h + 1
    return okeys, oflags, odv


# ---------------------------------------------------------------------------------------------------------
# Official float32 solve (emulate_official_precision): Eigen's ColPivHouseholderQR on the float32 world-frame
# 4x4 quadric, then the official 6 + 12 + 8 candidate enumeration with float32 energies. Many voxels whose
# unconstrained minimum leaves the box have candidates whose energies differ by less than the float32
# rounding of ``pᵀQp`` (O(1) terms cancelling to O(vs²)), so the official choice among them is decided by
# rounding: only the same float32 operations in the same order reproduce it.
# ---------------------------------------------------------------------------------------------------------
_F32_EPS = np.float32(1.1920929e-07)
_F32_TINY = np.float32(1.1754944e-38)


@njit(cache=True, inline="always")
def _sqnorm_fixed(a, k, n):
    # squared norm of a fixed-size column of n <= 3 floats: Eigen unrolls it as x0 + (x1 + x2)
    if n == 1:
        return a[0, k] * a[0, k]
    if n == 2:
        return a[0, k] * a[0, k] + a[1, k] * a[1, k]
    return a[0, k] * a[0, k] + (a[1, k] * a[1, k] + a[2, k] * a[2, k])


@njit(cache=True, inline="always")
def _cpqr_decompose(a, n, hc, perm, nd, nu, trans):
    """In-place ColPivHouseholderQR of the n×n (n <= 3) float32 block ``a`` as Eigen computes it (column
    norms, pivoting on the largest updated norm, Householder reflectors, norm downdating). Returns the
    number of non-zero pivots."""
    one = np.float32(1.0)
    zero = np.float32(0.0)
    for k in range(n):
        nd[k] = np.sqrt(_sqnorm_fixed(a, k, n))
        nu[k] = nd[k]
    mx = nu[0]
    for k in range(1, n):
        if nu[k] > mx:
            mx = nu[k]
    t = mx * _F32_EPS
    thr = t * t / np.float32(n)
    ndt = np.sqrt(_F32_EPS)
    nz = n
    for k in range(n):
        bi = k
        bv = nu[k]
        for j in range(k + 1, n):
            if nu[j] > bv:
                bi = j
                bv = nu[j]
        if nz == n and bv * bv < thr * np.float32(n - k):
            nz = k
        trans[k] = bi
        if bi != k:
            for r in range(n):
                tmp = a[r, k]
                a[r, k] = a[r, bi]
                a[r, bi] = tmp
            tmp = nu[k]
            nu[k] = nu[bi]
            nu[bi] = tmp
            tmp = nd[k]
            nd[k] = nd[bi]
            nd[bi] = tmp
        c0 = a[k, k]
        tsq = zero
        if k + 1 < n:
            tsq = a[k + 1, k] * a[k + 1, k]
            for i in range(k + 2, n):
                tsq = tsq + a[i, k] * a[i, k]
        if tsq <= _F32_TINY:
            tau = zero
            beta = c0
            for i in range(k + 1, n):
                a[i, k] = zero
        else:
            beta = np.sqrt(c0 * c0 + tsq)
            if c0 >= zero:
                beta = -beta
            den = c0 - beta
            for i in range(k + 1, n):
                a[i, k] = a[i, k] / den
            tau = (beta - c0) / beta
        a[k, k] = beta
        hc[k] = tau
        if n - k > 1 and tau != zero:
            for j in range(k + 1, n):
                tmp = a[k + 1, k] * a[k + 1, j]
                for i in range(k + 2, n):
                    tmp = tmp + a[i, k] * a[i, j]
                tmp = tmp + a[k, j]
                a[k, j] = a[k, j] - tau * tmp
                for i in range(k + 1, n):
                    a[i, j] = a[i, j] - tmp * (tau * a[i, k])
        for j in range(k + 1, n):
            if nu[j] != zero:
                temp = abs(a[k, j]) / nu[j]
                temp = (one + temp) * (one - temp)
                if temp < zero:
                    temp = zero
                ratio = nu[j] / nd[j]
                temp2 = temp * (ratio * ratio)
                if temp2 <= ndt:
                    s = zero
                    if k + 1 < n:
                        s = a[k + 1, j] * a[k + 1, j]
                        for i in range(k + 2, n):
                            s = s + a[i, j] * a[i, j]
                    nd[j] = np.sqrt(s)
                    nu[j] = nd[j]
                else:
                    nu[j] = nu[j] * np.sqrt(temp)
    for k in range(n):
        perm[k] = k
    for k in range(n):
        tmpi = perm[k]
        perm[k] = perm[trans[k]]
        perm[trans[k]] = tmpi
    return nz


@njit(cache=True, inline="always")
def _cpqr_solve(a, n, hc, perm, nz, rhs, c, x):
    """x = solve(rhs) with a decomposition from :func:`_cpqr_decompose` (Eigen's order of operations)."""
    zero = np.float32(0.0)
    one = np.float32(1.0)
    if nz == 0:
        for i in range(n):
            x[i] = zero
        return
    for i in range(n):
        c[i] = rhs[i]
    for k in range(nz):
        tau = hc[k]
        if n - k == 1:
            c[k] = c[k] * (one - tau)
        elif tau != zero:
            tmp = a[k + 1, k] * c[k + 1]
            for i in range(k + 2, n):
                tmp = tmp + a[i, k] * c[i]
            tmp = tmp + c[k]
            c[k] = c[k] - tau * tmp
            for i in range(k + 1, n):
                c[i] = c[i] - tmp * (tau * a[i, k])
    for i in range(nz - 1, -1, -1):
        if c[i] != zero:
            c[i] = c[i] / a[i, i]
            for s in range(i):
                c[s] = c[s] - c[i] * a[s, i]
    for i in range(nz):
        x[perm[i]] = c[i]
    for i in range(nz, n):
        x[perm[i]] = zero


@njit(cache=True, inline="always")
def _energy_f32(q, p0, p1, p2):
    """pᵀQp (p = (p0, p1, p2, 1)) in float32 as Eigen evaluates ``p.transpose() * Q * p`` for a Vector4f:
    each (pᵀQ)_j as one 4-float packet reduced ((x0 + x2) + (x1 + x3)), then (t0 + t1) + (t2 + t3)."""
    one = np.float32(1.0)
    r0 = (p0 * q[0, 0] + p2 * q[2, 0]) + (p1 * q[1, 0] + one * q[3, 0])
    r1 = (p0 * q[0, 1] + p2 * q[2, 1]) + (p1 * q[1, 1] + one * q[3, 1])
    r2 = (p0 * q[0, 2] + p2 * q[2, 2]) + (p1 * q[1, 2] + one * q[3, 2])
    r3 = (p0 * q[0, 3] + p2 * q[2, 3]) + (p1 * q[1, 3] + one * q[3, 3])
    return (r0 * p0 + r1 * p1) + (r2 * p2 + r3 * one)


@njit(cache=True, inline="always")
def _solve_official_one(q, lo, hi, out, a, hc, perm, nd, nu, trans, rhs, c, x, pp):
    """Official dual vertex (world units relative to the aabb minimum) of the float32 quadric ``q`` (4×4,
    regularisation included) in the box [lo, hi]."""
    for r in range(3):
        for cc in range(3):
            a[r, cc] = q[r, cc]
        rhs[r] = -q[r, 3]
    nz = _cpqr_decompose(a, 3, hc, perm, nd, nu, trans)
    _cpqr_solve(a, 3, hc, perm, nz, rhs, c, x)
    v0, v1, v2 = x[0], x[1], x[2]
    if (v0 >= lo[0] and v0 <= hi[0] and v1 >= lo[1] and v1 <= hi[1] and v2 >= lo[2] and v2 <= hi[2]):
        out[0] = v0
        out[1] = v1
        out[2] = v2
        return
    best = np.float32(np.inf)
    for fa in range(3):          # one coordinate on a face of the box, the other two solved (2×2 QR)
        a1 = (fa + 1) % 3
        a2 = (fa + 2) % 3
        a[0, 0] = q[a1, a1]
        a[0, 1] = q[a1, a2]
        a[1, 0] = q[a2, a1]
        a[1, 1] = q[a2, a2]
        nz2 = _cpqr_decompose(a, 2, hc, perm, nd, nu, trans)
        for side in range(2):
            bound = lo[fa] if side == 0 else hi[fa]
            rhs[0] = -(q[a1, fa] * bound) + -q[a1, 3]
            rhs[1] = -(q[a2, fa] * bound) + -q[a2, 3]
            _cpqr_solve(a, 2, hc, perm, nz2, rhs, c, x)
            if x[0] >= lo[a1] and x[0] <= hi[a1] and x[1] >= lo[a2] and x[1] <= hi[a2]:
                pp[fa] = bound
                pp[a1] = x[0]
                pp[a2] = x[1]
                err = _energy_f32(q, pp[0], pp[1], pp[2])
                if err < best:
                    best = err
                    out[0] = pp[0]
                    out[1] = pp[1]
                    out[2] = pp[2]
    for fr in range(3):          # two coordinates on the box, one solved
        a1 = (fr + 1) % 3
        a2 = (fr + 2) % 3
        aa = q[fr, fr]
        for t1 in range(2):
            for t2 in range(2):
                q1 = lo[a1] if t1 == 0 else hi[a1]
                q2 = hi[a2] if t2 == 1 else lo[a2]
                xv = -(q[fr, a1] * q1 + (q[fr, a2] * q2 + q[fr, 3])) / aa
                if xv >= lo[fr] and xv <= hi[fr]:
                    pp[fr] = xv
                    pp[a1] = q1
                    pp[a2] = q2
                    err = _energy_f32(q, pp[0], pp[1], pp[2])
                    if err < best:
                        best = err
                        out[0] = pp[0]
                        out[1] = pp[1]
                        out[2] = pp[2]
    for cx in range(2):          # corners (the official loop starts at the max corner)
        for cy in range(2):
            for cz in range(2):
                p0 = lo[0] if cx else hi[0]
                p1 = lo[1] if cy else hi[1]
                p2 = lo[2] if cz else hi[2]
                err = _energy_f32(q, p0, p1, p2)
                if err < best:
                    best = err
                    out[0] = p0
                    out[1] = p1
                    out[2] = p2


# Interior solutions closer than this (in voxels) to a face of the voxel go through the official float32
# path in the default mode: there the official unconstrained solve may land on either side of the face.
_FACE_MARGIN = 1e-3


@njit(cache=True)
def _solve_range(acc, keys, res, vs, reg_weight, exact, out, lo_i, hi_i):
    """Dual vertices (voxel-local units) of voxels ``lo_i:hi_i``; see :func:`solve_dual_vertices`."""
    q = np.empty((4, 4), dtype=np.float32)
    a = np.empty((3, 3), dtype=np.float32)
    hc = np.empty(3, dtype=np.float32)
    perm = np.empty(3, dtype=np.int64)
    trans = np.empty(3, dtype=np.int64)
    nd = np.empty(3, dtype=np.float32)
    nu = np.empty(3, dtype=np.float32)
    rhs = np.empty(3, dtype=np.float32)
    c = np.empty(3, dtype=np.float32)
    x = np.empty(3, dtype=np.float32)
    lo = np.empty(3, dtype=np.float32)
    hi = np.empty(3, dtype=np.float32)
    v = np.empty(3, dtype=np.float32)
    pp = np.empty(3, dtype=np.float32)
    coord = np.empty(3, dtype=np.int64)
    rw = np.float32(reg_weight)
    rr = np.int64(res) * np.int64(res)
    vs_d = np.float64(vs)
    for i in range(lo_i, hi_i):
        q[0, 0] = acc[i, 0]
        q[0, 1] = acc[i, 1]
        q[0, 2] = acc[i, 2]
        q[0, 3] = acc[i, 3]
        q[1, 1] = acc[i, 4]
        q[1, 2] = acc[i, 5]
        q[1, 3] = acc[i, 6]
        q[2, 2] = acc[i, 7]
        q[2, 3] = acc[i, 8]
        q[3, 3] = acc[i, 9]
        if rw > np.float32(0.0):    # official: Q += (rw·cnt)·[[I, −m], [−mᵀ, mᵀm]], m = mean crossing point
            cnt = acc[i, ACC_CNT]
            m0 = acc[i, ACC_PSUM] / cnt
            m1 = acc[i, ACC_PSUM + 1] / cnt
            m2 = acc[i, ACC_PSUM + 2] / cnt
            sw = rw * cnt
            q[0, 0] = q[0, 0] + sw
            q[1, 1] = q[1, 1] + sw
            q[2, 2] = q[2, 2] + sw
            q[0, 3] = q[0, 3] + sw * (-m0)
            q[1, 3] = q[1, 3] + sw * (-m1)
            q[2, 3] = q[2, 3] + sw * (-m2)
            q[3, 3] = q[3, 3] + sw * (m0 * m0 + (m1 * m1 + m2 * m2))
        for r in range(4):
            for cc in range(r):
                q[r, cc] = q[cc, r]
        key = keys[i]
        coord[0] = key // rr
        coord[1] = (key // res) % res
        coord[2] = key % res
        for k in range(3):
            lo[k] = np.float32(coord[k]) * vs
            hi[k] = np.float32(coord[k] + 1) * vs
        if not exact:
            # the same quadric solved in float64 in the voxel's frame (x = lo + vs·u): A u = −(A lo + b) / vs
            a00 = np.float64(q[0, 0])
            a01 = np.float64(q[0, 1])
            a02 = np.float64(q[0, 2])
            a11 = np.float64(q[1, 1])
            a12 = np.float64(q[1, 2])
            a22 = np.float64(q[2, 2])
            o0 = np.float64(lo[0])
            o1 = np.float64(lo[1])
            o2 = np.float64(lo[2])
            b0 = -(a00 * o0 + a01 * o1 + a02 * o2 + np.float64(q[0, 3])) / vs_d
            b1 = -(a01 * o0 + a11 * o1 + a12 * o2 + np.float64(q[1, 3])) / vs_d
            b2 = -(a02 * o0 + a12 * o1 + a22 * o2 + np.float64(q[2, 3])) / vs_d
            c00 = a11 * a22 - a12 * a12
            c01 = a02 * a12 - a01 * a22
            c02 = a01 * a12 - a02 * a11
            det = a00 * c00 + a01 * c01 + a02 * c02
            tr = a00 + a11 + a22
            if tr > 0.0 and det > 1e-9 * tr * tr * tr:
                c11 = a00 * a22 - a02 * a02
                c12 = a01 * a02 - a00 * a12
                c22 = a00 * a11 - a01 * a01
                inv = 1.0 / det
                u0 = (c00 * b0 + c01 * b1 + c02 * b2) * inv
                u1 = (c01 * b0 + c11 * b1 + c12 * b2) * inv
                u2 = (c02 * b0 + c12 * b1 + c22 * b2) * inv
                lo_m = _FACE_MARGIN
                hi_m = 1.0 - _FACE_MARGIN
                if lo_m <= u0 <= hi_m and lo_m <= u1 <= hi_m and lo_m <= u2 <= hi_m:
                    out[i, 0] = np.float32(u0)
                    out[i, 1] = np.float32(u1)
                    out[i, 2] = np.float32(u2)
                    continue
        _solve_official_one(q, lo, hi, v, a, hc, perm, nd, nu, trans, rhs, c, x, pp)
        for k in range(3):
            val = v[k] / vs - np.float32(coord[k])
            if val < np.float32(0.0):
                val = np.float32(0.0)
            elif val > np.float32(1.0):
                val = np.float32(1.0)
            out[i, k] = val


@njit(cache=True, parallel=True)
def solve_dual_vertices(acc, keys, res, vs, reg_weight, exact):
    """Dual vertex of each voxel in voxel-local units [0, 1]³ (float32) from its float32 world-frame
    accumulator (regularisation ``reg_weight``·cnt·|x − mean crossing|² added in float32, as the official
    code does).

    ``exact=True`` solves every voxel with the official float32 arithmetic (:func:`_solve_official_one`),
    which reproduces the official output bit for bit from bit-identical sums. ``exact=False`` solves the
    same quadric in float64 in the voxel's own frame and keeps that minimum when it lies inside the voxel,
    at least ``_FACE_MARGIN`` voxel from its faces; the other voxels take the official float32 path, since
    the official box-constrained choice there depends on float32 rounding (candidates whose energies differ
    by less than the rounding of ``pᵀQp``).
    """
    n = acc.shape[0]
    out = np.empty((n, 3), dtype=np.float32)
    nchunks = 64
    for ch in prange(nchunks):
        _solve_range(acc, keys, res, vs, reg_weight, exact, out, (n * ch) // nchunks, (n * (ch + 1)) // nchunks)
    return out


@njit(cache=True, parallel=True)
def solve_slabs(acc, keys, counts, res, vs, reg_weight, exact):
    ns = counts.shape[0]
    out = np.empty((ns, acc.shape[1], 3), dtype=np.float32)
    for s in prange(ns):
        _solve_range(acc[s], keys[s], res, vs, reg_weight, exact, out[s], 0, counts[s])
    return out
