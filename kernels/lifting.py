"""Lifting kernels: the signed clearance phi_k of every cell for every orientation slice theta_k.

Paper section "Geometry-Aware Poisson Safety Function": C(theta) = C0 (-) R(theta). For a robot
centred at cell centre c with yaw theta_k, the signed clearance is

    phi_k(c) = min over obstacles o of  sd_F(R(theta_k)^T (p_o - c)) - r_o   (metres),

where sd_F is the footprint's exact signed distance (rounded polygon) and each obstacle is a disc of
centre p_o and radius r_o: an occupied cell is its circumscribed disc (r_o = res / sqrt(2),
conservative), an analytic ball is itself. phi <= 0 exactly where the robot collides.

Arrays carry a leading world dimension; grids are [world, k, iy, ix]. Positions are in the map frame
(origin at the lower-left corner of cell [0, 0]), metres; rotated footprint vertices come per slice,
already rotated by theta_k into the world-aligned frame, so sd_F(R^T q) = sd_{R F}(q).
"""

import warp as wp


@wp.func
def sd_polygon(verts: wp.array2d(dtype=wp.vec2), k: int, n: int, q: wp.vec2):
    """Signed distance of q to the polygon verts[k, 0:n] (n = 1 a point, n = 2 a segment); < 0 inside."""
    if n == 1:
        return wp.length(q - verts[k, 0])
    best = float(1.0e30)
    inside = int(0)
    m = n
    if n == 2:
        m = 1
    for i in range(m):
        a = verts[k, i]
        j = i + 1
        if j == n:
            j = 0
        b = verts[k, j]
        e = b - a
        t = wp.clamp(wp.dot(q - a, e) / wp.max(wp.dot(e, e), 1.0e-30), 0.0, 1.0)
        best = wp.min(best, wp.length(q - (a + t * e)))
        if n >= 3:
            if (a[1] > q[1]) != (b[1] > q[1]):
                xint = a[0] + (q[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
                if q[0] < xint:
                    inside = 1 - inside
    if inside == 1:
        return -best
    return best


@wp.kernel
def init_clearance(
    # In:
    lanes: int,
    resolution: float,
    clamp_value: float,
    occupancy: wp.array3d(dtype=float),
    # Out:
    phi_out: wp.array4d(dtype=float),
):
    """Start every slice at the clamp value; occupied cells (> 0.5, or NaN: conservative) at -res/sqrt(2)
    (their own disc). Launch over [w, k, iy, lanes]: lane i does cells ix = i, i + lanes, ... (``lanes``: nx on CUDA, a
    thread a cell; 1 on the CPU, a thread a row: Warp's cost per CPU thread exceeds a cell's)."""
    w, k, iy, lane = wp.tid()
    for ix in range(lane, phi_out.shape[3], lanes):
        v = clamp_value
        if not (occupancy[w, iy, ix] <= 0.5):  # NaN counts as occupied
            v = -0.70710678 * resolution
        phi_out[w, k, iy, ix] = v


@wp.kernel
def compact_boundary(
    # In:
    occupancy: wp.array3d(dtype=float),
    # Out:
    count_out: wp.array(dtype=int),
    cells_out: wp.array2d(dtype=wp.vec2i),
):
    """List the occupied cells with a free 4-neighbour or on the window edge (the boundary of S). Launch over [w, iy, ix]."""
    w, iy, ix = wp.tid()
    if occupancy[w, iy, ix] <= 0.5:
        return
    ny = occupancy.shape[1]
    nx = occupancy.shape[2]
    edge = ix == 0 or iy == 0 or ix == nx - 1 or iy == ny - 1
    if not edge:
        if not (occupancy[w, iy, ix - 1] <= 0.5 or occupancy[w, iy, ix + 1] <= 0.5
                or occupancy[w, iy - 1, ix] <= 0.5 or occupancy[w, iy + 1, ix] <= 0.5):
            return
    slot = wp.atomic_add(count_out, w, 1)
    cells_out[w, slot] = wp.vec2i(ix, iy)


@wp.func
def row_interval(edges: wp.array2d(dtype=wp.vec3), verts: wp.array2d(dtype=wp.vec2), k: int, n: int, kind: int,
                 qy: float, offset: float):
    """Interval [lo, hi] of q_x on the row q_y where q lies in the footprint polygon offset by ``offset``
    (kind 1: a convex polygon, each half-plane n.q <= d moved by offset; kind 2: one vertex, the disc of
    radius ``offset`` around it). lo > hi: empty."""
    lo = float(-1.0e30)
    hi = float(1.0e30)
    if kind == 2:
        v = verts[k, 0]
        dy = qy - v[1]
        if offset < 0.0 or wp.abs(dy) > offset:
            return float(1.0), float(-1.0)
        half = wp.sqrt(offset * offset - dy * dy)
        return v[0] - half, v[0] + half
    for e in range(n):
        h = edges[k, e]
        rhs = h[2] + offset - h[1] * qy
        if wp.abs(h[0]) < 1.0e-9:
            if rhs < 0.0:
                return float(1.0), float(-1.0)
        elif h[0] > 0.0:
            hi = wp.min(hi, rhs / h[0])
        else:
            lo = wp.max(lo, rhs / h[0])
    return lo, hi


@wp.func
def sweep_boundary_cell(resolution: float, clamp_value: float, num_vertices: int, radius: float, kind: int,
                        inner_offset: float, outer_offset: float, verts: wp.array2d(dtype=wp.vec2),
                        edges: wp.array2d(dtype=wp.vec3), bbox: wp.array(dtype=wp.vec4),
                        cells: wp.array2d(dtype=wp.vec2i), split_rows: int, w: int, k: int, i: int, r: int,
                        phi_out: wp.array4d(dtype=float)):
    """``scatter_boundary``'s work for boundary cell i of world w in slice k (row r of its box only when
    ``split_rows`` is 1)."""
    ny = phi_out.shape[2]
    nx = phi_out.shape[3]
    cell = cells[w, i]
    px = (float(cell[0]) + 0.5) * resolution
    py = (float(cell[1]) + 0.5) * resolution
    b = bbox[k]
    # c in p - box  <=>  c_x in [px - xmax, px - xmin]
    x0 = wp.max(int(wp.ceil((px - b[1]) / resolution - 0.5)), 0)
    x1 = wp.min(int(wp.floor((px - b[0]) / resolution - 0.5)), nx - 1)
    y0 = wp.max(int(wp.ceil((py - b[3]) / resolution - 0.5)), 0)
    y1 = wp.min(int(wp.floor((py - b[2]) / resolution - 0.5)), ny - 1)
    disc = 0.70710678 * resolution
    if split_rows == 1:
        y0 = y0 + r
        y1 = wp.min(y1, y0)
    for cy in range(y0, y1 + 1):
        qy = py - (float(cy) + 0.5) * resolution
        a0 = x0
        a1 = x1
        i0 = 1
        i1 = 0
        if kind != 0:
            lo, hi = row_interval(edges, verts, k, num_vertices, kind, qy, outer_offset)
            if lo > hi:
                continue
            # q_x = px - c_x in [lo, hi]  <=>  c_x in [px - hi, px - lo]
            a0 = wp.max(a0, int(wp.ceil((px - hi) / resolution - 0.5)))
            a1 = wp.min(a1, int(wp.floor((px - lo) / resolution - 0.5)))
            ilo, ihi = row_interval(edges, verts, k, num_vertices, kind, qy, inner_offset)
            if ilo <= ihi:
                i0 = int(wp.ceil((px - ihi) / resolution - 0.5))
                i1 = int(wp.floor((px - ilo) / resolution - 0.5))
        for cx in range(a0, a1 + 1):
            v = -clamp_value
            if cx < i0 or cx > i1:
                q = wp.vec2(px - (float(cx) + 0.5) * resolution, qy)
                v = wp.max(sd_polygon(verts, k, num_vertices, q) - radius - disc, -clamp_value)
            # A plain read first: phi only decreases, so a stale read can only let an atomic through that was not
            # needed, never skip one; most candidates are not the minimum, and a float atomic_min is a CAS loop.
            if v < clamp_value and v < phi_out[w, k, cy, cx]:
                wp.atomic_min(phi_out, w, k, cy, cx, v)


@wp.kernel
def scatter_boundary(
    # In:
    resolution: float,
    clamp_value: float,
    num_vertices: int,
    radius: float,
    kind: int,
    inner_offset: float,
    outer_offset: float,
    verts: wp.array2d(dtype=wp.vec2),
    edges: wp.array2d(dtype=wp.vec3),
    bbox: wp.array(dtype=wp.vec4),
    count: wp.array(dtype=int),
    cells: wp.array2d(dtype=wp.vec2i),
    split_rows: int,
    lanes: int,
    # Out:
    phi_out: wp.array4d(dtype=float),
):
    """phi_k(c) = min(phi_k(c), clamp(sd_F(R^T (p - c)) - res/sqrt(2), -clamp, clamp)) over the cells c near
    the rotated footprint around boundary cell p. ``bbox[k]`` = (xmin, xmax, ymin, ymax) of R(theta_k) F grown
    by the clamp reach. For convex footprints (``kind`` 1 polygon, 2 disc), each row is cut to the interval
    where the value can be below the clamp (``outer_offset``), and cells deeper inside than the clamp
    (``inner_offset``) get -clamp without evaluating sd_F; ``kind`` 0 evaluates the whole box.
    Launch over [w, k, lanes, rows]: lane i takes boundary cells i, i + lanes, ... below ``count[w]`` (so a
    launch sized on the host serves any count; ``lanes`` is the launch's third dimension). ``split_rows`` 1: thread r does row y0 + r of each box only
    (rows >= the box height in cells; the GPU form: many short threads); 0: every row (rows = 1; the CPU form).
    The minimum does not depend on the split."""
    w, k, lane, r = wp.tid()
    for i in range(lane, count[w], lanes):
        sweep_boundary_cell(resolution, clamp_value, num_vertices, radius, kind, inner_offset, outer_offset, verts,
                            edges, bbox, cells, split_rows, w, k, i, r, phi_out)


@wp.kernel
def lift_discs(
    # In:
    resolution: float,
    num_vertices: int,
    radius: float,
    verts: wp.array2d(dtype=wp.vec2),
    disc_count: wp.array(dtype=int),
    centers: wp.array2d(dtype=wp.vec2),
    radii: wp.array2d(dtype=float),
    # Out:
    phi_out: wp.array4d(dtype=float),
):
    """Exact lifting of analytic discs: phi_k(c) = min_b sd_F(R^T (p_b - c)) - r_b (centres in the map frame).
    A world without discs gets +1e30 (nothing to collide with). Launch over [w, k, iy, ix]."""
    w, k, iy, ix = wp.tid()
    c = wp.vec2((float(ix) + 0.5) * resolution, (float(iy) + 0.5) * resolution)
    best = float(1.0e30)
    for b in range(disc_count[w]):
        v = sd_polygon(verts, k, num_vertices, centers[w, b] - c) - radius - radii[w, b]
        best = wp.min(best, v)
    phi_out[w, k, iy, ix] = best
