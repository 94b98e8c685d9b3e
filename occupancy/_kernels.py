"""numba kernels of the bin-occupancy filter and the avoidance; only @kernel code lives here.

Wrappers that check shapes and dtypes: occupancy/map.py and occupancy/avoidance.py. The map is a
float32 array (n_rho, n_psi, n_z) of occupancy probabilities; `geo` packs the region:
[rho_max, d_rho, n_rho, n_psi, d_psi, z_min, d_z, n_z].
"""

from __future__ import annotations

import math

import numpy as np

from filters.jit import kernel

G_RHO_MAX, G_D_RHO, G_N_RHO, G_N_PSI, G_D_PSI, G_Z_MIN, G_D_Z, G_N_Z = range(8)
GEO_SIZE = 8

# measurement constants
M_FX, M_FY, M_CX, M_CY, M_RANGE_MIN, M_RANGE_MAX, M_FLOOR_Z, M_CEILING_Z, M_BLOCK = range(9)
MEAS_SIZE = 9

# BOF update constants
U_P_D, U_P_FA, U_EPS, U_MIN_VALID, U_FREE_MARGIN, U_NO_RETURN, U_P_NO_RETURN = range(7)
UPD_SIZE = 7


@kernel
def fast_atan2(y, x):
    """atan2 from the Abramowitz-Stegun 4.4.47 polynomial on [0, 1]: error about 1e-5 rad (sectors: 0.1 rad)."""
    ax, ay = abs(x), abs(y)
    big = max(ax, ay)
    if big == 0.0:
        return 0.0
    a = min(ax, ay) / big
    s = a * a
    r = a * (0.9998660 + s * (-0.3302995 + s * (0.1801410 + s * (-0.0851330 + s * 0.0208351))))
    if ay > ax:
        r = 1.5707963267948966 - r
    if x < 0.0:
        r = math.pi - r
    if y < 0.0:
        r = -r
    return r


@kernel
def measure(depth_mm, ray_x, ray_y, R_hc, t_h, geo, meas, hits, block_min, block_valid, scratch, bin_of_pixel):
    """Depth (uint16 mm, 0 = none) -> per-bin hits, and per-block nearest depth and valid count.

    A pixel becomes a point in H (p = R_hc (ray * d) + t_h, the ray at unit depth); it is counted
    in its bin if its depth is within the sensor's range, it lies in S, and it is neither within
    the floor margin (z beyond M_FLOOR_Z, H is z-down) nor above the ceiling limit (z below
    M_CEILING_Z). The work is split into simple loops over flat arrays so that the arithmetic
    vectorises: coordinates, then angles, then bin indices (-1 for rejected pixels), then the
    scatter. `scratch` is float32 (3, n_pixels); `bin_of_pixel` int32 (n_pixels,).
    """
    height, width = depth_mm.shape
    block_statistics(depth_mm, int(meas[M_BLOCK]), block_min, block_valid)
    depth = depth_mm.reshape(-1)
    n = depth.shape[0]
    xs, ys, zs = scratch[0], scratch[1], scratch[2]
    r00, r01, r02 = np.float32(R_hc[0, 0]), np.float32(R_hc[0, 1]), np.float32(R_hc[0, 2])
    r10, r11, r12 = np.float32(R_hc[1, 0]), np.float32(R_hc[1, 1]), np.float32(R_hc[1, 2])
    r20, r21, r22 = np.float32(R_hc[2, 0]), np.float32(R_hc[2, 1]), np.float32(R_hc[2, 2])
    tx, ty, tz = np.float32(t_h[0]), np.float32(t_h[1]), np.float32(t_h[2])
    milli = np.float32(0.001)
    for p in range(n):
        d = np.float32(depth[p]) * milli
        rx, ry = ray_x[p] * d, ray_y[p] * d
        xs[p] = r00 * rx + r01 * ry + r02 * d + tx
        ys[p] = r10 * rx + r11 * ry + r12 * d + ty
        zs[p] = r20 * rx + r21 * ry + r22 * d + tz
    # psi by fast_atan2 (written out on float32), then rho^2 over x
    pi32, half_pi32 = np.float32(math.pi), np.float32(math.pi / 2)
    for p in range(n):
        x, y = xs[p], ys[p]
        ax, ay = abs(x), abs(y)
        a = min(ax, ay) / (max(ax, ay) + np.float32(1e-30))
        sq = a * a
        r = a * (np.float32(0.9998660) + sq * (np.float32(-0.3302995) + sq * (np.float32(0.1801410) + sq * (
            np.float32(-0.0851330) + sq * np.float32(0.0208351)))))
        r = half_pi32 - r if ay > ax else r
        r = pi32 - r if x < 0 else r
        ys[p] = -r if y < 0 else r
        xs[p] = x * x + y * y
    n_psi, n_z = int(geo[G_N_PSI]), int(geo[G_N_Z])
    inv_d_rho = np.float32(1.0 / geo[G_D_RHO])
    inv_d_psi = np.float32(1.0 / geo[G_D_PSI])
    inv_d_z = np.float32(1.0 / geo[G_D_Z])
    z_min = np.float32(geo[G_Z_MIN])
    n_z32 = np.float32(n_z)
    rho_max2 = np.float32(geo[G_RHO_MAX] * geo[G_RHO_MAX])
    range_min, range_max = np.float32(meas[M_RANGE_MIN]), np.float32(meas[M_RANGE_MAX])
    floor_z = np.float32(min(meas[M_FLOOR_Z], 1e30))
    ceiling_z = np.float32(max(meas[M_CEILING_Z], -1e30))
    stride_j, stride_i = n_z, n_psi * n_z
    for p in range(n):
        d = np.float32(depth[p]) * milli
        z = zs[p]
        fk = (z - z_min) * inv_d_z
        rho2 = xs[p]
        ok = ((d >= range_min) & (d <= range_max) & (z <= floor_z) & (z >= ceiling_z)
              & (fk >= 0) & (fk < n_z32) & (rho2 < rho_max2))
        j = min(int((ys[p] + pi32) * inv_d_psi), n_psi - 1)
        i = int(math.sqrt(rho2) * inv_d_rho)
        flat = i * stride_i + j * stride_j + int(fk)
        bin_of_pixel[p] = flat if ok else -1
    flat_hits = hits.reshape(-1)
    flat_hits[:] = 0
    for p in range(n):
        b = bin_of_pixel[p]
        if b >= 0:
            flat_hits[b] += 1


@kernel
def pool_min(depth_mm, factor, out):
    """factor x factor min-pooling of the valid (non-zero) depths; 0 where none is valid.

    The nearest depth of each cell is kept, so a thin obstacle is never averaged away: pooling is
    conservative. A bin's face covers tens of pixels at every range of S, so the pooled resolution
    still resolves every bin. Branch-free: d - 1 in uint16 turns 0 (no data) into 65535, the
    largest value, so a plain min ignores it, and + 1 turns an all-invalid cell back into 0.
    """
    n_v, n_u = out.shape
    one = np.uint16(1)
    if factor == 2:  # the QVGA case, unrolled so that it vectorises
        for pv in range(n_v):
            for pu in range(n_u):
                a = min(np.uint16(depth_mm[2 * pv, 2 * pu] - one), np.uint16(depth_mm[2 * pv, 2 * pu + 1] - one))
                b = min(np.uint16(depth_mm[2 * pv + 1, 2 * pu] - one),
                        np.uint16(depth_mm[2 * pv + 1, 2 * pu + 1] - one))
                out[pv, pu] = np.uint16(min(a, b) + one)
        return
    for pv in range(n_v):
        for pu in range(n_u):
            nearest = np.uint16(65535)
            for v in range(pv * factor, (pv + 1) * factor):
                for u in range(pu * factor, (pu + 1) * factor):
                    nearest = min(nearest, np.uint16(depth_mm[v, u] - one))
            out[pv, pu] = np.uint16(nearest + one)


@kernel
def block_statistics(depth_mm, block, block_min, block_valid):
    """Per image block: the nearest valid depth (m) and the number of valid pixels."""
    n_bv, n_bu = block_min.shape
    for bv in range(n_bv):
        for bu in range(n_bu):
            nearest = 65535
            count = 0
            for v in range(bv * block, (bv + 1) * block):
                for u in range(bu * block, (bu + 1) * block):
                    raw = depth_mm[v, u]
                    if raw != 0:
                        count += 1
                        nearest = min(nearest, raw)
            block_valid[bv, bu] = count
            block_min[bv, bu] = nearest * 0.001 if count else np.inf


@kernel
def bof_update(prob, known, hits, block_min, block_valid, R_ch, t_h, geo, meas, upd, ring_rho, ring_threshold,
               sector_cos, sector_sin, layer_z, observed):
    """Bin-occupancy update (Erdinc, Willett, Bar-Shalom 2009) of every bin the camera saw.

    Each bin centre is projected into the image. A bin with at least its ring's hit threshold is a
    detection: p = P_D p / (P_D p + P_FA (1 - p)), and its knowledge of free space `known` drops to
    0. A bin in front of the nearest surface measured in its image block (in a block with enough
    valid pixels) is observed free: p = (1 - P_D) p / ((1 - P_D) p + (1 - P_FA)(1 - p)), known = 1.
    That holds closer than the sensor's minimum range too, but only in a block whose pixels are ALL
    valid: a ray that returned a depth beyond the minimum range passed every point before it, while
    something inside the minimum range returns no depth (its pixels are invalid, so its block is not
    used and its bins keep their last state). Everything else (outside the field of view, behind a
    surface, behind invalid pixels) keeps its state. `observed` receives 1 (detection), -1 (free)
    or 0 per bin. Returns (detections, free bins).
    """
    n_rho, n_psi, n_z = prob.shape
    fx, fy, cx, cy = meas[M_FX], meas[M_FY], meas[M_CX], meas[M_CY]
    range_min = meas[M_RANGE_MIN]
    block = int(meas[M_BLOCK])
    n_bv, n_bu = block_min.shape
    width, height = n_bu * block, n_bv * block
    p_d, p_fa, eps = upd[U_P_D], upd[U_P_FA], upd[U_EPS]
    min_valid = upd[U_MIN_VALID] * block * block
    all_valid = block * block
    margin = upd[U_FREE_MARGIN]
    no_return = upd[U_NO_RETURN]
    p_nr = upd[U_P_NO_RETURN]
    detections = 0
    free = 0
    observed[:] = 0
    # Per column of blocks, the lowest block (largest row) with any return: a block above it that
    # returns nothing looks past a visible floor or wall into open space, not at an object that fills
    # the camera's view (that one leaves the whole column without returns).
    lowest_return = np.full(n_bu, -1, dtype=np.int64)
    for bu in range(n_bu):
        for bv in range(n_bv):
            if block_valid[bv, bu] > 0:
                lowest_return[bu] = bv
    for i in range(n_rho):
        rho = ring_rho[i]
        threshold = ring_threshold[i]
        for j in range(n_psi):
            bx, by = rho * sector_cos[j], rho * sector_sin[j]
            # zc and xc are linear in z: if the column's two ends are both too close (or behind), or
            # both beyond the same side of the image, so is every bin between them.
            dx, dy = bx - t_h[0], by - t_h[1]
            za, zb = layer_z[0] - t_h[2], layer_z[n_z - 1] - t_h[2]
            zc_a = R_ch[2, 0] * dx + R_ch[2, 1] * dy + R_ch[2, 2] * za
            zc_b = R_ch[2, 0] * dx + R_ch[2, 1] * dy + R_ch[2, 2] * zb
            if zc_a <= 0.0 and zc_b <= 0.0:
                continue
            if zc_a > 0.0 and zc_b > 0.0:
                ua = fx * (R_ch[0, 0] * dx + R_ch[0, 1] * dy + R_ch[0, 2] * za) / zc_a + cx
                ub = fx * (R_ch[0, 0] * dx + R_ch[0, 1] * dy + R_ch[0, 2] * zb) / zc_b + cx
                if (ua < 0.0 and ub < 0.0) or (ua >= width and ub >= width):
                    continue
            for k in range(n_z):
                dz = layer_z[k] - t_h[2]
                zc = R_ch[2, 0] * dx + R_ch[2, 1] * dy + R_ch[2, 2] * dz
                if zc <= 0.0:
                    continue
                xc = R_ch[0, 0] * dx + R_ch[0, 1] * dy + R_ch[0, 2] * dz
                yc = R_ch[1, 0] * dx + R_ch[1, 1] * dy + R_ch[1, 2] * dz
                u = fx * xc / zc + cx
                v = fy * yc / zc + cy
                if u < 0.0 or v < 0.0 or u >= width or v >= height:
                    continue
                p = prob[i, j, k]
                if zc >= range_min and hits[i, j, k] >= threshold:
                    p = p_d * p / (p_d * p + p_fa * (1.0 - p))
                    observed[i, j, k] = 1
                    known[i, j, k] = 0.0
                    detections += 1
                else:
                    bv, bu = int(v) // block, int(u) // block
                    if zc + margin >= block_min[bv, bu]:
                        continue
                    valid = block_valid[bv, bu]
                    if valid < (min_valid if zc >= range_min else all_valid):
                        # Too few returns for the filter. As knowledge only, in front of every return
                        # the block has, rays without a return count as free up to no_return_m: open
                        # space beyond the sensor's reach would otherwise stay unknown for ever. But an
                        # object closer than the minimum range returns nothing either, and blanks the
                        # whole column of blocks below it too; so only a block above a block with
                        # returns counts (the view goes past a visible floor into open space), at any
                        # depth: a wall 0.4 m ahead made everything 0.5-2 m behind it "known free".
                        if zc <= no_return and bv < lowest_return[bu]:
                            known[i, j, k] = 1.0
                            if valid == 0 and zc >= range_min and bv < lowest_return[bu] and p_nr < 1.0:
                                # The whole block returns nothing where the view goes on past a visible
                                # floor: weak evidence that the bin is empty (else an occupancy carried
                                # in from a coarse far bin would stay in an opening for ever).
                                p = p_nr * p / (p_nr * p + (1.0 - p_fa) * (1.0 - p))
                                prob[i, j, k] = min(max(p, eps), 1.0 - eps)
                        continue
                    p = (1.0 - p_d) * p / ((1.0 - p_d) * p + (1.0 - p_fa) * (1.0 - p))
                    observed[i, j, k] = -1
                    known[i, j, k] = 1.0
                    free += 1
                prob[i, j, k] = min(max(p, eps), 1.0 - eps)
    return detections, free


@kernel
def _column_weights(geo, n_rho, n_psi, x, y):
    """Horizontal interpolation weights at (x, y): (inside, i0, i1, wr, j0, j1, wp)."""
    rho = math.sqrt(x * x + y * y)
    if rho >= geo[G_RHO_MAX]:
        return False, 0, 0, 0.0, 0, 0, 0.0
    fr = min(max(rho / geo[G_D_RHO] - 0.5, 0.0), n_rho - 1.0)
    i0 = min(int(fr), max(n_rho - 2, 0))
    i1 = min(i0 + 1, n_rho - 1)
    fp = (fast_atan2(y, x) + math.pi) / geo[G_D_PSI] - 0.5
    j_floor = math.floor(fp)
    j0 = int(j_floor) % n_psi
    return True, i0, i1, fr - i0, j0, (j0 + 1) % n_psi, fp - j_floor


@kernel
def _accumulate_column(prob, column, weight, geo, layer_z, z_offset, prior, nearest):
    """column[k] += weight * (map at (the source column, z_k + z_offset)), prior outside.

    Trilinear with psi wrapping (the same as occupancy/reference.py: sample), with the horizontal
    weights computed once for the column;
    `nearest` snaps every weight to 0 or 1, which turns it into nearest-neighbour sampling.
    """
    n_rho, n_psi, n_z = prob.shape
    inside, i0, i1, wr, j0, j1, wp = _column_weights(geo, n_rho, n_psi, column[n_z], column[n_z + 1])
    if nearest:
        wr, wp = (1.0 if wr >= 0.5 else 0.0), (1.0 if wp >= 0.5 else 0.0)
    z_min, d_z = geo[G_Z_MIN], geo[G_D_Z]
    z_max = z_min + n_z * d_z
    for k in range(n_z):
        z = layer_z[k] + z_offset
        if not inside or z < z_min or z >= z_max:
            column[k] += weight * prior
            continue
        fz = min(max((z - z_min) / d_z - 0.5, 0.0), n_z - 1.0)
        ka = min(int(fz), n_z - 2) if n_z > 1 else 0
        kb = min(ka + 1, n_z - 1)
        wz = fz - ka
        if nearest:
            wz = 1.0 if wz >= 0.5 else 0.0
        c0 = (prob[i0, j0, ka] * (1 - wp) + prob[i0, j1, ka] * wp) * (1 - wr) + \
             (prob[i1, j0, ka] * (1 - wp) + prob[i1, j1, ka] * wp) * wr
        c1 = (prob[i0, j0, kb] * (1 - wp) + prob[i0, j1, kb] * wp) * (1 - wr) + \
             (prob[i1, j0, kb] * (1 - wp) + prob[i1, j1, kb] * wp) * wr
        column[k] += weight * (c0 * (1 - wz) + c1 * wz)


@kernel
def predict(prob, out, geo, vx_dt, vy_dt, vz_dt, yaw_dt, spread_m, survival, birth, prior, eps, ring_rho,
            sector_cos, sector_sin, layer_z, nearest):
    """Move the obstacle state with the vehicle: each bin takes the value at its source position.

    A static point at p (old H) is at R_z(-yaw_dt) (p - v dt) in the new H, so the new bin centre c
    comes from p = R_z(yaw_dt) c + v dt, interpolated (trilinear, psi wrapping; or the nearest bin
    when `nearest`); sources outside S take the prior. The horizontal source position depends only
    on the bin's column (ring, sector), so its square root and arctangent are computed once per
    column, not per bin. With spread_m > 0 the value is averaged with four samples displaced by
    +-spread_m in x and y (the uncertainty of v dt). Then survival and birth: p = survival p +
    birth (1 - p).
    """
    n_rho, n_psi, n_z = prob.shape
    c, s = math.cos(yaw_dt), math.sin(yaw_dt)
    column = np.empty(n_z + 2)
    # Columns holding nothing above eps (most of S): when every source column of a bin is empty and
    # the prior is eps, the interpolated value is exactly eps and the work can be skipped.
    empty = np.empty((n_rho, n_psi), dtype=np.bool_)
    for i in range(n_rho):
        for j in range(n_psi):
            m = prob[i, j, 0]
            for k in range(1, n_z):
                m = max(m, prob[i, j, k])
            empty[i, j] = m <= eps
    empty_value = min(max(survival * eps + birth * (1.0 - eps), eps), 1.0 - eps)
    skip_possible = prior <= eps and spread_m == 0.0
    for i in range(n_rho):
        rho = ring_rho[i]
        for j in range(n_psi):
            x0, y0 = rho * sector_cos[j], rho * sector_sin[j]
            sx = c * x0 - s * y0 + vx_dt
            sy = s * x0 + c * y0 + vy_dt
            if skip_possible:
                inside, i0, i1, _, j0, j1, _ = _column_weights(geo, n_rho, n_psi, sx, sy)
                if not inside or (empty[i0, j0] and empty[i0, j1] and empty[i1, j0] and empty[i1, j1]):
                    for k in range(n_z):
                        out[i, j, k] = empty_value
                    continue
            column[:n_z] = 0.0
            if spread_m > 0.0:
                for dx, dy, w in ((0.0, 0.0, 2.0 / 6.0), (spread_m, 0.0, 1.0 / 6.0), (-spread_m, 0.0, 1.0 / 6.0),
                                  (0.0, spread_m, 1.0 / 6.0), (0.0, -spread_m, 1.0 / 6.0)):
                    column[n_z], column[n_z + 1] = sx + dx, sy + dy
                    _accumulate_column(prob, column, w, geo, layer_z, vz_dt, prior, nearest)
            else:
                column[n_z], column[n_z + 1] = sx, sy
                _accumulate_column(prob, column, 1.0, geo, layer_z, vz_dt, prior, nearest)
            for k in range(n_z):
                p = survival * column[k] + birth * (1.0 - column[k])
                out[i, j, k] = min(max(p, eps), 1.0 - eps)


@kernel
def erode_known(known, prob, threshold, p_occ, fresh, scratch):
    """One step of erosion of the knowledge of free space: a bin whose ring- or sector-neighbour is
    unknown (knowledge below `threshold` and not occupied: an obstacle is known, not unknown) becomes
    unknown, unless it was seen recently (knowledge above `fresh`: its drift is still within the
    avoidance's margin). The velocity estimate's bias drifts the map
    against the world where nothing is seen; eroding known space from its edges at least as fast as
    that drift keeps the edge of what the map calls seen free from moving out into what the camera
    never saw (a vehicle pushing at that edge would otherwise creep into it at the bias's speed).
    Bins the camera sees, and the body's footprint, are restored every frame. `scratch` as `known`.
    """
    n_rho, n_psi, n_z = known.shape
    for i in range(n_rho):
        for j in range(n_psi):
            for k in range(n_z):
                # 1 where unknown: the sources of the erosion
                scratch[i, j, k] = 1.0 if known[i, j, k] < threshold and prob[i, j, k] <= p_occ else 0.0
    for i in range(n_rho):
        for j in range(n_psi):
            jm, jp = (j - 1) % n_psi, (j + 1) % n_psi
            for k in range(n_z):
                if known[i, j, k] < threshold or known[i, j, k] > fresh:
                    continue
                low = scratch[i, jm, k] > 0.5 or scratch[i, jp, k] > 0.5
                if i > 0:
                    low = low or scratch[i - 1, j, k] > 0.5
                if i + 1 < n_rho:
                    low = low or scratch[i + 1, j, k] > 0.5
                if low:
                    known[i, j, k] = 0.0


@kernel
def decay(prob, survival, birth, eps, pose, blind_rho, ring_rho, sector_cos, sector_sin):
    """The BOF's Markov prediction without motion: p = survival p + birth (1 - p), clipped.

    Bins within `blind_rho` of the vehicle (horizontally, any bearing, any height) are left alone.
    Ahead, the camera looks there but cannot see that close; beside, above and below, it does not
    look at all: in neither can anything be confirmed or cleared, and an obstacle forgotten there
    would pass for free space beside the body (the avoidance asks knowledge of the body's centre line
    only, since a forward camera never sees its flanks). A door's edges beside a vehicle holding in
    front of it faded within 10 s, and a climb took it through where they had been. Further out,
    memory fades: the estimate's drift would carry it away from the world anyway, and what is
    forgotten there is unknown, not free (knowledge is asked along the path).
    """
    n_rho, n_psi, n_z = prob.shape
    blind2 = blind_rho * blind_rho
    for i in range(n_rho):
        rho = ring_rho[i]
        for j in range(n_psi):
            ex, ey = rho * sector_cos[j] - pose[0], rho * sector_sin[j] - pose[1]
            if ex * ex + ey * ey < blind2:
                continue
            for k in range(n_z):
                p = survival * prob[i, j, k] + birth * (1.0 - prob[i, j, k])
                prob[i, j, k] = min(max(p, eps), 1.0 - eps)


@kernel
def mark_footprint_free(known, pose, radius, z_lo, z_hi, ring_rho, sector_cos, sector_sin, layer_z):
    """known = 1 for the bins inside the vehicle's body (within `radius` horizontally, z_lo < z < z_hi
    in H): nothing else can be where the vehicle is. A forward camera never sees the space right beside
    and just ahead of the body; what the body has swept is free all the same."""
    n_rho, n_psi, n_z = known.shape
    reach = radius + math.sqrt(pose[0] * pose[0] + pose[1] * pose[1])
    r2 = radius * radius
    for i in range(n_rho):
        rho = ring_rho[i]
        if rho >= reach:
            break
        for j in range(n_psi):
            hx, hy, _ = _to_h(pose, rho * sector_cos[j], rho * sector_sin[j], 0.0)
            if hx * hx + hy * hy >= r2:
                continue
            for k in range(n_z):
                hz = layer_z[k] - pose[2]
                if z_lo < hz < z_hi:
                    known[i, j, k] = 1.0


@kernel
def _to_h(pose, x, y, z):
    """Grid coordinates -> H: p_h = R_z(-heading) (c - offset); pose = [dx, dy, dz, cos h, sin h]."""
    ex, ey = x - pose[0], y - pose[1]
    return pose[3] * ex + pose[4] * ey, -pose[4] * ex + pose[3] * ey, z - pose[2]


@kernel
def collision_probability(prob, pose, restricted_rho, z_lo, z_hi, ring_rho, sector_cos, sector_sin, layer_z):
    """(20): 1 - prod over S_R of (1 - p), as a sum of logs; S_R around the vehicle's pose in the grid."""
    n_rho, n_psi, n_z = prob.shape
    # A ring at grid radius rho is at least rho - |offset| from the vehicle: beyond that, nothing is in S_R.
    reach = restricted_rho + math.sqrt(pose[0] * pose[0] + pose[1] * pose[1])
    r2 = restricted_rho * restricted_rho
    log_free = 0.0
    for i in range(n_rho):
        rho = ring_rho[i]
        if rho >= reach:
            break
        for j in range(n_psi):
            hx, hy, _ = _to_h(pose, rho * sector_cos[j], rho * sector_sin[j], 0.0)
            if hx * hx + hy * hy >= r2:
                continue
            for k in range(n_z):
                hz = layer_z[k] - pose[2]
                if z_lo < hz < z_hi:
                    log_free += math.log1p(-prob[i, j, k])
    return -math.expm1(log_free)


@kernel
def repulsion(prob, pose, restricted_rho, width, z_lo, z_hi, p_min, gain, ring_rho, sector_cos, sector_sin, layer_z):
    """Paper (22), normalised: u_A = -a (1 - prod(1 - p_i)) sum(p_i x_i / |x_i|) / sum(p_i) over S_O, the
    S_Rb bins with p > p_min: away from the occupancy-weighted mean direction of what is in S_Rb, at
    most a, in proportion to the possibility that anything is there.

    (22) as printed sums over the bins: with 0.1 m bins a wall puts tens of them into S_Rb and the
    term saturates at whatever cap is set, one wall against the other; in a corridor narrower than
    S_R that is a bang-bang oscillator. The mean keeps the direction and the paper's "proportional
    to the possibility of collision", and two walls either side cancel instead of taking turns.
    S_Rb: the bins of S_R within `width` of its cylindrical wall, around the vehicle's pose; x_i in H.
    """
    n_rho, n_psi, n_z = prob.shape
    reach = restricted_rho + math.sqrt(pose[0] * pose[0] + pose[1] * pose[1])
    inner2 = (restricted_rho - width) ** 2
    outer2 = restricted_rho * restricted_rho
    log_free = 0.0
    sx, sy, weight = 0.0, 0.0, 0.0
    for i in range(n_rho):
        rho = ring_rho[i]
        if rho >= reach:
            break
        for j in range(n_psi):
            hx, hy, _ = _to_h(pose, rho * sector_cos[j], rho * sector_sin[j], 0.0)
            r2 = hx * hx + hy * hy
            if r2 < inner2 or r2 >= outer2 or r2 == 0.0:
                continue
            norm = math.sqrt(r2)
            for k in range(n_z):
                p = prob[i, j, k]
                hz = layer_z[k] - pose[2]
                if p > p_min and z_lo < hz < z_hi:
                    log_free += math.log1p(-p)
                    sx += p * hx / norm
                    sy += p * hy / norm
                    weight += p
    joint = -math.expm1(log_free)
    if joint <= 0.0 or weight <= 0.0:
        return 0.0, 0.0
    return -gain * joint * sx / weight, -gain * joint * sy / weight
