"""numba kernels of the simulator's depth renderer (sim/depth_camera.py); only @kernel code lives here.

The wrapper (sim/depth_camera.DepthRenderer) checks shapes and dtypes once and computes, in NumPy,
everything these kernels must agree with bit for bit: the world direction of each pixel's ray
(`directions`, (3, n_pixels), the ray at unit camera depth) and its component-wise reciprocal
(`inv_directions`, (3, n_pixels)), one contiguous row per axis so that the loops over a row of
pixels vectorise. With those shared, the axis-aligned slab test below uses only subtractions,
multiplications, comparisons and selections, so the project's fastmath flags (arcp, contract) have
nothing to rewrite and the depths equal the NumPy reference's exactly. Rotated boxes rotate the ray
into the box frame here, where `contract` may fuse a multiply-add: they agree to about 1 ulp.

Box arrays, NED metres:
- `aligned_ned_m` (n_aligned, 6): min x, y, z, max x, y, z.
- `rotated_ned_m` (n_rotated, 8): centre x, y, z, half extents x, y, z (box frame), cos yaw, sin yaw;
  a world point p is at R_z(yaw)^T (p - centre) in the box frame.
- `corners_ned_m` (n_boxes, 8, 3), aligned boxes first: corner i has bit 0 of i set on the box's +x
  side, bit 1 on +y, bit 2 on +z, so corners i and i | bit share an edge.
- `frames_ned_m` (n_boxes, 8): every box as centre, half extents, cos yaw, sin yaw (aligned: 1, 0).
- `bounds_px` (n_boxes, 4) int64: u0, u1, v0, v1, the half-open pixel rectangle outside of which
  the box cannot be hit (empty when u0 >= u1 or v0 >= v1).
"""

from __future__ import annotations

import math

import numpy as np

from filters.jit import kernel

B_U0, B_U1, B_V0, B_V1 = range(4)
BOUNDS_SIZE = 4
MARGIN_PX = 2
"""Pixels added around a box's projected rectangle: covers float32 rays and rounding (~1e-5 px)."""


@kernel
def pixel_bounds(corners_ned_m: np.ndarray, frames_ned_m: np.ndarray, origin_ned_m: np.ndarray, R_c_w: np.ndarray,
                 fx: float, fy: float, cx: float, cy: float, width: int, height: int, near_m: float, guard_m: float,
                 bounds_px: np.ndarray) -> None:
    """The rectangle of pixels whose rays may hit each box: a cull, so that a box costs its screen area.

    A hit at ray parameter t lies at camera depth t (rays have unit camera z) and at distance at
    least the camera's distance to the box. A box at least `guard_m` (= 2 near_m max|ray|) away can
    therefore only be hit at depths >= 2 near_m, inside box and {z_c >= near_m}: the rectangle is
    the bounding box of that convex polytope's projection (its vertices are the corners in front of
    the plane and the crossings of the edges through it), widened by MARGIN_PX. A box closer than
    `guard_m`, or containing the camera, gets the whole image: hits at depths near 0 must still
    occlude what is behind them, exactly as in the reference. A box wholly behind gets nothing.
    """
    n_boxes = corners_ned_m.shape[0]
    xc = np.empty(8)
    yc = np.empty(8)
    zc = np.empty(8)
    for b in range(n_boxes):
        rx = origin_ned_m[0] - frames_ned_m[b, 0]
        ry = origin_ned_m[1] - frames_ned_m[b, 1]
        rz = origin_ned_m[2] - frames_ned_m[b, 2]
        c, s = frames_ned_m[b, 6], frames_ned_m[b, 7]
        ox = max(abs(c * rx + s * ry) - abs(frames_ned_m[b, 3]), 0.0)
        oy = max(abs(c * ry - s * rx) - abs(frames_ned_m[b, 4]), 0.0)
        oz = max(abs(rz) - abs(frames_ned_m[b, 5]), 0.0)
        if ox * ox + oy * oy + oz * oz < guard_m * guard_m:
            bounds_px[b, B_U0], bounds_px[b, B_U1], bounds_px[b, B_V0], bounds_px[b, B_V1] = 0, width, 0, height
            continue
        for i in range(8):
            px = corners_ned_m[b, i, 0] - origin_ned_m[0]
            py = corners_ned_m[b, i, 1] - origin_ned_m[1]
            pz = corners_ned_m[b, i, 2] - origin_ned_m[2]
            xc[i] = R_c_w[0, 0] * px + R_c_w[0, 1] * py + R_c_w[0, 2] * pz
            yc[i] = R_c_w[1, 0] * px + R_c_w[1, 1] * py + R_c_w[1, 2] * pz
            zc[i] = R_c_w[2, 0] * px + R_c_w[2, 1] * py + R_c_w[2, 2] * pz
        u_lo, u_hi, v_lo, v_hi = np.inf, -np.inf, np.inf, -np.inf
        for i in range(8):
            if zc[i] >= near_m:
                u, v = fx * xc[i] / zc[i] + cx, fy * yc[i] / zc[i] + cy
                u_lo, u_hi, v_lo, v_hi = min(u_lo, u), max(u_hi, u), min(v_lo, v), max(v_hi, v)
            for bit in (1, 2, 4):
                j = i | bit
                if j == i or (zc[i] - near_m) * (zc[j] - near_m) >= 0.0:
                    continue  # not an edge from i, or it does not cross the plane z_c = near_m
                w = (near_m - zc[i]) / (zc[j] - zc[i])
                u = fx * (xc[i] + w * (xc[j] - xc[i])) / near_m + cx
                v = fy * (yc[i] + w * (yc[j] - yc[i])) / near_m + cy
                u_lo, u_hi, v_lo, v_hi = min(u_lo, u), max(u_hi, u), min(v_lo, v), max(v_hi, v)
        if u_lo > u_hi:  # wholly behind the plane
            bounds_px[b, B_U0], bounds_px[b, B_U1], bounds_px[b, B_V0], bounds_px[b, B_V1] = 0, 0, 0, 0
            continue
        bounds_px[b, B_U0], bounds_px[b, B_U1] = _pixel_span(u_lo, u_hi, width)
        bounds_px[b, B_V0], bounds_px[b, B_V1] = _pixel_span(v_lo, v_hi, height)


@kernel
def _pixel_span(lo: float, hi: float, size: int) -> tuple[int, int]:
    """The half-open pixel range [first, last) covering [lo, hi] plus MARGIN_PX, within [0, size).

    Clamped as floats before the conversion to int: a vertex just in front of the clipping plane
    projects arbitrarily far outside the image.
    """
    reach = MARGIN_PX + 1.0  # beyond this outside the image, the margin cannot bring a pixel back
    lo = min(max(lo, -reach), size + reach)
    hi = min(max(hi, -reach), size + reach)
    first = min(max(int(math.floor(lo)) - MARGIN_PX, 0), size)
    last = min(max(int(math.ceil(hi)) + MARGIN_PX + 1, 0), size)
    return first, last


@kernel
def _slab_axis(lo: float, hi: float, near: float, far: float) -> tuple[float, float]:
    """One axis of the slab test: narrow [near, far] by the ray's interval [min, max](lo, hi) on it.

    An axis where lo or hi is NaN (0 * inf: the ray parallel to the faces and the origin on one of
    their planes) is skipped, as np.nanmax/np.nanmin skip it in the reference. Written as selects
    (no branch), so that the loops over pixels vectorise; every value is one of its inputs, exact.
    """
    usable = (lo == lo) & (hi == hi)
    entry = lo if lo < hi else hi
    leave = hi if lo < hi else lo
    near = entry if usable & (entry > near) else near
    far = leave if usable & (leave < far) else far
    return near, far


@kernel
def _nearer(depth: float, candidate: float) -> float:
    """min(depth, candidate) as a select (a depth is never NaN)."""
    return candidate if candidate < depth else depth


@kernel
def _entry_depth(near: float, far: float) -> float:
    """The entry depth of a ray that enters the box in front of the camera, inf otherwise.

    The reference's hit: far >= max(near, 0) and near > 0, which is far >= near > 0. A camera
    inside a box (near < 0) does not see it; with no usable axis near stays -inf: no hit.
    """
    return near if (near > 0.0) & (far >= near) else np.inf


@kernel
def ray_depth(origin_ned_m: np.ndarray, directions: np.ndarray, inv_directions: np.ndarray, aligned_ned_m: np.ndarray,
              rotated_ned_m: np.ndarray, bounds_px: np.ndarray, has_floor: bool, floor_z_m: float, width: int,
              depth_m: np.ndarray) -> None:
    """Per pixel, the camera depth (= ray parameter) of the nearest box or floor hit, inf for none.

    Row by row, so that a row's depths stay in cache while every box whose rectangle spans the row
    narrows them; the result, a minimum over boxes, does not depend on the order of the boxes.
    Axis-aligned: t = (corner - origin) * (1 / d) per axis, as in the reference. Rotated: the ray
    in the box frame, d_b = R_z(yaw)^T d, with its own reciprocals (z is unchanged by the yaw).
    The floor: t = (floor_z - origin_z) * (1 / d_z) where positive and nearer.
    """
    n_pixels = depth_m.shape[0]
    height = n_pixels // width
    n_aligned = aligned_ned_m.shape[0]
    n_rotated = rotated_ned_m.shape[0]
    inv_x, inv_y, inv_z = inv_directions[0], inv_directions[1], inv_directions[2]
    ox, oy, oz = origin_ned_m[0], origin_ned_m[1], origin_ned_m[2]
    depth_m[:] = np.inf
    for v in range(height):
        row = v * width
        for b in range(n_aligned):
            if v < bounds_px[b, B_V0] or v >= bounds_px[b, B_V1]:
                continue
            ax, ay, az = aligned_ned_m[b, 0] - ox, aligned_ned_m[b, 1] - oy, aligned_ned_m[b, 2] - oz
            bx, by, bz = aligned_ned_m[b, 3] - ox, aligned_ned_m[b, 4] - oy, aligned_ned_m[b, 5] - oz
            # slices, then a loop from 0: an index that cannot be negative lets the loop vectorise
            p0, p1 = row + bounds_px[b, B_U0], row + bounds_px[b, B_U1]
            span_x, span_y, span_z, span = inv_x[p0:p1], inv_y[p0:p1], inv_z[p0:p1], depth_m[p0:p1]
            for q in range(span.shape[0]):
                ix, iy, iz = span_x[q], span_y[q], span_z[q]
                near, far = _slab_axis(ax * ix, bx * ix, -np.inf, np.inf)
                near, far = _slab_axis(ay * iy, by * iy, near, far)
                near, far = _slab_axis(az * iz, bz * iz, near, far)
                span[q] = _nearer(span[q], _entry_depth(near, far))
        for r in range(n_rotated):
            b = n_aligned + r
            if v < bounds_px[b, B_V0] or v >= bounds_px[b, B_V1]:
                continue
            c, s = rotated_ned_m[r, 6], rotated_ned_m[r, 7]
            hx, hy, hz = rotated_ned_m[r, 3], rotated_ned_m[r, 4], rotated_ned_m[r, 5]
            rx, ry, rz = ox - rotated_ned_m[r, 0], oy - rotated_ned_m[r, 1], oz - rotated_ned_m[r, 2]
            bx, by = c * rx + s * ry, c * ry - s * rx  # the origin in the box frame
            lx, ux, ly, uy, lz, uz = -hx - bx, hx - bx, -hy - by, hy - by, -hz - rz, hz - rz
            p0, p1 = row + bounds_px[b, B_U0], row + bounds_px[b, B_U1]
            span_dx, span_dy, span_z, span = directions[0, p0:p1], directions[1, p0:p1], inv_z[p0:p1], depth_m[p0:p1]
            for q in range(span.shape[0]):
                dx, dy = span_dx[q], span_dy[q]
                ix, iy, iz = 1.0 / (c * dx + s * dy), 1.0 / (c * dy - s * dx), span_z[q]
                near, far = _slab_axis(lx * ix, ux * ix, -np.inf, np.inf)
                near, far = _slab_axis(ly * iy, uy * iy, near, far)
                near, far = _slab_axis(lz * iz, uz * iz, near, far)
                span[q] = _nearer(span[q], _entry_depth(near, far))
        if has_floor:
            fz = floor_z_m - oz
            span_z, span = inv_z[row:row + width], depth_m[row:row + width]
            for q in range(width):
                t = fz * span_z[q]
                span[q] = t if (t > 0.0) & (t < span[q]) else span[q]


@kernel
def scale_noise(depth_m: np.ndarray, normal: np.ndarray, noise_m_per_m2: float) -> None:
    """normal <- normal * noise_m_per_m2 * d^2 in place (d = 0 where no hit): the noise to add, in m.

    The reference's product in its order. It is a kernel of its own, not a step of finish_mm, so that
    `contract` cannot fuse it with the addition into one rounding (the reference rounds twice).
    """
    for p in range(depth_m.shape[0]):
        d = depth_m[p]
        w = d if math.isfinite(d) else 0.0
        normal[p] = (normal[p] * noise_m_per_m2) * (w * w)


@kernel
def finish_mm(depth_m: np.ndarray, noise_m: np.ndarray, uniform: np.ndarray, invalid_fraction: float,
              range_min_m: float, range_max_m: float, depth_mm: np.ndarray) -> None:
    """Depth (m) plus noise -> uint16 mm as the reference's NumPy finish: 0 unless finite, within
    [range_min, range_max] and not dropped (uniform draw < invalid_fraction); rounded half to even
    (np.round). `noise_m` or `uniform` of length 0: no noise, no dropped pixels.
    """
    has_noise = noise_m.shape[0] > 0
    has_drops = uniform.shape[0] > 0
    for p in range(depth_m.shape[0]):
        d = depth_m[p]
        if has_noise:
            d = d + noise_m[p]
        valid = math.isfinite(d) and d >= range_min_m and d <= range_max_m
        if has_drops and uniform[p] < invalid_fraction:
            valid = False
        depth_mm[p] = np.uint16(np.rint(d * 1000.0)) if valid else np.uint16(0)
