"""Occupancy-mapping kernels (paper section "Occupancy Mapping", Fig. "fig: OccupancyMapping").

Every array carries a leading world dimension; kernels launch over ``(nworld, ...)``. Grids are
indexed ``[world, iy, ix]``. Point coordinates reach these kernels already expressed in the *map
frame*: world-aligned axes with the origin at the lower-left corner of cell [0, 0] and z up from the
ground, so that float32 stays exact enough however far the robot is from the world origin.
"""

import warp as wp

# Values of ``method`` (kept in step with ``MapConfig.method``).
METHOD_CUSTOM = wp.constant(0)
METHOD_STANDARD = wp.constant(1)
METHOD_NAIVE = wp.constant(2)

# Values of the per-world ``reset`` input: 0 continue from the previous frame, 1 start from Gamma_0 and a free map,
# HOLD keep Gamma and M_hat unchanged (a held frame).
HOLD = wp.constant(2)
KEPT_LANES = wp.constant(32)
"""Counters per world over which :func:`stamp_points` spreads its count of kept points."""


@wp.func
def point_cell(
    p: wp.vec3,
    sensor_to_map: wp.mat44,
    pose: wp.vec3,
    resolution: float,
    z_min: float,
    z_max: float,
    body_half_length: float,
    body_half_width: float,
    max_range: float,
    nx: int,
    ny: int,
):
    """The pre-filter of one sensor-frame point: its map cell (ix, iy), or (-1, -1) when it is dropped."""
    dropped = wp.vec2i(-1, -1)
    if not (wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])):
        return dropped
    if wp.length(p) > max_range:
        return dropped
    q = wp.transform_point(sensor_to_map, p)
    if q[2] <= z_min or q[2] >= z_max:
        return dropped
    dx = q[0] - pose[0]
    dy = q[1] - pose[1]
    c = wp.cos(pose[2])
    s = wp.sin(pose[2])
    bx = c * dx + s * dy
    by = -s * dx + c * dy
    if wp.abs(bx) <= body_half_length and wp.abs(by) <= body_half_width:
        return dropped
    fx = wp.floor(q[0] / resolution)
    fy = wp.floor(q[1] / resolution)
    if fx < 0.0 or fy < 0.0 or fx >= float(nx) or fy >= float(ny):
        return dropped
    return wp.vec2i(int(fx), int(fy))


@wp.func
def shifted_read(grid: wp.array3d(dtype=float), world: int, iy: int, ix: int, shift: wp.vec2i, fill: float):
    """Value of the previous frame's grid at the same world cell, ``fill`` where it had none."""
    jx = ix + shift[0]
    jy = iy + shift[1]
    if jx < 0 or jy < 0 or jx >= grid.shape[2] or jy >= grid.shape[1]:
        return fill
    return grid[world, jy, jx]


@wp.struct
class ConfidenceModel:
    """The confidence ODE's and the hysteresis' parameters (``MapConfig``; ``mapping.confidence_model`` builds it):
    the method id (``METHOD_*``), sigma (the evidence threshold), beta_plus / beta_minus, Gamma_0, tau_high / tau_low
    and the standard method's threshold."""
    method: int
    sigma: float
    beta_plus: float
    beta_minus: float
    gamma0: float
    tau_high: float
    tau_low: float
    standard_threshold: float


@wp.func
def confidence_step(method: int, sigma: float, beta_plus: float, beta_minus: float, g: float, m0: float, m_bar: float,
                    h: float):
    """Exact step of eq. (continuous_confidence) over dt = h from confidence g, given M0 and M_bar of the cell."""
    m = m_bar
    if method != METHOD_CUSTOM:
        m = m0
    if m >= sigma:
        g = 1.0 - (1.0 - g) * wp.exp(-beta_plus * m * h)
    else:
        g = g * wp.exp(-beta_minus * h)
    return wp.clamp(g, 0.0, 1.0)


@wp.func
def occupancy_step(method: int, tau_high: float, tau_low: float, standard_threshold: float, g: float, m0: float,
                   prev: float):
    """M_hat of one cell from this frame's confidence g, M0 and the previous estimate ``prev`` (eq. hysteresis)."""
    out = float(0.0)
    if method == METHOD_NAIVE:
        out = wp.where(m0 > 0.0, 1.0, 0.0)
    elif method == METHOD_STANDARD:
        out = wp.where(g >= standard_threshold, 1.0, 0.0)
    else:
        if g >= tau_high:
            out = 1.0
        elif g <= tau_low:
            out = 0.0
        else:
            out = prev
    return out


@wp.kernel
def stamp_points(
    # Model:
    resolution: float,
    z_min: float,
    z_max: float,
    body_half_length: float,
    body_half_width: float,
    max_range: float,
    # Data in:
    points: wp.array2d(dtype=wp.vec3),
    point_count: wp.array(dtype=int),
    sensor_to_map: wp.array(dtype=wp.mat44),
    robot_pose_map: wp.array(dtype=wp.vec3),
    frame_stamp: wp.array(dtype=int),
    # Data out:
    stamp_out: wp.array3d(dtype=int),
    kept_out: wp.array2d(dtype=int),
):
    """Pre-filter and M0 (section ``sec:projected2d``) as frame stamps: a point that passes :func:`point_cell`
    (finite, within range, between z_min and z_max, outside the body box, inside the window) writes this frame's
    stamp into its cell, so M0 needs no zero-fill. Launch over ``(nworld, capacity)``; only the first
    ``point_count[world]`` threads of a world read a point, so one launch serves clouds of any size.
    Kept points are counted over ``KEPT_LANES`` counters per world (their sum is the count), which spreads
    the atomic additions of a 200 k-point cloud over many addresses instead of serialising them on one."""
    world, i = wp.tid()
    if i >= point_count[world]:
        return
    cell = point_cell(points[world, i], sensor_to_map[world], robot_pose_map[world], resolution, z_min, z_max,
                      body_half_length, body_half_width, max_range, stamp_out.shape[2], stamp_out.shape[1])
    if cell[0] < 0:
        return
    # Every writer stores the same value, so the race is benign.
    stamp_out[world, cell[1], cell[0]] = frame_stamp[world]
    wp.atomic_add(kept_out, world, i % KEPT_LANES, 1)


@wp.func
def stamped_row_sum(weights: wp.array(dtype=float), stamp: wp.array3d(dtype=int), f: int, world: int, iy: int,
                    ix: int):
    """The x pass of M_bar = K * M0 at cell (iy, ix): the weights of the cells of row iy within the kernel's radius
    stamped ``f`` (this frame's M0), zero outside the window."""
    radius = (weights.shape[0] - 1) // 2
    nx = stamp.shape[2]
    acc = float(0.0)
    for d in range(-radius, radius + 1):
        jx = ix + d
        if jx >= 0 and jx < nx:
            if stamp[world, iy, jx] == f:
                acc += weights[d + radius]
    return acc


@wp.kernel
def convolve_rows_stamped(
    # Model:
    weights: wp.array(dtype=float),
    # Data in:
    stamp: wp.array3d(dtype=int),
    frame_stamp: wp.array(dtype=int),
    # Data out:
    point_map_out: wp.array3d(dtype=float),
    rows_out: wp.array3d(dtype=float),
):
    """M0 from the frame stamps, and the first (x) pass of M_bar = K * M0, zero outside the window."""
    world, iy, ix = wp.tid()
    f = frame_stamp[world]
    point_map_out[world, iy, ix] = wp.where(stamp[world, iy, ix] == f, 1.0, 0.0)
    rows_out[world, iy, ix] = stamped_row_sum(weights, stamp, f, world, iy, ix)


@wp.func
def cell_update(model: ConfidenceModel, m0: float, m_bar: float, gamma: wp.array3d(dtype=float),
                occupancy: wp.array3d(dtype=float), shift: wp.vec2i, reset: int, dt: float,
                gamma_out: wp.array3d(dtype=float), occupancy_out: wp.array3d(dtype=float), world: int, iy: int,
                ix: int):
    """The exact confidence step of eq. (continuous_confidence) and M_hat by eq. (hysteresis) of one cell from its
    M0 and M_bar; the previous Gamma and M_hat are read through the rolling-window shift (cell [iy, ix] of this
    frame is cell [iy + shift_y, ix + shift_x] of the previous one; cells new to the window start at Gamma_0 and
    free)."""
    g = model.gamma0
    prev = float(0.0)
    if reset == 0:
        g = shifted_read(gamma, world, iy, ix, shift, model.gamma0)
        if model.method == METHOD_CUSTOM:
            prev = shifted_read(occupancy, world, iy, ix, shift, 0.0)
    if reset == HOLD:
        # A held frame (an empty cloud under empty_cloud="hold") keeps Gamma and M_hat as they were, for every
        # method: M_hat of "naive" is M0 of the last frame that had points, not of the empty one.
        gamma_out[world, iy, ix] = gamma[world, iy, ix]
        occupancy_out[world, iy, ix] = occupancy[world, iy, ix]
        return
    g = confidence_step(model.method, model.sigma, model.beta_plus, model.beta_minus, g, m0, m_bar, dt)
    gamma_out[world, iy, ix] = g
    occupancy_out[world, iy, ix] = occupancy_step(model.method, model.tau_high, model.tau_low,
                                                  model.standard_threshold, g, m0, prev)


@wp.kernel
def update_cells(
    # Model:
    model: ConfidenceModel,
    weights: wp.array(dtype=float),
    # Data in:
    rows: wp.array3d(dtype=float),
    point_map: wp.array3d(dtype=float),
    gamma: wp.array3d(dtype=float),
    occupancy: wp.array3d(dtype=float),
    shift: wp.array(dtype=wp.vec2i),
    reset: wp.array(dtype=int),
    dt: wp.array(dtype=float),
    # Data out:
    convolved_out: wp.array3d(dtype=float),
    gamma_out: wp.array3d(dtype=float),
    occupancy_out: wp.array3d(dtype=float),
):
    """The second (y) pass of M_bar = K * M0 (after ``convolve_rows_stamped``) and ``cell_update``, fused per
    cell."""
    world, iy, ix = wp.tid()
    radius = (weights.shape[0] - 1) // 2
    ny = rows.shape[1]
    m_bar = float(0.0)
    for d in range(-radius, radius + 1):
        jy = iy + d
        if jy >= 0 and jy < ny:
            m_bar += weights[d + radius] * rows[world, jy, ix]
    convolved_out[world, iy, ix] = m_bar
    cell_update(model, point_map[world, iy, ix], m_bar, gamma, occupancy, shift[world], reset[world], dt[world],
                gamma_out, occupancy_out, world, iy, ix)


@wp.kernel
def update_cells_stamped(
    # Model:
    model: ConfidenceModel,
    weights: wp.array(dtype=float),
    # Data in:
    stamp: wp.array3d(dtype=int),
    frame_stamp: wp.array(dtype=int),
    gamma: wp.array3d(dtype=float),
    occupancy: wp.array3d(dtype=float),
    shift: wp.array(dtype=wp.vec2i),
    reset: wp.array(dtype=int),
    dt: wp.array(dtype=float),
    # Data out:
    point_map_out: wp.array3d(dtype=float),
    convolved_out: wp.array3d(dtype=float),
    gamma_out: wp.array3d(dtype=float),
    occupancy_out: wp.array3d(dtype=float),
):
    """``convolve_rows_stamped`` and ``update_cells`` in one launch: each cell sums its (2r + 1) rows' x passes
    itself from the frame stamps (``stamped_row_sum``: the same additions in the same order, so the same M_bar
    bits) instead of reading them from a pass of their own. More loads a cell (cached), one launch fewer: the GPU form."""
    world, iy, ix = wp.tid()
    radius = (weights.shape[0] - 1) // 2
    ny = stamp.shape[1]
    f = frame_stamp[world]
    m_bar = float(0.0)
    for dy in range(-radius, radius + 1):
        jy = iy + dy
        if jy >= 0 and jy < ny:
            m_bar += weights[dy + radius] * stamped_row_sum(weights, stamp, f, world, jy, ix)
    m0 = wp.where(stamp[world, iy, ix] == f, 1.0, 0.0)
    point_map_out[world, iy, ix] = m0
    convolved_out[world, iy, ix] = m_bar
    cell_update(model, m0, m_bar, gamma, occupancy, shift[world], reset[world], dt[world], gamma_out, occupancy_out,
                world, iy, ix)


# M_bar and the confidence update by tiles: each block a MAP_TILE x MAP_TILE tile of cells, its region's M0 (the
# tile and a halo of the kernel's radius) and the x pass of the region's rows in shared memory, so a cell's (2r + 1)^2
# stamp loads of ``update_cells_stamped`` become 2 (2r + 1) reads of shared memory. The same additions in the same
# order: the same maps bit for bit.

MAP_TILE = 16
"""Cells a side of ``update_cells_tiled_kernel``'s tiles."""
_TILED_UPDATE_KERNELS = {}


def update_cells_tiled_cells(radius: int) -> int:
    """4-byte words of an ``update_cells_tiled_kernel(radius)`` block's shared region: M0 of the tile and its halo,
    then the x pass of each of its rows."""
    side = MAP_TILE + 2 * int(radius)
    return side * side + side * MAP_TILE


def update_cells_tiled_kernel(radius: int):
    """``update_cells_stamped`` by tiles (see above) for a Gaussian of ``radius`` cells (``weights`` of 2 radius + 1
    taps). Launch with ``wp.launch_tiled`` over [world, ceil(ny / MAP_TILE) ceil(nx / MAP_TILE)] (tiles row-major);
    ``scratch``: ``update_cells_tiled_cells(radius)`` floats, the region on the CPU (Warp runs a block as one thread
    there; CUDA uses shared memory and never reads it). Cached per radius."""
    from .poisson import block_barrier, tile_of  # (the kernels' one block barrier and tile order)

    R = int(radius)
    if R in _TILED_UPDATE_KERNELS:
        return _TILED_UPDATE_KERNELS[R]
    if R < 0:
        raise ValueError(f"update_cells_tiled_kernel: radius must be >= 0, got {radius}")
    SIDE = MAP_TILE + 2 * R
    M0 = SIDE * SIDE
    WORDS = update_cells_tiled_cells(R)
    snippet = (f"#if defined(__CUDA_ARCH__)\n    __shared__ float region[{WORDS}];\n    return (uint64_t)region;\n"
               f"#else\n    return (uint64_t)fallback.data;\n#endif\n")

    @wp.func_native(snippet)
    def region_ptr(fallback: wp.array(dtype=float)) -> wp.uint64:
        """The block's region: shared memory on CUDA, ``fallback`` on the CPU."""
        ...

    @wp.kernel(module="unique", enable_backward=False)
    def update_cells_tiled(
        # Model:
        model: ConfidenceModel,
        weights: wp.array(dtype=float),
        # Data in:
        stamp: wp.array3d(dtype=int),
        frame_stamp: wp.array(dtype=int),
        gamma: wp.array3d(dtype=float),
        occupancy: wp.array3d(dtype=float),
        shift: wp.array(dtype=wp.vec2i),
        reset: wp.array(dtype=int),
        dt: wp.array(dtype=float),
        scratch: wp.array(dtype=float),
        # Data out:
        point_map_out: wp.array3d(dtype=float),
        convolved_out: wp.array3d(dtype=float),
        gamma_out: wp.array3d(dtype=float),
        occupancy_out: wp.array3d(dtype=float),
    ):
        world, t, lane = wp.tid()
        bd = wp.block_dim()
        ny = stamp.shape[1]
        nx = stamp.shape[2]
        ty, tx = tile_of(t, nx, MAP_TILE)
        y0 = ty * MAP_TILE
        x0 = tx * MAP_TILE
        region = wp.array(ptr=region_ptr(scratch), shape=(WORDS,), dtype=float)
        flag = wp.tile_zeros(shape=1, dtype=int, storage="shared")
        f = frame_stamp[world]
        for c in range(lane, M0, bd):  # M0 of the region, 0 outside the window
            ry = c // SIDE
            gy = y0 - R + ry
            gx = x0 - R + c - ry * SIDE
            v = float(0.0)
            if gx >= 0 and gy >= 0 and gx < nx and gy < ny:
                if stamp[world, gy, gx] == f:
                    v = 1.0
            region[c] = v
        block_barrier(flag)
        for c in range(lane, SIDE * MAP_TILE, bd):  # stamped_row_sum of each region row's tile columns
            ry = c // MAP_TILE
            cx = c - ry * MAP_TILE
            acc = float(0.0)
            for d in range(2 * R + 1):
                if region[ry * SIDE + cx + d] == 1.0:
                    acc += weights[d]
            region[M0 + c] = acc
        block_barrier(flag)
        for c in range(lane, MAP_TILE * MAP_TILE, bd):
            cy = c // MAP_TILE
            cx = c - cy * MAP_TILE
            iy = y0 + cy
            ix = x0 + cx
            if iy < ny and ix < nx:
                m_bar = float(0.0)
                for d in range(2 * R + 1):
                    jy = iy + d - R
                    if jy >= 0 and jy < ny:
                        m_bar += weights[d] * region[M0 + (cy + d) * MAP_TILE + cx]
                m0 = region[(cy + R) * SIDE + cx + R]
                point_map_out[world, iy, ix] = m0
                convolved_out[world, iy, ix] = m_bar
                cell_update(model, m0, m_bar, gamma, occupancy, shift[world], reset[world], dt[world], gamma_out,
                            occupancy_out, world, iy, ix)

    _TILED_UPDATE_KERNELS[R] = update_cells_tiled
    return update_cells_tiled
