"""numba kernels of the map's registration against a keyframe (occupancy/registration.py); only
@kernel code lives here. Plain-NumPy references: occupancy/reference.py.

A "surface frame" is a pooled depth frame turned into points of the grid frame, one per pixel, with
the horizontal normal of the vertical surface through each: float32 (7, n_pixels), rows x, y, z,
n_x, n_y, valid (1 = a point; its normal is (0, 0) where the pixel is not on a vertical surface), and
edge: +1 / -1 where a vertical surface ends there toward +u / -u in the image (a wall's end, a box's
side seen edge on), else 0.
"""

from __future__ import annotations

import math

import numpy as np

from filters.jit import kernel

# surface-frame constants
S_RANGE_MIN, S_RANGE_MAX, S_FLOOR_Z, S_CEILING_Z, S_BASELINE, S_EDGE, S_JUMP, S_EDGE_RANGE_MAX = range(8)
SURFACE_SIZE = 8
NEAR_MARGIN_M = 0.05
"""A surface that returns nothing beyond a point is not taken to end there where, continued as far
again as the baseline behind it, it would come within this of the minimum range or of the range
(surface_edges): it may be the surface itself, out of the camera's range."""
STEP_FACTOR = 3.0
"""A point is a surface's end only where the first pixel beyond it lies at least this many times the
surface's own step per pixel (over the baseline behind it) farther: a wall at a grazing angle steps
0.2 m per pixel, each pixel an "end" by the jump alone (surface_edges)."""

# registration constants: intrinsics of the pooled image, sampling, and the acceptance of a direction
R_FX, R_FY, R_CX, R_CY, R_STRIDE, R_MIN_INFORMATION, R_MIN_RATIO, R_MIN_EDGES, R_EDGE_SEARCH = range(9)
REGISTER_SIZE = 9
RESULT_SIZE = 8
"""register's result: t_x, t_y, plane pairs, points sampled, lambda_max, lambda_min, edge pairs, overlap."""


@kernel
def surface_points(depth_mm, ray_x, ray_y, R_gc, t_g, surf, out):
    """Every pixel of `depth_mm` (uint16 mm) as a point in the grid frame (p = R_gc (ray * d) + t_g),
    valid within the range and between floor and ceiling (H is z-down); no normals yet (all (0, 0))."""
    n = depth_mm.shape[0] * depth_mm.shape[1]
    depth = depth_mm.reshape(-1)
    range_min, range_max = surf[S_RANGE_MIN], surf[S_RANGE_MAX]
    floor_z, ceiling_z = surf[S_FLOOR_Z], surf[S_CEILING_Z]
    for p in range(n):
        d = depth[p] * 0.001
        rx, ry = ray_x[p] * d, ray_y[p] * d
        x = R_gc[0, 0] * rx + R_gc[0, 1] * ry + R_gc[0, 2] * d + t_g[0]
        y = R_gc[1, 0] * rx + R_gc[1, 1] * ry + R_gc[1, 2] * d + t_g[1]
        z = R_gc[2, 0] * rx + R_gc[2, 1] * ry + R_gc[2, 2] * d + t_g[2]
        out[0, p], out[1, p], out[2, p] = x, y, z
        out[3, p], out[4, p], out[6, p] = 0.0, 0.0, 0.0
        out[5, p] = 1.0 if (d >= range_min) and (d <= range_max) and (z <= floor_z) and (z >= ceiling_z) else 0.0


@kernel
def surface_normals(height, width, surf, out):
    """The horizontal normal of the vertical surface through each point of a surface frame (only a
    keyframe needs them: the current frame's points are paired with the keyframe's normals).

    The normal is taken across `baseline` pixels each side along the row: both neighbours valid, each
    within `edge` of the point and nearly in line with it (no corner, no depth edge), the row's tangent
    mostly horizontal; and the column's tangent mostly vertical (a wall, a box's side, a pillar: not the
    underside of a beam, whose points spread over an area of the floor plan, not along a line).
    """
    b = int(surf[S_BASELINE])
    edge2 = surf[S_EDGE] * surf[S_EDGE]
    for v in range(b, height - b):
        for u in range(b, width - b):
            p = v * width + u
            left, right, up, down = p - b, p + b, p - b * width, p + b * width
            if out[5, p] == 0.0 or out[5, left] == 0.0 or out[5, right] == 0.0 or out[5, up] == 0.0 \
                    or out[5, down] == 0.0:
                continue
            ax, ay, az = out[0, right] - out[0, p], out[1, right] - out[1, p], out[2, right] - out[2, p]
            bx, by, bz = out[0, p] - out[0, left], out[1, p] - out[1, left], out[2, p] - out[2, left]
            a2, b2 = ax * ax + ay * ay + az * az, bx * bx + by * by + bz * bz
            if a2 > edge2 or b2 > edge2:
                continue
            kx, ky, kz = ax - bx, ay - by, az - bz  # zero on a straight line through the three points
            if kx * kx + ky * ky + kz * kz > 0.25 * (a2 + b2):
                continue
            tx, ty, tz = ax + bx, ay + by, az + bz
            th2 = tx * tx + ty * ty
            if th2 < 1e-8 or th2 < 4.0 * tz * tz:
                continue
            vx, vy, vz = out[0, down] - out[0, up], out[1, down] - out[1, up], out[2, down] - out[2, up]
            if vz * vz < 4.0 * (vx * vx + vy * vy):
                continue
            th = math.sqrt(th2)
            out[3, p], out[4, p] = -ty / th, tx / th


@kernel
def surface_edges(depth_mm, surf, out):
    """Mark the points where a vertical surface ends along the image row (out[6] = +1 toward +u, -1 toward
    -u): on one side `baseline` pixels of the same surface (each within `edge` of the last), on the other
    the same number of pixels that return nothing or lie `jump` farther (the background past a wall's
    end; a nearer pixel is an occluder and the point no end of anything), and the column through the
    point the same surface too (a vertical edge, not a box's top). Not where the camera's own limits
    make the "end": nothing beyond where the surface, carried on, would be closer than the minimum range
    or beyond the range, nor a first pixel beyond that lies less than STEP_FACTOR times the surface's own
    step farther (a wall at a grazing angle). Only within `edge_range_max`: a far edge's pixel is
    centimetres wide. Returns the number of edge points. (Moving each half a pixel on
    along its surface, toward where the end lies between it and the next pixel, made it worse: the
    min-pooling already carries the surface into the pixel the end falls in, and the extrapolation
    adds the neighbours' noise; session 12, the 1.0 m door and the 1.2 m zig-zag over 10 seeds.)"""
    height, width = depth_mm.shape
    b = int(surf[S_BASELINE])
    edge2 = surf[S_EDGE] * surf[S_EDGE]
    jump, far = surf[S_JUMP], surf[S_EDGE_RANGE_MAX]
    count = 0
    for v in range(b, height - b):
        for u in range(b, width - b):
            p = v * width + u
            d = depth_mm[v, u] * 0.001
            if out[5, p] == 0.0 or d > far:
                continue
            for side in (1, -1):
                # Cheapest test first: on a continuous surface the next pixel already fails it.
                ok = True
                nothing = False
                for j in range(1, b + 1):  # nothing, or something farther, beyond it
                    dq = depth_mm[v, u + side * j] * 0.001
                    if dq == 0.0:
                        nothing = True
                    elif dq < d + jump:
                        ok = False
                        break
                if not ok:
                    continue
                # Such "ends" lie at a fixed place relative to the camera and move with it: registered
                # onto, they took the vehicle's true motion out of the map (0.12 m in 0.6 s in a door's
                # mouth, 0.36 m in a second looking along a wall; docs/occupancy.md, Registration).
                behind = depth_mm[v, u - side * b] * 0.001
                ahead = 2.0 * d - behind
                if nothing and not surf[S_RANGE_MIN] + NEAR_MARGIN_M <= ahead <= surf[S_RANGE_MAX] - NEAR_MARGIN_M:
                    continue
                first = depth_mm[v, u + side] * 0.001
                if first != 0.0 and first - d < STEP_FACTOR * abs(d - behind) / b:
                    continue
                for j in range(1, b + 1):  # the surface behind the point, continuous
                    q, q_prev = p - side * j, p - side * (j - 1)
                    if out[5, q] == 0.0:
                        ok = False
                        break
                    ex, ey, ez = out[0, q] - out[0, q_prev], out[1, q] - out[1, q_prev], out[2, q] - out[2, q_prev]
                    if ex * ex + ey * ey + ez * ez > edge2:
                        ok = False
                        break
                if not ok:
                    continue
                up, down = p - b * width, p + b * width  # the column through it: the same surface
                if out[5, up] == 0.0 or out[5, down] == 0.0:
                    break
                ux, uy, uz = out[0, up] - out[0, p], out[1, up] - out[1, p], out[2, up] - out[2, p]
                wx, wy, wz = out[0, down] - out[0, p], out[1, down] - out[1, p], out[2, down] - out[2, p]
                if ux * ux + uy * uy + uz * uz > edge2 or wx * wx + wy * wy + wz * wz > edge2:
                    break
                out[6, p] = side
                count += 1
                break
    return count


@kernel
def frame_openings(frame, height, width, row_stride, cam_x, cam_y, z_lo, z_hi, max_range_step, out):
    """Openings along the image rows of a surface frame with its ends marked (surface_edges): a surface
    that ends toward +u (an opening's left side in the image), then, with no other end marked between,
    one that ends toward -u (its right side), not adjacent, both with z in [z_lo, z_hi] and their
    horizontal ranges from the camera at (cam_x, cam_y) within `max_range_step` of each other (the two
    sides of one wall's gap, not a near pillar's side and a far wall's end). One row of `out` per such
    pair, in image order: centre x, centre y, width (the ends' horizontal distance), and the unit vector
    from the left end to the right one (the wall's direction across the opening). Returns how many (at
    most out.shape[0]). Every row_stride-th row."""
    count = 0
    for v in range(0, height, row_stride):
        left = -1
        for u in range(width):
            p = v * width + u
            mark = frame[6, p]
            if mark > 0.5:
                left = p if z_lo <= frame[2, p] <= z_hi else -1
            elif mark < -0.5:
                if left >= 0 and p > left + 1 and z_lo <= frame[2, p] <= z_hi and count < out.shape[0]:
                    r_left = math.hypot(frame[0, left] - cam_x, frame[1, left] - cam_y)
                    r_right = math.hypot(frame[0, p] - cam_x, frame[1, p] - cam_y)
                    ax, ay = frame[0, p] - frame[0, left], frame[1, p] - frame[1, left]
                    width_m = math.hypot(ax, ay)
                    if abs(r_left - r_right) <= max_range_step and width_m > 0.0:
                        out[count, 0] = 0.5 * (frame[0, left] + frame[0, p])
                        out[count, 1] = 0.5 * (frame[1, left] + frame[1, p])
                        out[count, 2] = width_m
                        out[count, 3], out[count, 4] = ax / width_m, ay / width_m
                        count += 1
                left = -1
    return count


@kernel
def cluster_openings(rows, n, radius, min_rows, out):
    """Openings from frame_openings' first n rows: the row with the most others' centres (within
    `radius`, itself included) among those not yet taken, the median of each field over those, which are
    then taken; again while at least `min_rows` are that close. One row of `out` per opening (the axis as
    the median's, not normalised); returns how many. O(n^2) in all: the counts are kept, not recounted."""
    taken = np.zeros(n, dtype=np.bool_)
    close = np.zeros(n, dtype=np.int64)
    r2 = radius * radius
    for i in range(n):
        for j in range(n):
            dx, dy = rows[i, 0] - rows[j, 0], rows[i, 1] - rows[j, 1]
            if dx * dx + dy * dy < r2:
                close[i] += 1
    found = 0
    members = np.empty((n, 5))
    while found < out.shape[0]:
        best, best_count = -1, 0
        for i in range(n):
            if not taken[i] and close[i] > best_count:
                best, best_count = i, close[i]
        if best_count < min_rows:
            break
        k = 0
        for j in range(n):
            dx, dy = rows[best, 0] - rows[j, 0], rows[best, 1] - rows[j, 1]
            if not taken[j] and dx * dx + dy * dy < r2:
                members[k] = rows[j]
                taken[j] = True
                k += 1
        for m in range(k):  # what is taken no longer counts toward the others
            for i in range(n):
                dx, dy = members[m, 0] - rows[i, 0], members[m, 1] - rows[i, 1]
                if not taken[i] and dx * dx + dy * dy < r2:
                    close[i] -= 1
        for f in range(5):
            out[found, f] = np.median(members[:k, f])
        found += 1
    return found


@kernel
def _project(R_kc_T, t_k, fx, fy, cx, cy, px, py, pz):
    """(in front, u, v): the keyframe camera's pixel nearest the grid-frame point (px, py, pz)."""
    dx, dy, dz = px - t_k[0], py - t_k[1], pz - t_k[2]
    qx = R_kc_T[0, 0] * dx + R_kc_T[0, 1] * dy + R_kc_T[0, 2] * dz
    qy = R_kc_T[1, 0] * dx + R_kc_T[1, 1] * dy + R_kc_T[1, 2] * dz
    qz = R_kc_T[2, 0] * dx + R_kc_T[2, 1] * dy + R_kc_T[2, 2] * dz
    if qz < 0.1:
        return False, 0, 0
    return True, int(math.floor(fx * qx / qz + cx + 0.5)), int(math.floor(fy * qy / qz + cy + 0.5))


@kernel
def register(current, keyframe, R_kc_T, t_k, width, height, reg, gates, result):
    """The horizontal shift t of the current surface frame onto the keyframe's (point to plane, and point
    to point at the ends of surfaces).

    Current points sampled every `stride` pixels, shifted by the estimate so far, are projected into the
    keyframe's image (its camera: R_kc_T = R_gc^T and t_k of that frame) and paired with the keyframe
    point there if it has a normal and lies within the iteration's gate. Each iteration solves
    sum (n n^T) dt = sum n (n . (k - p)) along the eigenvectors of the 2 x 2 information matrix whose
    eigenvalue (in pairs) is at least `min_information`, the weaker one also at least `min_ratio` of the
    stronger: a flat wall fixes the shift across it and says nothing along it (its normals' noise gives
    the other direction about 1 % of the information: corrected on that, the shift along the wall was
    noise). Edge points (a surface's end, in rows sampled every `stride`) pair with the keyframe's edge
    of the same side nearest in 3D within `edge_search` pixels of the row they project to, point to
    point (the information of both directions); `min_edges` such pairs fix the weaker direction
    whatever the planes' ratio. result: [t_x, t_y, plane pairs (last iteration), points sampled,
    lambda_max, lambda_min, edge pairs, overlap: the sampled points that land on a keyframe point with a
    normal, paired or not (how much of the keyframe's view is still in view, however far it drifted)].
    """
    fx, fy, cx, cy = reg[R_FX], reg[R_FY], reg[R_CX], reg[R_CY]
    stride, min_information, min_ratio = int(reg[R_STRIDE]), reg[R_MIN_INFORMATION], reg[R_MIN_RATIO]
    min_edges, search = reg[R_MIN_EDGES], int(reg[R_EDGE_SEARCH])
    tx, ty = 0.0, 0.0
    pairs, sampled, edges, overlap, lam_max, lam_min = 0, 0, 0, 0, 0.0, 0.0
    for it in range(gates.shape[0]):
        gate2 = gates[it] * gates[it]
        a00, a01, a11, b0, b1 = 0.0, 0.0, 0.0, 0.0, 0.0
        pairs, sampled, overlap = 0, 0, 0
        for v in range(0, height, stride):
            for u in range(0, width, stride):
                p = v * width + u
                if current[5, p] == 0.0:
                    continue
                sampled += 1
                px, py, pz = current[0, p] + tx, current[1, p] + ty, current[2, p]
                front, ku, kv = _project(R_kc_T, t_k, fx, fy, cx, cy, px, py, pz)
                if not front:
                    continue
                if ku < 0 or ku >= width or kv < 0 or kv >= height:
                    continue
                k = kv * width + ku
                nx, ny = keyframe[3, k], keyframe[4, k]
                if nx == 0.0 and ny == 0.0:
                    continue
                overlap += 1
                ex, ey, ez = keyframe[0, k] - px, keyframe[1, k] - py, keyframe[2, k] - pz
                if ex * ex + ey * ey + ez * ez > gate2:
                    continue
                r = nx * ex + ny * ey
                a00 += nx * nx
                a01 += nx * ny
                a11 += ny * ny
                b0 += nx * r
                b1 += ny * r
                pairs += 1
        # Edges: a wall's end fixes the shift along the wall too (point to point, both directions).
        edges = 0
        for v in range(0, height, stride):
            for u in range(width):
                p = v * width + u
                side = current[6, p]
                if side == 0.0:
                    continue
                px, py, pz = current[0, p] + tx, current[1, p] + ty, current[2, p]
                front, ku, kv = _project(R_kc_T, t_k, fx, fy, cx, cy, px, py, pz)
                if not front:
                    continue
                if kv < 0 or kv >= height:
                    continue
                best, best_k = gate2, -1
                for kk in range(max(0, ku - search), min(width, ku + search + 1)):
                    k = kv * width + kk
                    if keyframe[6, k] != side:
                        continue
                    ex, ey, ez = keyframe[0, k] - px, keyframe[1, k] - py, keyframe[2, k] - pz
                    dist2 = ex * ex + ey * ey + ez * ez
                    if dist2 < best:
                        best, best_k = dist2, k
                if best_k < 0:
                    continue
                a00 += 1.0
                a11 += 1.0
                b0 += keyframe[0, best_k] - px
                b1 += keyframe[1, best_k] - py
                edges += 1
        half_trace = 0.5 * (a00 + a11)
        root = math.sqrt(0.25 * (a00 - a11) * (a00 - a11) + a01 * a01)
        lam_max, lam_min = half_trace + root, half_trace - root
        if lam_max < min_information:
            break
        # The eigenvector of lam_max: the better conditioned of the two forms.
        e1x, e1y = a01, lam_max - a00
        f1x, f1y = lam_max - a11, a01
        if e1x * e1x + e1y * e1y < f1x * f1x + f1y * f1y:
            e1x, e1y = f1x, f1y
        norm = math.sqrt(e1x * e1x + e1y * e1y)
        if norm < 1e-12:  # isotropic: any pair of axes are eigenvectors
            e1x, e1y = 1.0, 0.0
        else:
            e1x, e1y = e1x / norm, e1y / norm
        step = (e1x * b0 + e1y * b1) / lam_max
        tx += step * e1x
        ty += step * e1y
        if (lam_min >= min_information and lam_min >= min_ratio * lam_max) or edges >= min_edges:
            e2x, e2y = -e1y, e1x
            step = (e2x * b0 + e2y * b1) / lam_min
            tx += step * e2x
            ty += step * e2y
    result[0], result[1], result[2], result[3] = tx, ty, pairs, sampled
    result[4], result[5], result[6], result[7] = lam_max, lam_min, edges, overlap


@kernel
def shift_frame(frame, dx, dy):
    """Move a surface frame's points by (dx, dy) (the pose correction applied to the frame that measured it)."""
    n = frame.shape[1]
    for p in range(n):
        frame[0, p] += np.float32(dx)
        frame[1, p] += np.float32(dy)


@kernel
def transform_frame(frame, c, s, ox, oy, oz):
    """Re-express a surface frame in a re-centred grid: p' = R(-heading) (p - offset), normals rotated."""
    n = frame.shape[1]
    for p in range(n):
        x, y = frame[0, p] - ox, frame[1, p] - oy
        frame[0, p], frame[1, p] = c * x + s * y, -s * x + c * y
        frame[2, p] -= oz
        nx, ny = frame[3, p], frame[4, p]
        frame[3, p], frame[4, p] = c * nx + s * ny, -s * nx + c * ny
