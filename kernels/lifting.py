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

from .native import SLICE_ROWS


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


@wp.kernel
def footprint_table(
    # In:
    resolution: float,
    clamp_value: float,
    num_vertices: int,
    radius: float,
    verts: wp.array2d(dtype=wp.vec2),
    d0: wp.vec2i,
    # Out:
    table_out: wp.array3d(dtype=float),
):
    """What one occupied cell contributes to the clearance of a cell at lattice offset d = p - c (cells) in slice
    k, once per instance: clamp(sd_F(R^T d res) - radius - res/sqrt(2), -clamp, clamp). Cell centres lie on one
    lattice, so the boundary sweep's every candidate value is an entry of this table (``scatter_boundary``).
    ``table_out[k, ty, tx]`` is offset d = (tx + d0[0], ty + d0[1]). Launch over the table's [k, ty, tx]."""
    k, ty, tx = wp.tid()
    q = wp.vec2(float(tx + d0[0]) * resolution, float(ty + d0[1]) * resolution)
    v = sd_polygon(verts, k, num_vertices, q) - radius - 0.70710678 * resolution
    table_out[k, ty, tx] = wp.clamp(v, -clamp_value, clamp_value)


@wp.func_native(SLICE_ROWS + """
    const float* T = (const float*)((const char*)table.data + size_t(k) * table.strides[0]
                                    + size_t(ty) * table.strides[1]);
    float* P = (float*)row_of(phi, cy) + cx0;
    for (int tx = a0; tx <= a1; ++tx) {
        const float v = T[tx];
        if (v < clamp_value && v < P[-tx])
            P[-tx] = v;
    }
""")
def min_into_row(clamp_value: float, table: wp.array3d(dtype=float), k: int, ty: int, a0: int, a1: int,
                 phi: wp.array4d(dtype=float), w: int, cy: int, cx0: int):
    """``sweep_boundary_cell``'s minimum over table row ``ty``, entries ``a0``..``a1``, into phi row ``cy`` at
    columns ``cx0`` - tx, with plain loads and stores in C++ (the CPU form: Warp runs a launch's threads one after
    another there and shards own disjoint slices, so no two threads meet in a phi row; Warp's indexing would test
    and wrap every index). The last axes must be contiguous."""
    ...


@wp.func
def sweep_boundary_cell(clamp_value: float, table: wp.array3d(dtype=float), spans: wp.array2d(dtype=wp.vec2i),
                        d0: wp.vec2i, cells: wp.array2d(dtype=wp.vec2i), split_rows: int, plain_min: int, w: int,
                        k: int, i: int, r: int, phi_out: wp.array4d(dtype=float)):
    """``scatter_boundary``'s work for boundary cell i of world w in slice k (table row r only when
    ``split_rows`` is 1): phi(c) = min(phi(c), table[p - c]) over the table's entries below the clamp (``spans``:
    their first and last column in each row)."""
    ny = phi_out.shape[2]
    nx = phi_out.shape[3]
    cell = cells[w, i]
    r0 = int(0)
    r1 = table.shape[1] - 1
    if split_rows == 1:
        r0 = r
        r1 = r
    for ty in range(r0, r1 + 1):
        cy = cell[1] - (ty + d0[1])
        if cy < 0 or cy >= ny:
            continue
        span = spans[k, ty]
        # c_x = p_x - (tx + d0[0]) inside the window
        a0 = wp.max(span[0], cell[0] - d0[0] - (nx - 1))
        a1 = wp.min(span[1], cell[0] - d0[0])
        if plain_min == 1:
            min_into_row(clamp_value, table, k, ty, a0, a1, phi_out, w, cy, cell[0] - d0[0])
            continue
        cx0 = cell[0] - d0[0]
        for tx in range(a0, a1 + 1, 4):
            # Four candidates a step, their loads issued together (a thread's walk along a row is a chain of
            # dependent steps otherwise); the indices past a1 repeat a1 and are not used.
            t1 = wp.min(tx + 1, a1)
            t2 = wp.min(tx + 2, a1)
            t3 = wp.min(tx + 3, a1)
            v0 = table[k, ty, tx]
            v1 = table[k, ty, t1]
            v2 = table[k, ty, t2]
            v3 = table[k, ty, t3]
            # A plain read first: phi only decreases, so a stale read can only let an atomic through that was not
            # needed, never skip one; most candidates are not the minimum, and a float atomic_min is a CAS loop.
            p0 = phi_out[w, k, cy, cx0 - tx]
            p1 = phi_out[w, k, cy, cx0 - t1]
            p2 = phi_out[w, k, cy, cx0 - t2]
            p3 = phi_out[w, k, cy, cx0 - t3]
            if v0 < clamp_value and v0 < p0:
                wp.atomic_min(phi_out, w, k, cy, cx0 - tx, v0)
            if tx + 1 <= a1 and v1 < clamp_value and v1 < p1:
                wp.atomic_min(phi_out, w, k, cy, cx0 - t1, v1)
            if tx + 2 <= a1 and v2 < clamp_value and v2 < p2:
                wp.atomic_min(phi_out, w, k, cy, cx0 - t2, v2)
            if tx + 3 <= a1 and v3 < clamp_value and v3 < p3:
                wp.atomic_min(phi_out, w, k, cy, cx0 - t3, v3)


@wp.kernel
def scatter_boundary(
    # In:
    clamp_value: float,
    table: wp.array3d(dtype=float),
    spans: wp.array2d(dtype=wp.vec2i),
    d0: wp.vec2i,
    count: wp.array(dtype=int),
    cells: wp.array2d(dtype=wp.vec2i),
    split_rows: int,
    plain_min: int,
    lanes: int,
    # Out:
    phi_out: wp.array4d(dtype=float),
):
    """phi_k(c) = min(phi_k(c), clamp(sd_F(R^T (p - c)) - res/sqrt(2), -clamp, clamp)) over the cells c near
    boundary cell p: the values come from ``footprint_table`` (p - c is a lattice offset), only its entries below
    the clamp are visited (``spans``), so the sweep evaluates no signed distance. Launch over [w, k, lanes, rows]:
    lane i takes boundary cells i, i + lanes, ... below ``count[w]`` (so a launch sized on the host serves any
    count; ``lanes`` is the launch's third dimension). ``split_rows`` 1: thread r does table row r of each cell
    only (rows = the table's rows; the GPU form: many short threads); 0: every row (rows = 1; the CPU form). The
    minimum does not depend on the split. ``plain_min`` 1 (the CPU only: no two threads at once): each row's
    minimum by ``min_into_row``, plain stores; 0: atomic minima."""
    w, k, lane, r = wp.tid()
    for i in range(lane, count[w], lanes):
        sweep_boundary_cell(clamp_value, table, spans, d0, cells, split_rows, plain_min, w, k, i, r, phi_out)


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
