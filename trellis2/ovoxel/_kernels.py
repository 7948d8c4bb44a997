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


@njit(cache=True, inline="always")
def _brick_find(bkeys, bvals, bshift, bmask, bk):
    """Id of brick ``bk`` in the brick hash table, or -1 when it holds no active voxel."""
    key1 = bk + 1
    s = _slot(key1, bshift)
    while True:
        k = bkeys[s]
        if k == key1:
            return np.int64(bvals[s])
        if k == 0:
            return np.int64(-1)
        s = (s + 1) & bmask


@njit(cache=True, inline="always")
def _brick_get_or_add(bkeys, bvals, bvox, bshift, bmask, bk, nbricks):
    """``(id, nbricks)`` of brick ``bk``, created (its voxel row cleared) if absent; id -1 when the brick
    buffer is full."""
    key1 = bk + 1
    s = _slot(key1, bshift)
    while bkeys[s] != key1 and bkeys[s] != 0:
        s = (s + 1) & bmask
    if bkeys[s] != 0:
        return np.int64(bvals[s]), nbricks
    if nbricks >= bvox.shape[0]:
        return np.int64(-1), nbricks
    bkeys[s] = key1
    bvals[s] = nbricks
    for k in range(BRICK_VOX):
        bvox[nbricks, k] = 0
    return np.int64(nbricks), nbricks + 1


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
def _plane_quadric_f32(planes, f):
    """The official float32 plane quadric ``[n; d][n; d]ᵀ`` of triangle ``f`` (float32 products: the
    float64 product of two float32 values rounded once) in the accumulator layout (10 values)."""
    n0 = planes[f, 0]
    n1 = planes[f, 1]
    n2 = planes[f, 2]
    d = planes[f, 3]
    return (np.float32(n0 * n0), np.float32(n0 * n1), np.float32(n0 * n2), np.float32(n0 * d),
            np.float32(n1 * n1), np.float32(n1 * n2), np.float32(n1 * d), np.float32(n2 * n2),
            np.float32(n2 * d), np.float32(d * d))


@njit(cache=True, inline="always")
def _add_quadric(acc, v, q0, q1, q2, q3, q4, q5, q6, q7, q8, q9):
    acc[v, 0] += q0
    acc[v, 1] += q1
    acc[v, 2] += q2
    acc[v, 3] += q3
    acc[v, 4] += q4
    acc[v, 5] += q5
    acc[v, 6] += q6
    acc[v, 7] += q7
    acc[v, 8] += q8
    acc[v, 9] += q9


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
    Output buffers (allocated by the caller; only ``bkeys`` must be zero-filled, the rows of the others are
    initialised here as voxels and bricks are created): ``keys`` (cap,) int64 linear keys ``x·R²+y·R+z``,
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
    last_bk0 = last_bk1 = -1
    last_b0 = last_b1 = np.int64(-1)

    rr = np.int64(res) * np.int64(res)
    vs_d = np.float64(vs)
    rmax = res - 1
    py = np.empty(3, dtype=np.float64)
    px = np.empty(3, dtype=np.float64)
    pz = np.empty(3, dtype=np.float64)
    order = np.empty(3, dtype=np.int64)

    for f in range(tri.shape[0]):
        # touched voxels have x within one voxel of the triangle's x-extent: skip triangles off the slab
        tx_lo = min(tri[f, 0, 0], min(tri[f, 1, 0], tri[f, 2, 0])) * inv_vs_f
        tx_hi = max(tri[f, 0, 0], max(tri[f, 1, 0], tri[f, 2, 0])) * inv_vs_f
        if tx_hi < x_lo - 2 or tx_lo > x_hi + 1:
            continue
        q0, q1, q2, q3, q4, q5, q6, q7, q8, q9 = _plane_quadric_f32(planes, f)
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
                ya, yb, yc = py[a], py[b], py[c]
                xa, xb, xc = px[a], px[b], px[c]
                za, zb, zc = pz[a], pz[b], pz[c]
                for yi in range(r0, r1):
                    y = np.float64(np.float32(yi + 1) * vs)
                    t3x = _lerp(ya, yb, y, xa, xb)
                    t3z = _lerp(ya, yb, y, za, zb)
                    t4x = _lerp(ya, yc, y, xa, xc)
                    t4z = _lerp(ya, yc, y, za, zc)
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
                        # the crossing point and the 4 voxels around the crossed edge in (x, y, z) order
                        fx, fy, fz = np.float32(x), np.float32(y), np.float32(z)
                        w0 = fx if ax0 == 0 else (fy if ax1 == 0 else fz)
                        w1 = fx if ax0 == 1 else (fy if ax1 == 1 else fz)
                        w2 = fx if ax0 == 2 else (fy if ax1 == 2 else fz)
                        for dx in range(2):
                            for dy in range(2):
                                ci = xi + dx
                                cj = yi + dy
                                cx = ci if ax0 == 0 else (cj if ax1 == 0 else zi)
                                if cx < x_lo or cx >= x_hi:
                                    continue
                                cy = ci if ax0 == 1 else (cj if ax1 == 1 else zi)
                                cz = ci if ax0 == 2 else (cj if ax1 == 2 else zi)
                                bk = _brick_key(cx, cy, cz, nb)
                                # one last-brick cache per row offset dy: along a scan line each of the
                                # two rows of voxels stays in a brick for up to 4 crossings
                                if dy == 0:
                                    if bk != last_bk0:
                                        last_b0, nbricks = _brick_get_or_add(bkeys, bvals, bvox, bshift, bmask,
                                                                             bk, nbricks)
                                        if last_b0 < 0:
                                            return -1, -1
                                        last_bk0 = bk
                                    bi = last_b0
                                else:
                                    if bk != last_bk1:
                                        last_b1, nbricks = _brick_get_or_add(bkeys, bvals, bvox, bshift, bmask,
                                                                             bk, nbricks)
                                        if last_b1 < 0:
                                            return -1, -1
                                        last_bk1 = bk
                                    bi = last_b1
                                loc = _brick_local(cx, cy, cz)
                                v = bvox[bi, loc] - 1
                                if v < 0:
                                    if n >= vcap:
                                        return -1, -1
                                    v = n
                                    bvox[bi, loc] = n + 1
                                    keys[n] = cx * rr + cy * res + cz
                                    for k in range(ACC_SIZE):
                                        acc[n, k] = np.float32(0.0)
                                    flags[n] = 0
                                    if record:
                                        stamps[n] = (((((f * 3 + ax2) * 2 + half) * res + yi) * res + xi) * 4
                                                     + dx * 2 + dy)
                                    n += 1
                                _add_quadric(acc, v, q0, q1, q2, q3, q4, q5, q6, q7, q8, q9)
                                acc[v, ACC_PSUM] += w0
                                acc[v, ACC_PSUM + 1] += w1
                                acc[v, ACC_PSUM + 2] += w2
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
    nf = np.empty(3, dtype=np.float64)
    last_bk = -1
    last_b = np.int64(-1)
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
        # In exact arithmetic the plane test passes for k·vs in [ka, kb]·vs; the float32 test may also pass
        # a little outside: ``tol`` (voxels) covers half a voxel plus a generous bound (64 ulps of every
        # term) of its rounding and of ka, kb, so no voxel that passes the test is left out of the candidates.
        mag = abs(plo) + abs(phi) + (abs(nf[0]) + abs(nf[1]) + abs(nf[2])) * (res + 1) * vs_d
        tol = 0.5 + mag * 2.0 ** -18 / abs(nk_vs)
        inv_nk_vs = 1.0 / nk_vs
        # the three edge tests in the projection along ak do not depend on kk: tested once per column
        s = 3 * ((ak + 1) % 3)
        q0, q1, q2, q3, q4, q5, q6, q7, q8, q9 = _plane_quadric_f32(planes, f)
        for ii in range(lo[ai], hi[ai]):
            pi = np.float32(ii) * vs
            for jj in range(lo[aj], hi[aj]):
                pj = np.float32(jj) * vs
                if ((cst[s] * pi + cst[s + 1] * pj + cst[s + 2] < zero)
                        | (cst[9 + s] * pi + cst[10 + s] * pj + cst[11 + s] < zero)
                        | (cst[18 + s] * pi + cst[19 + s] * pj + cst[20 + s] < zero)):
                    continue
                sfix = nf[ai] * (ii * vs_d) + nf[aj] * (jj * vs_d)
                ka = (plo - sfix) * inv_nk_vs
                kb = (phi - sfix) * inv_nk_vs
                if ka > kb:
                    ka, kb = kb, ka
                k0 = max(lo[ak], _trunc(np.floor(ka - tol)))
                k1 = min(hi[ak], _trunc(np.floor(kb + tol)) + 1)
                for kk in range(k0, k1):
                    ix = ii if ai == 0 else (jj if aj == 0 else kk)
                    iy = ii if ai == 1 else (jj if aj == 1 else kk)
                    iz = ii if ai == 2 else (jj if aj == 2 else kk)
                    p0 = np.float32(ix) * vs
                    p1 = np.float32(iy) * vs
                    p2 = np.float32(iz) * vs
                    ndp = _dot3(n0, n1, n2, p0, p1, p2)
                    if (ndp + d1) * (ndp + d2) > zero:
                        continue
                    # the nine edge tests, evaluated without early exit (one branch instead of nine)
                    out_ = ((cst[0] * p0 + cst[1] * p1 + cst[2] < zero)
                            | (cst[3] * p1 + cst[4] * p2 + cst[5] < zero)
                            | (cst[6] * p2 + cst[7] * p0 + cst[8] < zero)
                            | (cst[9] * p0 + cst[10] * p1 + cst[11] < zero)
                            | (cst[12] * p1 + cst[13] * p2 + cst[14] < zero)
                            | (cst[15] * p2 + cst[16] * p0 + cst[17] < zero)
                            | (cst[18] * p0 + cst[19] * p1 + cst[20] < zero)
                            | (cst[21] * p1 + cst[22] * p2 + cst[23] < zero)
                            | (cst[24] * p2 + cst[25] * p0 + cst[26] < zero))
                    if out_:
                        continue
                    bk = _brick_key(ix, iy, iz, nb)
                    if bk != last_bk:
                        last_bk = bk
                        last_b = _brick_find(bkeys, bvals, bshift, bmask, bk)
                    if last_b < 0:
                        continue
                    v = bvox[last_b, _brick_local(ix, iy, iz)] - 1
                    if v >= 0:
                        _add_quadric(acc, v, q0, q1, q2, q3, q4, q5, q6, q7, q8, q9)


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


@njit(cache=True, inline="always")
def _log2_or_minus1(res):
    """log2(res) when ``res`` is a power of two, else -1 (keys then decode with shifts, not divisions)."""
    sh = 0
    while (1 << sh) < res:
        sh += 1
    return sh if (1 << sh) == res else -1


@njit(cache=True, inline="always")
def _key_xyz(key, res, sh):
    """(x, y, z) of a linear key ``x·R²+y·R+z`` (non-negative); ``sh`` from :func:`_log2_or_minus1`."""
    if sh >= 0:
        m = np.int64(res - 1)
        return key >> (2 * sh), (key >> sh) & m, key & m
    r = np.int64(res)
    return key // (r * r), (key // r) % r, key % r


@njit(cache=True)
def decode_voxels(keys, flags, res):
    """Linear keys ``x·R²+y·R+z`` → (N, 3) int32 coordinates, and the flag bits → (N, 3) bool (one pass)."""
    n = keys.shape[0]
    coords = np.empty((n, 3), dtype=np.int32)
    fb = np.empty((n, 3), dtype=np.bool_)
    sh = _log2_or_minus1(res)
    for i in range(n):
        x, y, z = _key_xyz(keys[i], res, sh)
        coords[i, 0] = x
        coords[i, 1] = y
        coords[i, 2] = z
        f = flags[i]
        fb[i, 0] = (f & 1) != 0
        fb[i, 1] = (f & 2) != 0
        fb[i, 2] = (f & 4) != 0
    return coords, fb


# ---------------------------------------------------------------------------------------------------------
# Official float32 solve (emulate_official_precision): Eigen's ColPivHouseholderQR on the float32 world-frame
# 4x4 quadric, then the official 6 + 12 + 8 candidate enumeration with float32 energies. Many voxels whose
# unconstrained minimum leaves the box have candidates whose energies differ by less than the float32
# rounding of ``pᵀQp`` (O(1) terms cancelling to O(vs²)), so the official choice among them is decided by
# rounding: only the same float32 operations in the same order reproduce it.
#
# The kernels below are written on scalars, with the fixed sizes (3×3 and 2×2) unrolled, so that the whole
# per-voxel solve stays in registers; every float32 operation and its order is Eigen's.
# ---------------------------------------------------------------------------------------------------------
_F32_EPS = np.float32(1.1920929e-07)
_F32_TINY = np.float32(1.1754944e-38)
_F32_SQRT_EPS = np.sqrt(_F32_EPS)      # Eigen's norm-downdate threshold, sqrt(epsilon) in float32
_F32_ZERO = np.float32(0.0)
_F32_ONE = np.float32(1.0)
_F32_INF = np.float32(np.inf)


@njit(cache=True, inline="always")
def _householder(c0, tail_sq):
    """Eigen's ``makeHouseholder`` of a column with head ``c0`` and squared tail norm ``tail_sq``:
    ``(beta, tau, den)``; the tail is divided by ``den``, or set to zero when ``den`` is 0 (``tau = 0``)."""
    if tail_sq <= _F32_TINY:
        return c0, _F32_ZERO, _F32_ZERO
    beta = np.sqrt(c0 * c0 + tail_sq)
    if c0 >= _F32_ZERO:
        beta = -beta
    return beta, (beta - c0) / beta, c0 - beta


@njit(cache=True, inline="always")
def _tail(x, den):
    return x / den if den != _F32_ZERO else _F32_ZERO


@njit(cache=True, inline="always")
def _downdate(nu, nd, top, tail_sq):
    """Eigen's column-norm downdate after a Householder step: ``(updated norm, exact norm)``."""
    if nu != _F32_ZERO:
        temp = abs(top) / nu
        temp = (_F32_ONE + temp) * (_F32_ONE - temp)
        if temp < _F32_ZERO:
            temp = _F32_ZERO
        ratio = nu / nd
        temp2 = temp * (ratio * ratio)
        if temp2 <= _F32_SQRT_EPS:
            nd = np.sqrt(tail_sq)
            return nd, nd
        return nu * np.sqrt(temp), nd
    return nu, nd


@njit(cache=True, inline="always")
def _cpqr3(a00, a01, a02, a10, a11, a12, a20, a21, a22):
    """ColPivHouseholderQR of a 3×3 float32 matrix as Eigen computes it (column norms, pivoting on the
    largest updated norm, Householder reflectors, norm downdating). Returns the upper triangle ``R`` (r00,
    r01, r02, r11, r12, r22), the reflectors' essential parts (e10, e20, e21) and coefficients (tau0, tau1;
    the last one is 0), the number of non-zero pivots and the column permutation (p0, p1, p2)."""
    nd0 = np.sqrt(a00 * a00 + (a10 * a10 + a20 * a20))
    nd1 = np.sqrt(a01 * a01 + (a11 * a11 + a21 * a21))
    nd2 = np.sqrt(a02 * a02 + (a12 * a12 + a22 * a22))
    nu0, nu1, nu2 = nd0, nd1, nd2
    mx = nu0
    if nu1 > mx:
        mx = nu1
    if nu2 > mx:
        mx = nu2
    t = mx * _F32_EPS
    thr = t * t / np.float32(3.0)
    nz = 3
    # step 0
    bi = 0
    bv = nu0
    if nu1 > bv:
        bi = 1
        bv = nu1
    if nu2 > bv:
        bi = 2
        bv = nu2
    if bv * bv < thr * np.float32(3.0):
        nz = 0
    p0, p1, p2 = 0, 1, 2
    if bi == 1:
        a00, a01 = a01, a00
        a10, a11 = a11, a10
        a20, a21 = a21, a20
        nu0, nu1 = nu1, nu0
        nd0, nd1 = nd1, nd0
        p0, p1 = 1, 0
    elif bi == 2:
        a00, a02 = a02, a00
        a10, a12 = a12, a10
        a20, a22 = a22, a20
        nu0, nu2 = nu2, nu0
        nd0, nd2 = nd2, nd0
        p0, p2 = 2, 0
    beta, tau0, den = _householder(a00, a10 * a10 + a20 * a20)
    a10 = _tail(a10, den)
    a20 = _tail(a20, den)
    a00 = beta
    if tau0 != _F32_ZERO:
        tmp = a10 * a11 + a20 * a21
        tmp = tmp + a01
        a01 = a01 - tau0 * tmp
        a11 = a11 - tmp * (tau0 * a10)
        a21 = a21 - tmp * (tau0 * a20)
        tmp = a10 * a12 + a20 * a22
        tmp = tmp + a02
        a02 = a02 - tau0 * tmp
        a12 = a12 - tmp * (tau0 * a10)
        a22 = a22 - tmp * (tau0 * a20)
    nu1, nd1 = _downdate(nu1, nd1, a01, a11 * a11 + a21 * a21)
    nu2, nd2 = _downdate(nu2, nd2, a02, a12 * a12 + a22 * a22)
    # step 1
    bv = nu1
    if nu2 > bv:
        bv = nu2
        a01, a02 = a02, a01
        a11, a12 = a12, a11
        a21, a22 = a22, a21
        nu1, nu2 = nu2, nu1
        nd1, nd2 = nd2, nd1
        p1, p2 = p2, p1
    if nz == 3 and bv * bv < thr * np.float32(2.0):
        nz = 1
    beta, tau1, den = _householder(a11, a21 * a21)
    a21 = _tail(a21, den)
    a11 = beta
    if tau1 != _F32_ZERO:
        tmp = a21 * a22
        tmp = tmp + a12
        a12 = a12 - tau1 * tmp
        a22 = a22 - tmp * (tau1 * a21)
    nu2, nd2 = _downdate(nu2, nd2, a12, a22 * a22)
    # step 2: a single row left, no reflector (tau = 0)
    if nz == 3 and nu2 * nu2 < thr:
        nz = 2
    return a00, a01, a02, a11, a12, a22, a10, a20, a21, tau0, tau1, nz, p0, p1, p2


@njit(cache=True, inline="always")
def _cpqr3_solve(r00, r01, r02, r11, r12, r22, e10, e20, e21, tau0, tau1, nz, p0, p1, p2, b0, b1, b2):
    """``x = solve(b)`` with a decomposition from :func:`_cpqr3`, in Eigen's order of operations."""
    if nz == 0:
        return _F32_ZERO, _F32_ZERO, _F32_ZERO
    c0, c1, c2 = b0, b1, b2
    if tau0 != _F32_ZERO:
        tmp = e10 * c1 + e20 * c2
        tmp = tmp + c0
        c0 = c0 - tau0 * tmp
        c1 = c1 - tmp * (tau0 * e10)
        c2 = c2 - tmp * (tau0 * e20)
    if nz >= 2 and tau1 != _F32_ZERO:
        tmp = e21 * c2
        tmp = tmp + c1
        c1 = c1 - tau1 * tmp
        c2 = c2 - tmp * (tau1 * e21)
    if nz == 3:
        if c2 != _F32_ZERO:
            c2 = c2 / r22
            c0 = c0 - c2 * r02
            c1 = c1 - c2 * r12
    else:
        c2 = _F32_ZERO
    if nz >= 2:
        if c1 != _F32_ZERO:
            c1 = c1 / r11
            c0 = c0 - c1 * r01
    else:
        c1 = _F32_ZERO
    if c0 != _F32_ZERO:
        c0 = c0 / r00
    # x[p_i] = c_i
    x0 = c0 if p0 == 0 else (c1 if p1 == 0 else c2)
    x1 = c0 if p0 == 1 else (c1 if p1 == 1 else c2)
    x2 = c0 if p0 == 2 else (c1 if p1 == 2 else c2)
    return x0, x1, x2


@njit(cache=True, inline="always")
def _cpqr2(a00, a01, a10, a11):
    """:func:`_cpqr3` for a 2×2 float32 matrix: ``(r00, r01, r11, e10, tau, nz, swapped)``."""
    nd0 = np.sqrt(a00 * a00 + a10 * a10)
    nd1 = np.sqrt(a01 * a01 + a11 * a11)
    nu0, nu1 = nd0, nd1
    mx = nu0
    if nu1 > mx:
        mx = nu1
    t = mx * _F32_EPS
    thr = t * t / np.float32(2.0)
    nz = 2
    bv = nu0
    swapped = False
    if nu1 > bv:
        bv = nu1
        a00, a01 = a01, a00
        a10, a11 = a11, a10
        nu0, nu1 = nu1, nu0
        nd0, nd1 = nd1, nd0
        swapped = True
    if bv * bv < thr * np.float32(2.0):
        nz = 0
    beta, tau, den = _householder(a00, a10 * a10)
    a10 = _tail(a10, den)
    a00 = beta
    if tau != _F32_ZERO:
        tmp = a10 * a11
        tmp = tmp + a01
        a01 = a01 - tau * tmp
        a11 = a11 - tmp * (tau * a10)
    nu1, nd1 = _downdate(nu1, nd1, a01, a11 * a11)
    if nz == 2 and nu1 * nu1 < thr:
        nz = 1
    return a00, a01, a11, a10, tau, nz, swapped


@njit(cache=True, inline="always")
def _cpqr2_solve(r00, r01, r11, e10, tau, nz, swapped, b0, b1):
    """``x = solve(b)`` with a decomposition from :func:`_cpqr2`."""
    if nz == 0:
        return _F32_ZERO, _F32_ZERO
    c0, c1 = b0, b1
    if tau != _F32_ZERO:
        tmp = e10 * c1
        tmp = tmp + c0
        c0 = c0 - tau * tmp
        c1 = c1 - tmp * (tau * e10)
    if nz == 2:
        if c1 != _F32_ZERO:
            c1 = c1 / r11
            c0 = c0 - c1 * r01
    else:
        c1 = _F32_ZERO
    if c0 != _F32_ZERO:
        c0 = c0 / r00
    if swapped:
        return c1, c0
    return c0, c1


@njit(cache=True, inline="always")
def _energy_f32(q00, q01, q02, q03, q11, q12, q13, q22, q23, q33, p0, p1, p2):
    """pᵀQp (p = (p0, p1, p2, 1), Q symmetric) in float32 as Eigen evaluates ``p.transpose() * Q * p`` for a
    Vector4f: each (pᵀQ)_j as one 4-float packet reduced ((x0 + x2) + (x1 + x3)), then (t0 + t1) + (t2 + t3)
    (the products by the homogeneous 1 are exact and left out)."""
    r0 = (p0 * q00 + p2 * q02) + (p1 * q01 + q03)
    r1 = (p0 * q01 + p2 * q12) + (p1 * q11 + q13)
    r2 = (p0 * q02 + p2 * q22) + (p1 * q12 + q23)
    r3 = (p0 * q03 + p2 * q23) + (p1 * q13 + q33)
    return (r0 * p0 + r1 * p1) + (r2 * p2 + r3)


@njit(cache=True)
def _solve_official_one(q00, q01, q02, q03, q11, q12, q13, q22, q23, q33, l0, l1, l2, h0, h1, h2, o0, o1, o2):
    """Official dual vertex (world units relative to the aabb minimum) of the symmetric float32 quadric
    ``q`` (regularisation included) in the box [l, h]. ``(o0, o1, o2)`` is returned when no candidate has a
    finite energy (non-finite quadric), as the official code keeps its output unchanged then."""
    r00, r01, r02, r11, r12, r22, e10, e20, e21, tau0, tau1, nz, p0, p1, p2 = _cpqr3(
        q00, q01, q02, q01, q11, q12, q02, q12, q22)
    x0, x1, x2 = _cpqr3_solve(r00, r01, r02, r11, r12, r22, e10, e20, e21, tau0, tau1, nz, p0, p1, p2,
                              -q03, -q13, -q23)
    if x0 >= l0 and x0 <= h0 and x1 >= l1 and x1 <= h1 and x2 >= l2 and x2 <= h2:
        return x0, x1, x2
    best = _F32_INF
    # one coordinate on a face of the box, the other two solved (2×2 QR): axis 0 (solve 1, 2) ...
    s00, s01, s11, s10, tau, nz2, sw = _cpqr2(q11, q12, q12, q22)
    for side in range(2):
        b = l0 if side == 0 else h0
        y0, y1 = _cpqr2_solve(s00, s01, s11, s10, tau, nz2, sw, -(q01 * b) + -q13, -(q02 * b) + -q23)
        if y0 >= l1 and y0 <= h1 and y1 >= l2 and y1 <= h2:
            err = _energy_f32(q00, q01, q02, q03, q11, q12, q13, q22, q23, q33, b, y0, y1)
            if err < best:
                best, o0, o1, o2 = err, b, y0, y1
    # ... axis 1 (solve 2, 0) ...
    s00, s01, s11, s10, tau, nz2, sw = _cpqr2(q22, q02, q02, q00)
    for side in range(2):
        b = l1 if side == 0 else h1
        y0, y1 = _cpqr2_solve(s00, s01, s11, s10, tau, nz2, sw, -(q12 * b) + -q23, -(q01 * b) + -q03)
        if y0 >= l2 and y0 <= h2 and y1 >= l0 and y1 <= h0:
            err = _energy_f32(q00, q01, q02, q03, q11, q12, q13, q22, q23, q33, y1, b, y0)
            if err < best:
                best, o0, o1, o2 = err, y1, b, y0
    # ... axis 2 (solve 0, 1)
    s00, s01, s11, s10, tau, nz2, sw = _cpqr2(q00, q01, q01, q11)
    for side in range(2):
        b = l2 if side == 0 else h2
        y0, y1 = _cpqr2_solve(s00, s01, s11, s10, tau, nz2, sw, -(q02 * b) + -q03, -(q12 * b) + -q13)
        if y0 >= l0 and y0 <= h0 and y1 >= l1 and y1 <= h1:
            err = _energy_f32(q00, q01, q02, q03, q11, q12, q13, q22, q23, q33, y0, y1, b)
            if err < best:
                best, o0, o1, o2 = err, y0, y1, b
    # two coordinates on the box, one solved: edges along axis 0, 1, 2
    for t1 in range(2):
        c1 = l1 if t1 == 0 else h1
        for t2 in range(2):
            c2 = l2 if t2 == 0 else h2
            xv = -(q01 * c1 + (q02 * c2 + q03)) / q00
            if xv >= l0 and xv <= h0:
                err = _energy_f32(q00, q01, q02, q03, q11, q12, q13, q22, q23, q33, xv, c1, c2)
                if err < best:
                    best, o0, o1, o2 = err, xv, c1, c2
    for t1 in range(2):
        c2 = l2 if t1 == 0 else h2
        for t2 in range(2):
            c0 = l0 if t2 == 0 else h0
            xv = -(q12 * c2 + (q01 * c0 + q13)) / q11
            if xv >= l1 and xv <= h1:
                err = _energy_f32(q00, q01, q02, q03, q11, q12, q13, q22, q23, q33, c0, xv, c2)
                if err < best:
                    best, o0, o1, o2 = err, c0, xv, c2
    for t1 in range(2):
        c0 = l0 if t1 == 0 else h0
        for t2 in range(2):
            c1 = l1 if t2 == 0 else h1
            xv = -(q02 * c0 + (q12 * c1 + q23)) / q22
            if xv >= l2 and xv <= h2:
                err = _energy_f32(q00, q01, q02, q03, q11, q12, q13, q22, q23, q33, c0, c1, xv)
                if err < best:
                    best, o0, o1, o2 = err, c0, c1, xv
    # corners (the official loop starts at the max corner)
    for cx in range(2):
        c0 = h0 if cx == 0 else l0
        for cy in range(2):
            c1 = h1 if cy == 0 else l1
            for cz in range(2):
                c2 = h2 if cz == 0 else l2
                err = _energy_f32(q00, q01, q02, q03, q11, q12, q13, q22, q23, q33, c0, c1, c2)
                if err < best:
                    best, o0, o1, o2 = err, c0, c1, c2
    return o0, o1, o2


# Interior solutions closer than this (in voxels) to a face of the voxel go through the official float32
# path in the default mode: there the official unconstrained solve may land on either side of the face.
_FACE_MARGIN = 1e-3


@njit(cache=True, inline="always")
def _to_local(w, vs, c):
    val = w / vs - np.float32(c)
    if val < _F32_ZERO:
        return _F32_ZERO
    if val > _F32_ONE:
        return _F32_ONE
    return val


@njit(cache=True)
def _solve_range(acc, keys, res, vs, reg_weight, official_precision, out, lo_i, hi_i):
    """Dual vertices (voxel-local units) of voxels ``lo_i:hi_i``; see :func:`solve_dual_vertices`."""
    rw = np.float32(reg_weight)
    sh = _log2_or_minus1(res)
    vs_d = np.float64(vs)
    w0 = w1 = w2 = _F32_ZERO      # the last official solution (kept where no candidate is finite)
    for i in range(lo_i, hi_i):
        q00 = acc[i, 0]
        q01 = acc[i, 1]
        q02 = acc[i, 2]
        q03 = acc[i, 3]
        q11 = acc[i, 4]
        q12 = acc[i, 5]
        q13 = acc[i, 6]
        q22 = acc[i, 7]
        q23 = acc[i, 8]
        q33 = acc[i, 9]
        if rw > _F32_ZERO:    # official: Q += (rw·cnt)·[[I, −m], [−mᵀ, mᵀm]], m = mean crossing point
            cnt = acc[i, ACC_CNT]
            m0 = acc[i, ACC_PSUM] / cnt
            m1 = acc[i, ACC_PSUM + 1] / cnt
            m2 = acc[i, ACC_PSUM + 2] / cnt
            sw = rw * cnt
            q00 = q00 + sw
            q11 = q11 + sw
            q22 = q22 + sw
            q03 = q03 + sw * (-m0)
            q13 = q13 + sw * (-m1)
            q23 = q23 + sw * (-m2)
            q33 = q33 + sw * (m0 * m0 + (m1 * m1 + m2 * m2))
        x, y, z = _key_xyz(keys[i], res, sh)
        l0 = np.float32(x) * vs
        l1 = np.float32(y) * vs
        l2 = np.float32(z) * vs
        if not official_precision:
            # the same quadric solved in float64 in the voxel's frame (x = lo + vs·u): A u = −(A lo + b) / vs
            a00 = np.float64(q00)
            a01 = np.float64(q01)
            a02 = np.float64(q02)
            a11 = np.float64(q11)
            a12 = np.float64(q12)
            a22 = np.float64(q22)
            o0 = np.float64(l0)
            o1 = np.float64(l1)
            o2 = np.float64(l2)
            b0 = -(a00 * o0 + a01 * o1 + a02 * o2 + np.float64(q03)) / vs_d
            b1 = -(a01 * o0 + a11 * o1 + a12 * o2 + np.float64(q13)) / vs_d
            b2 = -(a02 * o0 + a12 * o1 + a22 * o2 + np.float64(q23)) / vs_d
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
        h0 = np.float32(x + 1) * vs
        h1 = np.float32(y + 1) * vs
        h2 = np.float32(z + 1) * vs
        w0, w1, w2 = _solve_official_one(q00, q01, q02, q03, q11, q12, q13, q22, q23, q33,
                                         l0, l1, l2, h0, h1, h2, w0, w1, w2)
        out[i, 0] = _to_local(w0, vs, x)
        out[i, 1] = _to_local(w1, vs, y)
        out[i, 2] = _to_local(w2, vs, z)


@njit(cache=True, parallel=True)
def solve_dual_vertices(acc, keys, res, vs, reg_weight, official_precision):
    """Dual vertex of each voxel in voxel-local units [0, 1]³ (float32) from its float32 world-frame
    accumulator (regularisation ``reg_weight``·cnt·|x − mean crossing|² added in float32, as the official
    code does).

    ``official_precision=True`` solves every voxel with the official float32 arithmetic (:func:`_solve_official_one`),
    which reproduces the official output bit for bit from bit-identical sums. ``official_precision=False`` solves the
    same quadric in float64 in the voxel's own frame and keeps that minimum when it lies inside the voxel,
    at least ``_FACE_MARGIN`` voxel from its faces; the other voxels take the official float32 path, since
    the official box-constrained choice there depends on float32 rounding (candidates whose energies differ
    by less than the rounding of ``pᵀQp``).
    """
    n = acc.shape[0]
    out = np.empty((n, 3), dtype=np.float32)
    nchunks = 64
    for ch in prange(nchunks):
        _solve_range(acc, keys, res, vs, reg_weight, official_precision, out, (n * ch) // nchunks, (n * (ch + 1)) // nchunks)
    return out


@njit(cache=True, parallel=True)
def solve_slabs(acc, keys, counts, res, vs, reg_weight, official_precision):
    ns = counts.shape[0]
    out = np.empty((ns, acc.shape[1], 3), dtype=np.float32)
    for s in prange(ns):
        _solve_range(acc[s], keys[s], res, vs, reg_weight, official_precision, out[s], 0, counts[s])
    return out
