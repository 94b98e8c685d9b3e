"""numba kernels of the avoidance (occupancy/avoidance.py); only @kernel code lives here.

The avoidance works on columns: the bins of one ring and sector of S, summarised over the vertical
interval the body sweeps for each climb candidate ("slice"). A column row is
[x, y (H), half (its horizontal half-diagonal), occupied bits, unknown bits, occupied-at-the-end bits,
unknown-at-the-end bits, occupied-on-the-way-up-or-down bits], bit c for slice c.
NumPy references: occupancy/reference.py (tests only).
"""

from __future__ import annotations

import math

import numpy as np

from filters.jit import kernel

C_X, C_Y, C_HALF, C_OCC, C_UNK, C_OCC_END, C_UNK_END, C_OCC_VERT = range(8)
COLUMN_SIZE = 8


@kernel
def column_summary(prob, known, pose, reach, slices, floor_z, ceiling_z, p_occ, f_known, ring_rho, ring_half,
                   sector_cos, sector_sin, layer_z, out):
    """Columns within `reach` of the vehicle that hold something that is not known free, per slice.

    Slice c is a row of `slices`: (lo, hi) for obstacles over the whole climb, (lo, hi) for
    knowledge at the current height, (lo, hi) for obstacles and (lo, hi) for knowledge at the climb's
    end height, in H (z down). The column is occupied in slice c when one of its bins in the obstacle
    interval has p > p_occ (and "occupied at the end" likewise in the end interval: beyond where the
    climb is done, only that matters), else unknown when one of its bins in the knowledge interval
    (the body itself, without the margin: the camera cannot see the margin right beside the body) has
    known < f_known; "unknown at the end" likewise at the end height (not occupied there); "occupied
    on the way" in (lo, hi) of columns 8-9: what a climb in place passes through beyond the body. Bins below `floor_z`
    (the floor, with its margin) and above `ceiling_z` are not the vehicle's business. Only columns
    with some bit set are written; returns how many (all of them: `out` has a row per column).
    """
    n_rho, n_psi, n_z = prob.shape
    n_slices = slices.shape[0]
    offset = math.sqrt(pose[0] * pose[0] + pose[1] * pose[1])
    count = 0
    # Each slice's five intervals (the (lo, hi) pairs of its row, in order: obstacles over the climb,
    # knowledge here, obstacles and knowledge at the end height, obstacles on the way) as masks of
    # layers (n_z <= 62), and the layers any of them reaches.
    masks = np.zeros((5, n_slices), dtype=np.int64)
    k_first, k_last = n_z, -1
    for k in range(n_z):
        hz = layer_z[k] - pose[2]
        if not ceiling_z <= hz <= floor_z:
            continue
        for c in range(n_slices):
            for q in range(5):
                if slices[c, 2 * q] <= hz <= slices[c, 2 * q + 1]:
                    masks[q, c] |= np.int64(1) << k
                    k_first, k_last = min(k_first, k), max(k_last, k)
    band_mask, known_mask, end_mask, end_known_mask, vert_mask = masks[0], masks[1], masks[2], masks[3], masks[4]
    for i in range(n_rho):
        rho = ring_rho[i]
        if rho - ring_half[i] > reach + offset:
            break
        for j in range(n_psi):
            gx, gy = rho * sector_cos[j] - pose[0], rho * sector_sin[j] - pose[1]
            hx, hy = pose[3] * gx + pose[4] * gy, -pose[4] * gx + pose[3] * gy
            if hx * hx + hy * hy > reach * reach:
                continue
            # One pass over the layers any slice reaches: which are occupied, which unknown (bit k).
            occ_layers = 0
            unk_layers = 0
            for k in range(k_first, k_last + 1):
                if prob[i, j, k] > p_occ:
                    occ_layers |= 1 << k
                elif known[i, j, k] < f_known:
                    unk_layers |= 1 << k
            if occ_layers == 0 and unk_layers == 0:
                continue
            occ_bits = 0
            unk_bits = 0
            end_bits = 0
            unk_end_bits = 0
            vert_bits = 0
            for c in range(n_slices):
                if occ_layers & vert_mask[c]:
                    vert_bits |= 1 << c
                if occ_layers & band_mask[c]:
                    occ_bits |= 1 << c
                elif unk_layers & known_mask[c]:
                    unk_bits |= 1 << c
                if occ_layers & end_mask[c]:
                    end_bits |= 1 << c
                elif unk_layers & end_known_mask[c]:
                    unk_end_bits |= 1 << c
            if occ_bits or unk_bits or unk_end_bits or vert_bits:
                out[count, C_X] = hx
                out[count, C_Y] = hy
                out[count, C_HALF] = ring_half[i]
                out[count, C_OCC] = occ_bits
                out[count, C_UNK] = unk_bits
                out[count, C_OCC_END] = end_bits
                out[count, C_UNK_END] = unk_end_bits
                out[count, C_OCC_VERT] = vert_bits
                count += 1
    return count


@kernel
def _contact(a, lateral, radius):
    """How far a disc of `radius` moving along +a travels before it touches a point at (a, lateral):
    inf if it never does; -1 if it is already within `radius` and moving toward it."""
    if abs(lateral) >= radius:
        return math.inf
    run = a - math.sqrt(radius * radius - lateral * lateral)
    if run >= 0.0:
        return run
    return -1.0 if a > 0.0 else math.inf


@kernel
def sweep(cols, count, dir_cos, dir_sin, r_plan, r_hard, r_squeeze, r_known, r_flank, flank_cos, r_front, r_body,
          standoff, view_cos, max_run, climb_run, end_unseen, l_free, l_end, l_known, l_squeeze):
    """For every direction d and slice c: how far the body can move straight along d.

    l_free[d, c]: before a disc of r_plan + half touches an occupied column (one it is already within
    r_plan of may be approached to r_hard + half, so a vehicle a little too close can still slide away
    along it), and, for an occupied column in the camera's view (cosine of its bearing from X_H above
    `view_cos`) straight on the path, before coming closer than `standoff` along the path: the camera
    must keep seeing what the vehicle stopped in front of. l_known[d, c]: before the body's front
    (r_front ahead of its centre) reaches a column on its centre line (within r_known + half) that is
    not known free; for a direction turned away from X_H (its cosine at most `flank_cos`) the whole
    body's width (r_flank + half) must be, each column from where the body's surface reaches it. Both
    start at `max_run` (the edge of what the map can tell). A column the body reaches (the front, for
    knowledge) only after climb_run[c] of path, where slice c's climb is done, counts as occupied only
    if it is at the end height (and must be known free at the end height): a climb goes over what it has
    risen above by then. l_end[d, c]: how far the way is open at slice c's end height alone, obstacles
    and knowledge (beyond `end_unseen`: the camera sees too little right ahead at another height) both:
    is there a way up there, seen free? l_squeeze[d, c]: before the body comes within r_plan + half
    of a column it passes with at least r_squeeze + half, where such columns lie on both sides of the
    path (a passage narrower than the planning clearance, a door): those do not stop the motion, they
    slow it (the caller's squeeze speed). On one side only they stop it as any other column: an
    obstacle beside the path is passed with the planning clearance, not the hard margin. A passage
    too narrow for that (columns ahead passed closer than r_squeeze + half, off the centre line, on
    both sides) ends l_free `standoff` before its entrance (the first column of the side that begins
    later), in view or not: the vehicle waits in front of it, not at its margin with the body half
    inside, where the camera no longer sees the edges and the estimate's drift carried them onto it.
    Not once the body is inside such a passage (columns that close beside it, within r_body behind its
    centre, on both sides): there waiting is what lets the drift carry the edges onto it, and the way on
    (or back out) is the way out; the hard radius still holds each column off.
    """
    n_dir = dir_cos.shape[0]
    n_slices = l_free.shape[1]
    for d in range(n_dir):
        for c in range(n_slices):
            l_free[d, c] = max_run
            l_end[d, c] = max_run
            l_known[d, c] = max_run
            l_squeeze[d, c] = max_run
    beside = np.full((2, n_dir, n_slices), max_run)  # squeeze columns on the right (0) and left (1)
    narrow = np.full((2, n_dir, n_slices), max_run)  # columns passed closer than the squeeze margin, per side
    inside = np.zeros((2, n_dir, n_slices), dtype=np.bool_)  # such columns beside the body already, per side
    for o in range(count):
        x, y, half = cols[o, C_X], cols[o, C_Y], cols[o, C_HALF]
        occ_bits, unk_bits, end_bits = int(cols[o, C_OCC]), int(cols[o, C_UNK]), int(cols[o, C_OCC_END])
        unk_end_bits = int(cols[o, C_UNK_END])
        dist = math.sqrt(x * x + y * y)
        in_view = dist > 0.0 and x / dist > view_cos
        reach = r_plan + half
        for d in range(n_dir):
            c_d, s_d = dir_cos[d], dir_sin[d]
            a = x * c_d + y * s_d
            if a <= -reach:
                continue  # behind: moving along d only increases the distance
            lateral = -x * s_d + y * c_d
            # The body's front reaches a point of the centre line r_front before its centre does. A
            # point inside the body is where the body is (not a constraint); one between the body and
            # the front, ahead, stops the motion now (even out of the camera's view: excused there,
            # a sideways motion would ratchet into never-seen space bin by bin as the footprint
            # marking follows the body, and did, into the box of the sidestep scenes).
            # Backing away (at least flank_cos from X_H), a flank sweeps space the camera may never
            # have seen while the centre line runs through the band the body swept on its way in: the
            # whole width must be known free, each column from where the body's surface reaches it.
            # Forward and sideways the flanks sweep what the camera saw further back.
            run_known = math.inf
            if abs(lateral) < (r_flank if c_d <= flank_cos else r_known) + half:
                front = r_front
                if abs(lateral) >= r_known + half:
                    front = math.sqrt(max(r_front * r_front - lateral * lateral, 0.0))
                if a > front:
                    run_known = a - front
                elif a > 0.0 and dist > r_body:
                    run_known = 0.0
            if run_known == math.inf and (not occ_bits or abs(lateral) >= reach):
                continue  # this direction passes the column by
            if occ_bits:
                run = _contact(a, lateral, reach)
                squeeze = ahead_narrow = math.inf
                side = 1 if lateral > 0.0 else 0
                held_off = max(a - standoff, 0.0)  # stopped here, the camera still sees the column
                if 0.0 <= run < math.inf:
                    if abs(lateral) >= r_squeeze + half:
                        # Passed with the squeeze margin: if the path has such columns on both sides, entering
                        # their planning margin only slows the motion (a vehicle stopped at a door's margin
                        # stalled until drift took it in, then went through on drifted memory).
                        squeeze = run
                        run = math.inf
                    elif abs(lateral) > half:
                        # Passed closer than the squeeze margin, off the centre line: with such a column on
                        # the other side too, a passage too narrow to fly, whose edges the camera loses
                        # before the body reaches them. The vehicle waits in front of it, not inside it.
                        ahead_narrow = held_off
                elif run < 0.0:
                    run = _contact(a, lateral, r_hard + half)
                    run = 0.0 if run < 0.0 else run
                # The body reaches the column after `contact` of path: only a climb done by then
                # goes over it (the column's own distance would let the body's front in first).
                contact = min(run, squeeze)
                alongside = half < abs(lateral) < r_squeeze + half and -r_body <= a <= 0.0
                if in_view and run < math.inf:
                    run = min(run, held_off)
                for c in range(n_slices):
                    if end_bits & (1 << c) and run < l_end[d, c]:
                        l_end[d, c] = run
                    bits = end_bits if contact > climb_run[c] else occ_bits
                    if bits & (1 << c):
                        if run < l_free[d, c]:
                            l_free[d, c] = run
                        if ahead_narrow < narrow[side, d, c]:
                            narrow[side, d, c] = ahead_narrow
                        if alongside:
                            inside[side, d, c] = True
                        if squeeze < math.inf:
                            stop = min(squeeze, held_off) if in_view else squeeze
                            if stop < beside[side, d, c]:
                                beside[side, d, c] = stop
                        if run_known < l_known[d, c]:
                            l_known[d, c] = run_known
            if unk_bits or unk_end_bits:
                for c in range(n_slices):
                    beyond = run_known > climb_run[c]
                    if (unk_end_bits if beyond else unk_bits) & (1 << c) and run_known < l_known[d, c]:
                        l_known[d, c] = run_known
                    # Whether a way is open up there is judged on what the camera saw of it: just
                    # ahead at the end height is too steep for it, and gets seen (or refuses the
                    # motion) once the vehicle is up.
                    if unk_end_bits & (1 << c) and a > end_unseen and run_known < l_end[d, c]:
                        l_end[d, c] = run_known
    for d in range(n_dir):
        for c in range(n_slices):
            if narrow[0, d, c] < max_run and narrow[1, d, c] < max_run and not (inside[0, d, c] and inside[1, d, c]):
                l_free[d, c] = min(l_free[d, c], max(narrow[0, d, c], narrow[1, d, c]))
            right, left = beside[0, d, c], beside[1, d, c]
            if right < max_run and left < max_run:
                l_squeeze[d, c] = min(right, left)  # a passage: slowed from where it is entered
            elif min(right, left) < l_free[d, c]:
                l_free[d, c] = min(right, left)  # one side: stopped at the planning margin as before


@kernel
def _heap_push(heap_cost, heap_node, size, cost, node):
    i = size
    heap_cost[i] = cost
    heap_node[i] = node
    while i > 0:
        parent = (i - 1) // 2
        if heap_cost[parent] <= heap_cost[i]:
            break
        heap_cost[parent], heap_cost[i] = heap_cost[i], heap_cost[parent]
        heap_node[parent], heap_node[i] = heap_node[i], heap_node[parent]
        i = parent
    return size + 1


@kernel
def _heap_pop(heap_cost, heap_node, size):
    cost, node = heap_cost[0], heap_node[0]
    size -= 1
    heap_cost[0], heap_node[0] = heap_cost[size], heap_node[size]
    i = 0
    while True:
        left, right, smallest = 2 * i + 1, 2 * i + 2, i
        if left < size and heap_cost[left] < heap_cost[smallest]:
            smallest = left
        if right < size and heap_cost[right] < heap_cost[smallest]:
            smallest = right
        if smallest == i:
            break
        heap_cost[smallest], heap_cost[i] = heap_cost[i], heap_cost[smallest]
        heap_node[smallest], heap_node[i] = heap_node[i], heap_node[smallest]
        i = smallest
    return cost, node, size


@kernel
def plan(cols, count, cell_m, half_cells, r_hard, r_soft, soft_cost, unknown_cost, goal_x, goal_y, prev_x, prev_y,
         keep_m, kappa, min_gain_m, soft_gain_m, lookahead_m, unknown_from_m, unknown_blocks, behind_m, grid, factor,
         dist, length, pred, heap_cost, heap_node, out):
    """The way toward the operator's goal through space the map has seen free (slice 0), on a raster in H.

    A square raster of (2 half_cells + 1)^2 cells of cell_m around the vehicle: a cell within
    r_hard + half of an occupied column is blocked (2; its `factor` is its depth into that zone, the deepest
    column's), within r_soft + half it is soft (1) and costs
    `factor` times its length, 1 + (soft_cost - 1) f^2 with f its depth into that zone (0 at
    r_soft + half, 1 at r_hard + half; the deepest column counts): the plan keeps its distance where
    it can, and through a passage narrower than two soft zones takes its middle (a flat cost let it cut
    the corner at the hard radius, where the memory's drift took the body onto the edge); a cell on
    an unknown column is blocked
    too (a passage is one the map holds, not a hope) unless `unknown_blocks` is false (the optimistic
    plan: where might a way be, so that the camera can be turned to look; its unknown cells are 3,
    passable at `unknown_cost` times their length: a way past the seen end of a wall is likelier
    than one through the wall's unseen rest; but not those of columns more than behind_m behind the
    vehicle, measured along the goal's direction: a hope of a way back out through the never-seen
    part of a wall beside the start sent the vehicle to look behind it, where the search never
    looks). Dijkstra from the vehicle's cell (`dist` the path's
    cost, `length` its length; blocked cells only on the way out of the zone the vehicle is in, each
    step less deep, at soft_cost), then the target: the reachable unblocked cell with the least
    |cell - goal| + kappa * path length (the length, not the cost: a passage's soft cost chooses the
    path to a cell, not which cell), a soft cell only where it comes soft_gain_m closer to the goal (a
    step into a dead end's pocket, up to its wall's margin, is not a way: taken for one, it carried
    a vehicle whose camera was searching elsewhere onto the wall); the previous
    target (prev_x, prev_y; NaN for none) is kept while it qualifies and is no more than keep_m
    worse, so the side chosen around an obstacle does not flip. out = [found, target x, y, lookahead
    x, y, gain, unknown x, y]: found is 0 when no reachable cell comes min_gain_m closer to the goal
    than the vehicle is (no way). The lookahead point is the first point of the path lookahead_m along
    it (length, not cost: in a soft zone the cost put it a few centimetres off, a noisy direction);
    the unknown point the path's first unknown cell at least unknown_from_m from the vehicle (NaN if
    none): where to look (nearer, the camera cannot see it).
    """
    n = 2 * half_cells + 1
    for a in range(n):
        for b in range(n):
            grid[a, b] = 0
            factor[a, b] = 1.0
    span = half_cells * cell_m
    depth = r_soft - r_hard
    goal_d = math.sqrt(goal_x * goal_x + goal_y * goal_y)
    goal_norm = max(goal_d, 1e-9)
    for o in range(count):
        x, y, half = cols[o, C_X], cols[o, C_Y], cols[o, C_HALF]
        if not int(cols[o, C_OCC]) & 1:
            if int(cols[o, C_UNK]) & 1:  # unknown: the cells it covers are not a way (or only a hope)
                reach = half + 0.5 * cell_m
                lo_a = max(int(math.ceil((x - reach) / cell_m)) + half_cells, 0)
                hi_a = min(int(math.floor((x + reach) / cell_m)) + half_cells, n - 1)
                lo_b = max(int(math.ceil((y - reach) / cell_m)) + half_cells, 0)
                hi_b = min(int(math.floor((y + reach) / cell_m)) + half_cells, n - 1)
                behind = (x * goal_x + y * goal_y) / goal_norm < -behind_m
                for a in range(lo_a, hi_a + 1):
                    for b in range(lo_b, hi_b + 1):
                        if unknown_blocks or behind:
                            grid[a, b] = 2
                            factor[a, b] = math.inf  # never entered, not even to escape
                        elif grid[a, b] == 0:
                            grid[a, b] = 3
            continue
        outer = r_soft + half
        if abs(x) > span + outer or abs(y) > span + outer:
            continue
        hard2 = (r_hard + half) ** 2
        lo_a = max(int(math.floor((x - outer) / cell_m)) + half_cells, 0)
        hi_a = min(int(math.ceil((x + outer) / cell_m)) + half_cells, n - 1)
        lo_b = max(int(math.floor((y - outer) / cell_m)) + half_cells, 0)
        hi_b = min(int(math.ceil((y + outer) / cell_m)) + half_cells, n - 1)
        for a in range(lo_a, hi_a + 1):
            cx = (a - half_cells) * cell_m - x
            for b in range(lo_b, hi_b + 1):
                cy = (b - half_cells) * cell_m - y
                d2 = cx * cx + cy * cy
                if d2 < hard2:
                    into = r_hard + half - math.sqrt(d2)  # depth into the blocked zone
                    factor[a, b] = max(factor[a, b], into) if grid[a, b] == 2 else into
                    grid[a, b] = 2
                elif d2 < outer * outer and grid[a, b] != 2:
                    grid[a, b] = 1
                    f = (outer - math.sqrt(d2)) / depth
                    factor[a, b] = max(factor[a, b], 1.0 + (soft_cost - 1.0) * f * f)
    for a in range(n):
        for b in range(n):
            dist[a, b] = math.inf
            length[a, b] = math.inf
            pred[a, b] = -1
    start = half_cells * n + half_cells
    dist[half_cells, half_cells] = 0.0
    length[half_cells, half_cells] = 0.0
    size = _heap_push(heap_cost, heap_node, 0, 0.0, start)
    diagonal = math.sqrt(2.0) * cell_m
    while size > 0:
        cost, node, size = _heap_pop(heap_cost, heap_node, size)
        a, b = node // n, node % n
        if cost > dist[a, b]:
            continue
        for da in range(-1, 2):
            for db in range(-1, 2):
                if da == 0 and db == 0:
                    continue
                na, nb = a + da, b + db
                if na < 0 or nb < 0 or na >= n or nb >= n:
                    continue
                # A blocked cell is entered only on the way out of the blocked zone the vehicle is in
                # (from its own cell, or a blocked cell so entered), each step less deep: a vehicle the
                # memory's drift has put inside an edge's zone could plan no way at all, waited, and
                # the drift took it onto the edge.
                if grid[na, nb] == 2 and not (grid[a, b] == 2 and factor[na, nb] < factor[a, b]):
                    continue
                step = diagonal if da != 0 and db != 0 else cell_m
                weighted = step
                if grid[na, nb] == 2:
                    weighted *= soft_cost
                elif grid[na, nb] == 1:
                    weighted *= factor[na, nb]
                elif grid[na, nb] == 3:
                    weighted *= unknown_cost
                new = cost + weighted
                if new < dist[na, nb]:
                    dist[na, nb] = new
                    length[na, nb] = length[a, b] + step
                    pred[na, nb] = node
                    size = _heap_push(heap_cost, heap_node, size, new, na * n + nb)
    # Staying is the first candidate, whatever the vehicle's own cell: a way must score better (a long
    # path that gains less than kappa times its length is no way).
    best, best_score = start, goal_d
    for a in range(n):
        for b in range(n):
            score = _target_score(grid, length, a, b, half_cells, cell_m, goal_x, goal_y, goal_d, kappa, soft_gain_m)
            if score < best_score:
                best, best_score = a * n + b, score
    if not math.isnan(prev_x):
        pa, pb = int(round(prev_x / cell_m)) + half_cells, int(round(prev_y / cell_m)) + half_cells
        if 0 <= pa < n and 0 <= pb < n and _target_score(grid, length, pa, pb, half_cells, cell_m, goal_x, goal_y,
                                                         goal_d, kappa, soft_gain_m) <= best_score + keep_m:
            best = pa * n + pb
    ta, tb = best // n, best % n
    tx, ty = (ta - half_cells) * cell_m, (tb - half_cells) * cell_m
    gain = math.sqrt(goal_x * goal_x + goal_y * goal_y) - math.sqrt((tx - goal_x) ** 2 + (ty - goal_y) ** 2)
    out[0] = 1.0 if gain >= min_gain_m else 0.0
    out[1], out[2], out[5] = tx, ty, gain
    # Walk back from the target: the path's first unknown cell far enough off to be seen.
    look = _lookahead_node(length, pred, start, best, lookahead_m)
    node = best
    unknown = -1
    while node != start and node >= 0:
        a, b = node // n, node % n
        if grid[a, b] == 3:
            ux, uy = (a - half_cells) * cell_m, (b - half_cells) * cell_m
            if ux * ux + uy * uy >= unknown_from_m * unknown_from_m:
                unknown = node
        node = pred[a, b]
    la, lb = look // n, look % n
    out[3], out[4] = (la - half_cells) * cell_m, (lb - half_cells) * cell_m
    if unknown >= 0:
        out[6], out[7] = (unknown // n - half_cells) * cell_m, (unknown % n - half_cells) * cell_m
    else:
        out[6], out[7] = math.nan, math.nan


@kernel
def _target_score(grid, length, a, b, half_cells, cell_m, goal_x, goal_y, goal_d, kappa, soft_gain_m):
    """plan's score of cell (a, b) as its target: distance to the goal plus kappa times the path's length;
    inf where it cannot be one (unreachable, blocked: only passed on the way out, or soft without coming
    soft_gain_m closer to the goal)."""
    if length[a, b] == math.inf or grid[a, b] == 2:
        return math.inf
    gx, gy = (a - half_cells) * cell_m - goal_x, (b - half_cells) * cell_m - goal_y
    to_goal = math.sqrt(gx * gx + gy * gy)
    if grid[a, b] == 1 and goal_d - to_goal < soft_gain_m:
        return math.inf
    return to_goal + kappa * length[a, b]


@kernel
def _lookahead_node(length, pred, start, node, lookahead_m):
    """Walking the path back from `node` to `start`: its first node lookahead_m along (the node itself
    when the whole path is shorter)."""
    n = length.shape[1]
    look = node
    while node != start and node >= 0:
        if length[node // n, node % n] >= lookahead_m:
            look = node
        node = pred[node // n, node % n]
    return look


@kernel
def viewpoint(cols, count, cell_m, half_cells, grid, dist, length, pred, ux, uy, r_min, r_max, lookahead_m, out):
    """Where to go to see the point (ux, uy) (H): the cell of a seen-free plan's raster (`grid`, `dist`,
    `length`, `pred` as plan left them with unknown_blocks) that is reachable, free (0: outside every
    obstacle's soft zone, so the vehicle waits there with room around it), between r_min and r_max from
    the point and in sight of it (no occupied column of slice 0 within its half-diagonal of the segment,
    short of the point's own cell), with the least path cost plus distance to the point. With ux NaN:
    the nearest such free cell by path cost (a place to wait with room around it). out = [found, x, y,
    lookahead x, y] (route_to's).
    """
    n = 2 * half_cells + 1
    score = np.full(n * n, math.inf)
    anywhere = math.isnan(ux)
    for a in range(n):
        for b in range(n):
            if grid[a, b] != 0 or dist[a, b] == math.inf or (a == half_cells and b == half_cells):
                continue  # (the vehicle's own cell is free in the raster whatever is near it)
            if anywhere:
                score[a * n + b] = dist[a, b]
                continue
            vx, vy = (a - half_cells) * cell_m, (b - half_cells) * cell_m
            r = math.sqrt((ux - vx) ** 2 + (uy - vy) ** 2)
            if r_min <= r <= r_max:
                score[a * n + b] = dist[a, b] + r
    order = np.argsort(score)
    out[0] = 0.0
    for q in range(n * n):
        node = order[q]
        if score[node] == math.inf:
            return
        vx, vy = (node // n - half_cells) * cell_m, (node % n - half_cells) * cell_m
        if anywhere or _in_sight(cols, count, vx, vy, ux, uy, cell_m):
            route_to(grid, length, pred, half_cells, cell_m, vx, vy, lookahead_m, out)
            return


@kernel
def route_to(grid, length, pred, half_cells, cell_m, tx, ty, lookahead_m, out):
    """The seen-free path (plan's raster and path lengths, as in viewpoint) to the cell at (tx, ty) (H),
    if that cell is reachable and free (0). out = [found, x, y, lookahead x, y]: the cell, and the
    path's first point lookahead_m along it (the cell itself when nearer)."""
    n = 2 * half_cells + 1
    ta, tb = int(round(tx / cell_m)) + half_cells, int(round(ty / cell_m)) + half_cells
    out[0] = 0.0
    if not (0 <= ta < n and 0 <= tb < n) or grid[ta, tb] != 0 or length[ta, tb] == math.inf:
        return
    look = _lookahead_node(length, pred, half_cells * n + half_cells, ta * n + tb, lookahead_m)
    out[0] = 1.0
    out[1], out[2] = (ta - half_cells) * cell_m, (tb - half_cells) * cell_m
    out[3], out[4] = (look // n - half_cells) * cell_m, (look % n - half_cells) * cell_m


@kernel
def _in_sight(cols, count, vx, vy, ux, uy, cell_m):
    """No occupied column (slice 0) within its half-diagonal of the segment from (vx, vy) to (ux, uy),
    short of the target's own cell (whose neighbours may be the edge it lies beside)."""
    dx, dy = ux - vx, uy - vy
    length = math.sqrt(dx * dx + dy * dy)
    if length <= 0.0:
        return True
    dx, dy = dx / length, dy / length
    end = length - 1.5 * cell_m
    for o in range(count):
        if not int(cols[o, C_OCC]) & 1:
            continue
        px, py, half = cols[o, C_X] - vx, cols[o, C_Y] - vy, cols[o, C_HALF]
        t = min(max(px * dx + py * dy, 0.0), max(end, 0.0))
        ex, ey = px - t * dx, py - t * dy
        if ex * ex + ey * ey < half * half:
            return False
    return True
