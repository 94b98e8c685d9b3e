"""Plain-NumPy references of the occupancy kernels, vectorised and written for clarity.

Used by the tests (kernel vs reference on seeded input) and by `companiond bench` (bof_numpy_ms_qvga);
never by the daemon.
"""

from __future__ import annotations

import math

import numpy as np

from occupancy._register_kernels import NEAR_MARGIN_M, STEP_FACTOR
from occupancy.geometry import Region


def fast_atan2(y, x):
    """The kernels' polynomial arctangent (so that bin boundaries agree), vectorised."""
    ax, ay = np.abs(x), np.abs(y)
    a = np.minimum(ax, ay) / (np.maximum(ax, ay) + 1e-30)
    s = a * a
    r = a * (0.9998660 + s * (-0.3302995 + s * (0.1801410 + s * (-0.0851330 + s * 0.0208351))))
    r = np.where(ay > ax, math.pi / 2 - r, r)
    r = np.where(x < 0, math.pi - r, r)
    return np.where(y < 0, -r, r)


def measure(depth_mm, rays, R_hc, t_h, region: Region, range_min, range_max, floor_z, ceiling_z):
    d = depth_mm.astype(np.float64) * 0.001
    p = (rays.astype(np.float64) * d[..., None]) @ R_hc.T + t_h
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    fk = (z - region.z_min_m) / region.d_z_m
    rho = np.hypot(x, y)
    ok = (d >= range_min) & (d <= range_max) & (z <= floor_z) & (z >= ceiling_z) & (fk >= 0) & (fk < region.n_z) \
        & (rho < region.rho_max_m)
    i = (rho[ok] / region.d_rho_m).astype(int)
    j = np.minimum(((fast_atan2(y[ok], x[ok]) + math.pi) / region.d_psi_rad).astype(int), region.n_psi - 1)
    hits = np.zeros(region.shape, dtype=np.int64)
    np.add.at(hits, (i, j, fk[ok].astype(int)), 1)
    return hits


def block_statistics(depth_mm, block):
    h, w = depth_mm.shape
    tiles = depth_mm.reshape(h // block, block, w // block, block).swapaxes(1, 2).reshape(h // block, w // block, -1)
    valid = (tiles > 0).sum(axis=2)
    nearest = np.where(tiles > 0, tiles, 65535).min(axis=2) * 0.001
    return np.where(valid > 0, nearest, np.inf), valid


def bof_update(prob, hits, block_min, block_valid, R_ch, t_h, region, fx, fy, cx, cy, range_min, block,
               threshold, p_d, p_fa, eps, min_valid_fraction, margin, known=None, no_return_m=0.0,
               p_no_return=1.0):
    """(new prob, detected, free, new known): the kernel's rules, vectorised.

    Detections only beyond the minimum range; free space beyond it in blocks with enough valid pixels,
    and closer than it (in front of the camera) only in blocks whose pixels are all valid.
    """
    c = region.centres_h() - t_h
    pc = c @ R_ch.T
    with np.errstate(divide="ignore", invalid="ignore"):
        u = fx * pc[..., 0] / pc[..., 2] + cx
        v = fy * pc[..., 1] / pc[..., 2] + cy
    n_bv, n_bu = block_min.shape
    in_front = (pc[..., 2] > 0) & (u >= 0) & (v >= 0) & (u < n_bu * block) & (v < n_bv * block)
    beyond = pc[..., 2] >= range_min
    detected = in_front & beyond & (hits >= threshold[:, None, None])
    bu = np.clip(np.where(in_front, u, 0).astype(int) // block, 0, n_bu - 1)
    bv = np.clip(np.where(in_front, v, 0).astype(int) // block, 0, n_bv - 1)
    needed = np.where(beyond, min_valid_fraction * block * block, block * block)
    free = in_front & ~detected & (block_valid[bv, bu] >= needed) & (pc[..., 2] + margin < block_min[bv, bu])
    p = prob.astype(np.float64)
    p_det = p_d * p / (p_d * p + p_fa * (1 - p))
    p_free = (1 - p_d) * p / ((1 - p_d) * p + (1 - p_fa) * (1 - p))
    out = np.where(detected, p_det, np.where(free, p_free, p))
    in_front_of = in_front & ~detected & (pc[..., 2] + margin < block_min[bv, bu])
    rows = np.arange(n_bv)[:, None]
    lowest = np.where(block_valid > 0, rows, -1).max(axis=0)  # per column of blocks; -1: no return at all
    past_the_floor = bv < lowest[bu]
    open_space = in_front_of & ~free & past_the_floor & (pc[..., 2] <= no_return_m)
    new_known = None if known is None else np.where(detected, 0.0, np.where(free | open_space, 1.0, known))
    blank = open_space & beyond & past_the_floor & (block_valid[bv, bu] == 0) & (p_no_return < 1.0)
    p_blank = p_no_return * p / (p_no_return * p + (1 - p_fa) * (1 - p))
    out = np.where(blank, p_blank, out)
    return np.where(detected | free | blank, np.clip(out, eps, 1 - eps), p), detected, free, new_known


def footprint_free(known, region: Region, pose, radius, z_lo, z_hi):
    """The kernel mark_footprint_free: known = 1 inside the body (around the pose in the grid)."""
    c = region.centres_h()
    ex, ey = c[..., 0] - pose[0], c[..., 1] - pose[1]
    hx, hy = pose[3] * ex + pose[4] * ey, -pose[4] * ex + pose[3] * ey
    hz = c[..., 2] - pose[2]
    inside = (hx * hx + hy * hy < radius * radius) & (hz > z_lo) & (hz < z_hi)
    return np.where(inside, 1.0, known)


def sample(prob, region: Region, x, y, z, outside, nearest=False):
    """Trilinear interpolation with psi wrapping (vectorised over points); nearest bin if `nearest`."""
    n_rho, n_psi, n_z = prob.shape
    rho = np.hypot(x, y)
    out_of_s = (rho >= region.rho_max_m) | (z < region.z_min_m) | (z >= region.z_min_m + n_z * region.d_z_m)
    fr = np.clip(rho / region.d_rho_m - 0.5, 0, n_rho - 1)
    fp = (fast_atan2(y, x) + math.pi) / region.d_psi_rad - 0.5
    fz = np.clip((z - region.z_min_m) / region.d_z_m - 0.5, 0, n_z - 1)
    i0 = np.minimum(fr.astype(int), n_rho - 2)
    k0 = np.minimum(fz.astype(int), n_z - 2)
    jf = np.floor(fp)
    wr, wz, wp = fr - i0, fz - k0, fp - jf
    if nearest:
        wr, wz, wp = (wr >= 0.5) * 1.0, (wz >= 0.5) * 1.0, (wp >= 0.5) * 1.0
    j0 = jf.astype(int) % n_psi
    j1 = (j0 + 1) % n_psi
    i1, k1 = np.minimum(i0 + 1, n_rho - 1), np.minimum(k0 + 1, n_z - 1)
    P = prob.astype(np.float64)

    def lerp_z(i, j):
        return P[i, j, k0] * (1 - wz) + P[i, j, k1] * wz

    value = ((lerp_z(i0, j0) * (1 - wp) + lerp_z(i0, j1) * wp) * (1 - wr)
             + (lerp_z(i1, j0) * (1 - wp) + lerp_z(i1, j1) * wp) * wr)
    return np.where(out_of_s, outside, value)


def recentre(prob, region, dx, dy, dz, yaw, prior, eps, nearest=False):
    c = region.centres_h()
    cy_, sy_ = math.cos(yaw), math.sin(yaw)
    sx = cy_ * c[..., 0] - sy_ * c[..., 1] + dx
    sy = sy_ * c[..., 0] + cy_ * c[..., 1] + dy
    return np.clip(sample(prob, region, sx, sy, c[..., 2] + dz, prior, nearest), eps, 1 - eps)


def to_h(region, pose):
    c = region.centres_h()
    e = c - np.asarray(pose[:3])
    cos_h, sin_h = pose[3], pose[4]
    return np.stack([cos_h * e[..., 0] + sin_h * e[..., 1], -sin_h * e[..., 0] + cos_h * e[..., 1], e[..., 2]], axis=-1)


def collision_probability(prob, region, pose):
    h = to_h(region, pose)
    inside = (np.hypot(h[..., 0], h[..., 1]) < region.restricted_rho_m) & (h[..., 2] > region.restricted_z_min_m) \
        & (h[..., 2] < region.restricted_z_max_m)
    return 1.0 - np.prod(1.0 - prob[inside].astype(np.float64))


def repulsion(prob, region, pose, p_min, gain):
    h = to_h(region, pose)
    r = np.hypot(h[..., 0], h[..., 1])
    s_o = (r >= region.restricted_rho_m - region.boundary_width_m) & (r < region.restricted_rho_m) \
        & (h[..., 2] > region.restricted_z_min_m) & (h[..., 2] < region.restricted_z_max_m) & (prob > p_min) & (r > 0)
    p = prob[s_o].astype(np.float64)
    if len(p) == 0:
        return 0.0, 0.0
    joint = 1.0 - np.prod(1.0 - p)
    unit = h[s_o][:, :2] / r[s_o][:, None]
    return tuple(-gain * joint * (p[:, None] * unit).sum(axis=0) / p.sum())


def column_summary(prob, known, region, pose, reach, slices, floor_z, ceiling_z, p_occ, f_known, ring_half):
    """The kernel's column rows (x, y, half, occupied, unknown, occupied-at-the-end, unknown-at-the-end,
    occupied-on-the-way bits), in its scan order (ring, sector), written per slice for clarity."""
    h = to_h(region, pose)
    rows = []
    z = h[0, 0, :, 2]
    room = (z >= ceiling_z) & (z <= floor_z)
    for i in range(region.n_rho):
        for j in range(region.n_psi):
            x, y = h[i, j, 0, 0], h[i, j, 0, 1]
            if x * x + y * y > reach * reach:
                continue
            occupied, unknown = prob[i, j] > p_occ, (prob[i, j] <= p_occ) & (known[i, j] < f_known)
            bits = [0, 0, 0, 0, 0]
            for c, (lo, hi, klo, khi, elo, ehi, eklo, ekhi, vlo, vhi) in enumerate(slices):
                if (occupied & room & (z >= vlo) & (z <= vhi)).any():
                    bits[4] |= 1 << c
                band, known_band = room & (z >= lo) & (z <= hi), room & (z >= klo) & (z <= khi)
                end_band, end_known = room & (z >= elo) & (z <= ehi), room & (z >= eklo) & (z <= ekhi)
                if (occupied & band).any():
                    bits[0] |= 1 << c
                elif (unknown & known_band).any():
                    bits[1] |= 1 << c
                if (occupied & end_band).any():
                    bits[2] |= 1 << c
                elif (unknown & end_known).any():
                    bits[3] |= 1 << c
            if bits[0] or bits[1] or bits[3] or bits[4]:
                rows.append((x, y, ring_half[i], *bits))
    return np.array(rows).reshape(-1, 8)


def sweep(cols, directions, n_slices, r_plan, r_hard, r_squeeze, r_known, r_flank, flank_cos, r_front, r_body,
          standoff, view_cos, max_run, climb_run, end_unseen):
    """(l_free, l_end, l_known, l_squeeze): the kernel's straight-line runs, written point by point for clarity."""
    n = len(directions)
    l_free, l_end, l_known, l_squeeze = (np.full((n, n_slices), float(max_run)) for _ in range(4))
    beside = np.full((2, n, n_slices), float(max_run))  # squeeze columns right (0) and left (1) of the path
    narrow = np.full((2, n, n_slices), float(max_run))  # columns passed closer than the squeeze margin
    inside = np.zeros((2, n, n_slices), dtype=bool)  # such columns beside the body already

    def contact(a, lateral, radius):
        if abs(lateral) >= radius:
            return math.inf
        run = a - math.sqrt(radius * radius - lateral * lateral)
        return run if run >= 0 else (-1.0 if a > 0 else math.inf)

    for x, y, half, occ, unk, end, unk_end, _ in cols:
        occ, unk, end, unk_end = int(occ), int(unk), int(end), int(unk_end)
        dist = math.hypot(x, y)
        in_view = dist > 0 and x / dist > view_cos
        for d, psi in enumerate(directions):
            a = x * math.cos(psi) + y * math.sin(psi)
            if a <= -(r_plan + half):
                continue
            lateral = -x * math.sin(psi) + y * math.cos(psi)
            run_known = math.inf
            backward = math.cos(psi) <= flank_cos
            if abs(lateral) < (r_flank if backward else r_known) + half:
                on_centre_line = abs(lateral) < r_known + half
                front = r_front if on_centre_line else math.sqrt(max(r_front ** 2 - lateral ** 2, 0.0))
                if a > front:
                    run_known = a - front
                elif a > 0 and dist > r_body:
                    run_known = 0.0
            run = reached = squeeze = ahead_narrow = math.inf
            side = 1 if lateral > 0 else 0
            held_off = max(a - standoff, 0.0)  # stopped here, the camera still sees the column
            if occ:
                run = contact(a, lateral, r_plan + half)
                if 0 <= run < math.inf and abs(lateral) >= r_squeeze + half:
                    squeeze, run = run, math.inf  # passed with the squeeze margin: a passage if both sides
                elif 0 <= run < math.inf and abs(lateral) > half:
                    ahead_narrow = held_off  # passed closer: a passage too narrow if both sides, wait outside
                elif run < 0:
                    run = max(contact(a, lateral, r_hard + half), 0.0)
                reached = min(run, squeeze)  # where the body touches it: a climb must be done before that
                if in_view and run < math.inf:
                    run = min(run, held_off)
            alongside = occ and half < abs(lateral) < r_squeeze + half and -r_body <= a <= 0.0
            for c in range(n_slices):
                bit = 1 << c
                beyond, beyond_unknown = reached > climb_run[c], run_known > climb_run[c]
                if end & bit:
                    l_end[d, c] = min(l_end[d, c], run)
                if unk_end & bit and a > end_unseen:
                    l_end[d, c] = min(l_end[d, c], run_known)
                if (end if beyond else occ) & bit:
                    l_free[d, c] = min(l_free[d, c], run)
                    narrow[side, d, c] = min(narrow[side, d, c], ahead_narrow)
                    inside[side, d, c] |= alongside
                    if squeeze < math.inf:
                        stop = min(squeeze, held_off) if in_view else squeeze
                        beside[side, d, c] = min(beside[side, d, c], stop)
                    l_known[d, c] = min(l_known[d, c], run_known)
                if (unk_end if beyond_unknown else unk) & bit:
                    l_known[d, c] = min(l_known[d, c], run_known)
    too_narrow = (narrow[0] < max_run) & (narrow[1] < max_run) & ~(inside[0] & inside[1])  # unless already in
    l_free = np.where(too_narrow, np.minimum(l_free, narrow.max(axis=0)), l_free)
    both = (beside[0] < max_run) & (beside[1] < max_run)
    l_squeeze = np.where(both, beside.min(axis=0), l_squeeze)
    l_free = np.where(both, l_free, np.minimum(l_free, beside.min(axis=0)))
    return l_free, l_end, l_known, l_squeeze


def plan_raster(cols, cell_m, half_cells, r_hard, r_soft, unknown_blocks=True, soft_cost=1.0, goal=(1.0, 0.0),
                behind_m=math.inf):
    """The plan's raster and each cell's cost factor: 2 blocked (an occupied column's hard zone, factor
    the depth into the deepest one; or an unknown column, factor inf), 1 soft (within r_soft of an
    occupied column; factor 1 + (soft_cost - 1) f^2, f the depth into the deepest column's soft zone),
    0 free, 3 unknown where unknown does not block (the optimistic plan; soft and blocked win), blocked
    there too for columns more than behind_m behind the vehicle along the goal's direction."""
    n = 2 * half_cells + 1
    a, b = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    cx, cy = (a - half_cells) * cell_m, (b - half_cells) * cell_m
    grid = np.zeros((n, n), dtype=np.int8)
    factor = np.ones((n, n))
    for x, y, half, occ, unk, _, _, _ in cols:
        if int(occ) & 1:
            d = np.hypot(cx - x, cy - y)
            soft = (d < r_soft + half) & (grid != 2)
            f = (r_soft + half - d) / (r_soft - r_hard)
            factor = np.where(soft & (d >= r_hard + half), np.maximum(factor, 1.0 + (soft_cost - 1.0) * f * f), factor)
            hard = d < r_hard + half
            depth = r_hard + half - d
            factor = np.where(hard, np.where(grid == 2, np.maximum(factor, depth), depth), factor)
            grid = np.where(hard, 2, np.where(soft, 1, grid))
        elif int(unk) & 1:
            reach = half + 0.5 * cell_m
            inside = (np.abs(cx - x) <= reach + 1e-12) & (np.abs(cy - y) <= reach + 1e-12)
            behind = (x * goal[0] + y * goal[1]) / math.hypot(*goal) < -behind_m
            blocks = unknown_blocks or behind
            if blocks:
                grid, factor = np.where(inside, 2, grid), np.where(inside, math.inf, factor)
            else:
                grid = np.where(inside & (grid == 0), 3, grid)
    return grid, factor


def plan_distances(grid, cell_m, factor, unknown_cost=1.0, soft_cost=1.0):
    """Dijkstra from the centre cell over 8 neighbours (heapq): the path cost to every cell (inf: unreachable).
    A blocked cell is entered only from a blocked one (the centre's zone) whose depth (factor) is greater,
    at soft_cost times its length."""
    import heapq

    n = grid.shape[0]
    c = n // 2
    dist = np.full((n, n), math.inf)
    dist[c, c] = 0.0
    queue = [(0.0, c, c)]
    while queue:
        cost, a, b = heapq.heappop(queue)
        if cost > dist[a, b]:
            continue
        for da in (-1, 0, 1):
            for db in (-1, 0, 1):
                na, nb = a + da, b + db
                if not ((da or db) and 0 <= na < n and 0 <= nb < n):
                    continue
                if grid[na, nb] == 2 and not (grid[a, b] == 2 and factor[na, nb] < factor[a, b]):
                    continue
                cost_of = {1: factor[na, nb], 2: soft_cost, 3: unknown_cost}.get(int(grid[na, nb]), 1.0)
                step = (math.sqrt(2.0) if da and db else 1.0) * cell_m * cost_of
                if cost + step < dist[na, nb]:
                    dist[na, nb] = cost + step
                    heapq.heappush(queue, (cost + step, na, nb))
    return dist


def in_sight(cols, vx, vy, ux, uy, cell_m):
    """No occupied column (slice 0) within its half-diagonal of the segment from (vx, vy) to (ux, uy), short
    of the last 1.5 cells."""
    d = np.array([ux - vx, uy - vy])
    length = float(np.hypot(*d))
    if length <= 0.0:
        return True
    d /= length
    occ = cols[(cols[:, 3].astype(np.int64) & 1) != 0]
    p = occ[:, :2] - np.array([vx, vy])
    t = np.clip(p @ d, 0.0, max(length - 1.5 * cell_m, 0.0))
    gap = p - t[:, None] * d[None, :]
    return not np.any(np.hypot(gap[:, 0], gap[:, 1]) < occ[:, 2])


def viewpoint_scores(cols, grid, dist, cell_m, half_cells, ux, uy, r_min, r_max):
    """Each cell's viewpoint score (occupancy/_avoid_kernels.py: viewpoint): path cost plus distance to
    (ux, uy) for reachable free cells other than the vehicle's, between r_min and r_max from it and in
    sight of it (with ux NaN: the path cost of every reachable free cell); inf elsewhere."""
    n = 2 * half_cells + 1
    score = np.full((n, n), math.inf)
    for a in range(n):
        for b in range(n):
            if grid[a, b] != 0 or not np.isfinite(dist[a, b]) or (a == half_cells and b == half_cells):
                continue
            vx, vy = (a - half_cells) * cell_m, (b - half_cells) * cell_m
            if math.isnan(ux):
                score[a, b] = dist[a, b]
                continue
            r = math.hypot(ux - vx, uy - vy)
            if r_min <= r <= r_max and in_sight(cols, vx, vy, ux, uy, cell_m):
                score[a, b] = dist[a, b] + r
    return score


def surface_frame(depth_mm, rays, R_gc, t_g, range_min, range_max, floor_z, ceiling_z, baseline, edge):
    """(points (h, w, 3), valid (h, w), normals (h, w, 2)): the registration's surface frame, vectorised."""
    p, valid = surface_points(depth_mm, rays, R_gc, t_g, range_min, range_max, floor_z, ceiling_z)
    return p, valid, surface_normals(p, valid, baseline, edge)


def surface_points(depth_mm, rays, R_gc, t_g, range_min, range_max, floor_z, ceiling_z):
    d = depth_mm.astype(np.float64) * 0.001
    p = (rays.astype(np.float64) * d[..., None]) @ np.asarray(R_gc).T + t_g
    valid = (d >= range_min) & (d <= range_max) & (p[..., 2] <= floor_z) & (p[..., 2] >= ceiling_z)
    return p, valid


def surface_normals(p, valid, baseline, edge):
    normals = np.zeros(p.shape[:2] + (2,))
    b = baseline
    c = (slice(b, -b), slice(b, -b))
    centre, left, right = p[c], p[b:-b, :-2 * b], p[b:-b, 2 * b:]
    up, down = p[:-2 * b, b:-b], p[2 * b:, b:-b]
    ok = valid[c] & valid[b:-b, :-2 * b] & valid[b:-b, 2 * b:] & valid[:-2 * b, b:-b] & valid[2 * b:, b:-b]
    a, bb = right - centre, centre - left
    a2, b2 = (a * a).sum(-1), (bb * bb).sum(-1)
    ok &= (a2 <= edge * edge) & (b2 <= edge * edge)
    ok &= ((a - bb) ** 2).sum(-1) <= 0.25 * (a2 + b2)
    t = a + bb
    th2 = t[..., 0] ** 2 + t[..., 1] ** 2
    ok &= (th2 >= 1e-8) & (th2 >= 4.0 * t[..., 2] ** 2)
    v = down - up
    ok &= v[..., 2] ** 2 >= 4.0 * (v[..., 0] ** 2 + v[..., 1] ** 2)
    th = np.sqrt(np.where(ok, th2, 1.0))
    normals[c] = np.where(ok[..., None], np.stack([-t[..., 1] / th, t[..., 0] / th], axis=-1), 0.0)
    return normals


def surface_edges(depth_mm, p, valid, baseline, edge, jump, far, range_min, range_max):
    """(h, w) of +1 / -1 / 0: the kernel's edge points (a vertical surface ending toward +u / -u), vectorised."""
    h, w = valid.shape
    b = baseline
    d = depth_mm.astype(np.float64) * 0.001
    out = np.zeros((h, w))
    vs, us = np.mgrid[b:h - b, b:w - b]

    def at(dv, du):
        return vs + dv, us + du

    def close(a, c):
        return ((p[a] - p[c]) ** 2).sum(-1) <= edge * edge

    centre = (vs, us)
    base = valid[centre] & (d[centre] <= far) & valid[at(-b, 0)] & valid[at(b, 0)] \
        & close(at(-b, 0), centre) & close(at(b, 0), centre)
    for side in (-1, 1):  # +1 last: the kernel tries it first
        ok = base.copy()
        nothing = np.zeros_like(ok)
        for j in range(1, b + 1):
            ok &= valid[at(0, -side * j)] & close(at(0, -side * j), at(0, -side * (j - 1)))
            beyond = d[at(0, side * j)]
            ok &= (beyond == 0.0) | (beyond >= d[centre] + jump)
            nothing |= beyond == 0.0
        # nothing beyond may be the surface itself, closer than the minimum range or beyond the range; and
        # something farther must be farther than the surface's own step would put it (a grazing angle)
        behind = d[at(0, -side * b)]
        ahead = 2.0 * d[centre] - behind
        in_range = (ahead >= range_min + NEAR_MARGIN_M) & (ahead <= range_max - NEAR_MARGIN_M)
        ok &= ~(nothing & ~in_range)
        first = d[at(0, side)]
        ok &= (first == 0.0) | (first - d[centre] >= STEP_FACTOR * np.abs(d[centre] - behind) / b)
        out[b:h - b, b:w - b] = np.where(ok, side, out[b:h - b, b:w - b])
    return out


def frame_openings(points, edges, cam_xy, z_lo, z_hi, max_range_step, row_stride=1):
    """(k, 5) of centre x, centre y, width, axis x, axis y: the kernel's openings (consecutive ends +1 then -1 along a
    row, not adjacent, both in the height band, at similar ranges), row by row, vectorised per row."""
    found = []
    for v in range(0, edges.shape[0], row_stride):
        us = np.flatnonzero(edges[v])
        if us.size < 2:
            continue
        left, right = us[:-1], us[1:]
        pair = (edges[v, left] > 0) & (edges[v, right] < 0) & (right > left + 1)
        a, b = points[v, left[pair]], points[v, right[pair]]
        band = (a[:, 2] >= z_lo) & (a[:, 2] <= z_hi) & (b[:, 2] >= z_lo) & (b[:, 2] <= z_hi)
        ranges_a = np.hypot(a[:, 0] - cam_xy[0], a[:, 1] - cam_xy[1])
        ranges_b = np.hypot(b[:, 0] - cam_xy[0], b[:, 1] - cam_xy[1])
        width = np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1])
        keep = band & (np.abs(ranges_a - ranges_b) <= max_range_step) & (width > 0.0)
        a, b, width = a[keep], b[keep], width[keep]
        found.append(np.column_stack([0.5 * (a[:, 0] + b[:, 0]), 0.5 * (a[:, 1] + b[:, 1]), width,
                                      (b[:, 0] - a[:, 0]) / width, (b[:, 1] - a[:, 1]) / width]))
    return np.concatenate(found) if found else np.zeros((0, 5))


def cluster_openings(rows, radius, min_rows):
    """(k, 5): the kernel's greedy clustering of frame_openings' rows (medians, axes not normalised)."""
    found = []
    remaining = np.asarray(rows, dtype=np.float64)
    while len(remaining) >= min_rows:
        near = np.hypot(remaining[:, None, 0] - remaining[None, :, 0],
                        remaining[:, None, 1] - remaining[None, :, 1]) < radius
        counts = near.sum(axis=1)
        best = int(np.argmax(counts))
        if counts[best] < min_rows:
            break
        found.append(np.median(remaining[near[best]], axis=0))
        remaining = remaining[~near[best]]
    return np.array(found).reshape(-1, 5)


def register(points, valid, key_points, key_normals, R_kc, t_k, fx, fy, cx, cy, stride, min_information, min_ratio,
             gates, edges=None, key_edges=None, min_edges=np.inf, search=0):
    """(shift (2,), plane pairs, edge pairs, overlap): the kernel's iterations, vectorised."""
    h, w = valid.shape
    sample = np.zeros_like(valid)
    sample[::stride, ::stride] = True
    cur = points[valid & sample]
    rows = np.zeros_like(valid)
    rows[::stride, :] = True
    edge_at = (edges != 0) & rows if edges is not None else np.zeros_like(valid)
    cur_edge, cur_side = points[edge_at], (edges[edge_at] if edges is not None else np.zeros(0))
    t = np.zeros(2)
    pairs = n_edges = overlap = 0

    def project(q_points):
        q = (q_points - t_k) @ np.asarray(R_kc)
        front = q[:, 2] >= 0.1
        z = np.where(front, q[:, 2], 1.0)
        u = np.floor(fx * q[:, 0] / z + cx + 0.5).astype(int)
        v = np.floor(fy * q[:, 1] / z + cy + 0.5).astype(int)
        return front, u, v

    for gate in gates:
        p = cur + (t[0], t[1], 0.0)
        front, u, v = project(p)
        inside = front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        u, v = np.where(inside, u, 0), np.where(inside, v, 0)
        n, k = key_normals[v, u], key_points[v, u]
        e = k - p
        on_keyframe = inside & (n != 0.0).any(-1)  # lands on a keyframe point with a normal
        overlap = int(on_keyframe.sum())
        use = on_keyframe & ((e * e).sum(-1) <= gate * gate)
        n, e = n[use], e[use]
        pairs = int(use.sum())
        A = n.T @ n
        b = n.T @ (n * e[:, :2]).sum(-1)
        pe = cur_edge + (t[0], t[1], 0.0)
        front, u, v = project(pe)
        ok_row = front & (v >= 0) & (v < h)
        best = np.full(len(pe), gate * gate)
        best_e = np.zeros((len(pe), 2))
        found = np.zeros(len(pe), dtype=bool)
        for o in range(-search, search + 1):
            kk = u + o
            ok = ok_row & (kk >= 0) & (kk < w)
            kv, ku = np.where(ok, v, 0), np.where(ok, kk, 0)
            ok &= key_edges[kv, ku] == cur_side if key_edges is not None else False
            diff = key_points[kv, ku] - pe
            dist2 = (diff * diff).sum(-1)
            better = ok & (dist2 < best)
            best = np.where(better, dist2, best)
            best_e = np.where(better[:, None], diff[:, :2], best_e)
            found |= better
        n_edges = int(found.sum())
        A = A + n_edges * np.eye(2)
        b = b + best_e[found].sum(axis=0)
        lam, vec = np.linalg.eigh(A)
        if lam[1] < min_information:
            break
        t += vec[:, 1] * (vec[:, 1] @ b) / lam[1]
        if (lam[0] >= min_information and lam[0] >= min_ratio * lam[1]) or n_edges >= min_edges:
            t += vec[:, 0] * (vec[:, 0] @ b) / lam[0]
    return t, pairs, n_edges, overlap
