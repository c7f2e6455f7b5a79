"""Safety-field kernels: derivatives of h on the grid and batched queries at robot states (x, y, theta).

The packed field of a cell is a vec8 (float32):
    [h, dh/dx, dh/dy, dh/dtheta, dh/dt, d(dh/dt)/dx, d(dh/dt)/dy, d(dh/dt)/dtheta]
(metres, 1, 1, m/rad, m/s, 1/s, 1/s, m/(s rad)), grids [world, k, iy, ix]. A query interpolates all eight
trilinearly in (x, y, theta) with theta periodic and returns the first-order extrapolation of
eq. (extrapolation): h(t) = h0 + dh/dt (t - t0), grad h(t) = grad h0 + grad(dh/dt) (t - t0).
"""

import warp as wp

from .native import SLICE_ROWS

vec8 = wp.types.vector(length=8, dtype=wp.float32)
vec8d = wp.types.vector(length=8, dtype=wp.float64)

STATUS_INSIDE = wp.constant(0)
STATUS_OUTSIDE = wp.constant(1)
STATUS_INVALID = wp.constant(2)


@wp.kernel
def derivatives(
    # In:
    k0: int,
    lanes: int,
    resolution: float,
    dtheta: float,
    stencil_cells: int,
    u: wp.array4d(dtype=wp.float64),
    dhdt: wp.array4d(dtype=wp.float64),
    # Out:
    field_out: wp.array4d(dtype=vec8),
):
    """Pack h, dh/dt and their derivatives: x, y by central differences over ``stencil_cells`` cells
    (one-sided at the window edge), theta by the periodic central difference across the seam.
    Launch over [w, k - k0, iy, lanes] for slices k0, k0 + 1, ... (a ``cpu_threads`` shard's; the arrays are
    every slice's): lane i does cells ix = i, i + lanes, ... (``lanes``: nx on CUDA, a thread a cell; 1 on the
    CPU, a thread a row: Warp's cost per CPU thread exceeds a cell's)."""
    w, kl, iy, lane = wp.tid()
    k = k0 + kl
    for ix in range(lane, field_out.shape[3], lanes):
        nk = u.shape[1]
        ny = u.shape[2]
        nx = u.shape[3]
        x0 = wp.max(ix - stencil_cells, 0)
        x1 = wp.min(ix + stencil_cells, nx - 1)
        y0 = wp.max(iy - stencil_cells, 0)
        y1 = wp.min(iy + stencil_cells, ny - 1)
        km = (k + nk - 1) % nk
        kp = (k + 1) % nk
        # (each difference times the reciprocal of its spacing: one division a spacing, not one a difference)
        isx = wp.float64(1.0) / wp.float64(float(x1 - x0) * resolution)
        isy = wp.float64(1.0) / wp.float64(float(y1 - y0) * resolution)
        ist = wp.float64(1.0) / wp.float64(2.0 * dtheta)
        out = vec8()
        out[0] = float(u[w, k, iy, ix])
        out[1] = float((u[w, k, iy, x1] - u[w, k, iy, x0]) * isx)
        out[2] = float((u[w, k, y1, ix] - u[w, k, y0, ix]) * isy)
        out[4] = float(dhdt[w, k, iy, ix])
        out[5] = float((dhdt[w, k, iy, x1] - dhdt[w, k, iy, x0]) * isx)
        out[6] = float((dhdt[w, k, y1, ix] - dhdt[w, k, y0, ix]) * isy)
        if nk > 1:
            out[3] = float((u[w, kp, iy, ix] - u[w, km, iy, ix]) * ist)
            out[7] = float((dhdt[w, kp, iy, ix] - dhdt[w, km, iy, ix]) * ist)
        field_out[w, k, iy, ix] = out


@wp.func_native(SLICE_ROWS + """
    // derivatives' row iy of slice k, in C++ (the CPU: Warp's array indexing tests and wraps every index)
    const int nk = u.shape[1];
    const int ny = u.shape[2];
    const int nx = u.shape[3];
    const int y0 = iy - s > 0 ? iy - s : 0;
    const int y1 = iy + s < ny - 1 ? iy + s : ny - 1;
    const int km = (k + nk - 1) % nk;
    const int kp = (k + 1) % nk;
    // each difference times the reciprocal of its spacing, as derivatives computes them (the same bits)
    const double isy = 1.0 / static_cast<double>(static_cast<float>(y1 - y0) * resolution);
    const double ist = 1.0 / static_cast<double>(2.0f * dtheta);
    const double sx_in = static_cast<double>(static_cast<float>(2 * s) * resolution);  // an inner cell's
    const double isx_in = 1.0 / sx_in;
    const double* U = (const double*)row_of(u, iy);
    const double* Ud = (const double*)row_of(u, y0);
    const double* Uu = (const double*)row_of(u, y1);
    const double* Um = (const double*)row_at(u, km, iy);
    const double* Up = (const double*)row_at(u, kp, iy);
    const double* D = (const double*)row_of(dhdt, iy);
    const double* Dd = (const double*)row_of(dhdt, y0);
    const double* Du = (const double*)row_of(dhdt, y1);
    const double* Dm = (const double*)row_at(dhdt, km, iy);
    const double* Dp = (const double*)row_at(dhdt, kp, iy);
    float* F = (float*)row_of(field, iy);
    for (int ix = 0; ix < nx; ++ix) {
        const int x0 = ix - s > 0 ? ix - s : 0;
        const int x1 = ix + s < nx - 1 ? ix + s : nx - 1;
        const double sx = static_cast<double>(static_cast<float>(x1 - x0) * resolution);
        const double isx = sx == sx_in ? isx_in : 1.0 / sx;
        float* o = F + 8 * ix;
        o[0] = static_cast<float>(U[ix]);
        o[1] = static_cast<float>((U[x1] - U[x0]) * isx);
        o[2] = static_cast<float>((Uu[ix] - Ud[ix]) * isy);
        o[4] = static_cast<float>(D[ix]);
        o[5] = static_cast<float>((D[x1] - D[x0]) * isx);
        o[6] = static_cast<float>((Du[ix] - Dd[ix]) * isy);
        o[3] = nk > 1 ? static_cast<float>((Up[ix] - Um[ix]) * ist) : 0.0f;
        o[7] = nk > 1 ? static_cast<float>((Dp[ix] - Dm[ix]) * ist) : 0.0f;
    }
""")
def derivative_row(resolution: float, dtheta: float, s: int, u: wp.array4d(dtype=wp.float64),
                   dhdt: wp.array4d(dtype=wp.float64), field: wp.array4d(dtype=vec8), w: int, k: int, iy: int):
    """``derivatives`` of the cells of row ``iy`` of slice ``k`` (the packed field is 8 contiguous floats a cell)."""
    ...


@wp.kernel
def derivatives_rows(
    # In:
    k0: int,
    resolution: float,
    dtheta: float,
    stencil_cells: int,
    u: wp.array4d(dtype=wp.float64),
    dhdt: wp.array4d(dtype=wp.float64),
    # Out:
    field_out: wp.array4d(dtype=vec8),
):
    """``derivatives`` a row a thread, in C++ (the CPU; ``derivative_row``). Launch over [w, k - k0, iy]."""
    w, kl, iy = wp.tid()
    derivative_row(resolution, dtheta, stencil_cells, u, dhdt, field_out, w, k0 + kl, iy)


@wp.func
def reflect_sign_x(dirichlet: int):
    """Component signs of the field mirrored across a border normal to x (Dirichlet: odd, Neumann: even)."""
    if dirichlet == 1:
        return vec8d(-1.0, 1.0, -1.0, -1.0, -1.0, 1.0, -1.0, -1.0)
    return vec8d(1.0, -1.0, 1.0, 1.0, 1.0, -1.0, 1.0, 1.0)


@wp.func
def reflect_sign_y(dirichlet: int):
    if dirichlet == 1:
        return vec8d(-1.0, -1.0, 1.0, -1.0, -1.0, -1.0, 1.0, -1.0)
    return vec8d(1.0, 1.0, -1.0, 1.0, 1.0, 1.0, -1.0, 1.0)


@wp.func
def cell_value(field: wp.array4d(dtype=vec8), w: int, k: int, iy: int, ix: int, dirichlet: int):
    """The packed field at (k, iy, ix), with ghost cells one beyond the window edge mirrored across the border."""
    ny = field.shape[2]
    nx = field.shape[3]
    sgn = vec8d(1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    if ix < 0:
        ix = 0
        sgn = wp.cw_mul(sgn, reflect_sign_x(dirichlet))
    if ix >= nx:
        ix = nx - 1
        sgn = wp.cw_mul(sgn, reflect_sign_x(dirichlet))
    if iy < 0:
        iy = 0
        sgn = wp.cw_mul(sgn, reflect_sign_y(dirichlet))
    if iy >= ny:
        iy = ny - 1
        sgn = wp.cw_mul(sgn, reflect_sign_y(dirichlet))
    v = field[w, k, iy, ix]
    out = vec8d()
    for i in range(8):
        out[i] = sgn[i] * wp.float64(v[i])
    return out


@wp.func
def interpolate(field: wp.array4d(dtype=vec8), dirichlet: wp.array2d(dtype=int), w: int, gx: wp.float64,
                gy: wp.float64, gt: wp.float64):
    """Trilinear interpolation at grid coordinates (gx, gy in cells from the first cell centre, gt in slices)."""
    nk = field.shape[1]
    fx = wp.floor(gx)
    fy = wp.floor(gy)
    ft = wp.floor(gt)
    ax = gx - fx
    ay = gy - fy
    at = gt - ft
    ix = int(fx)
    iy = int(fy)
    k0 = int(ft) % nk
    if k0 < 0:
        k0 += nk
    k1 = (k0 + 1) % nk
    one = wp.float64(1.0)
    d0 = dirichlet[w, k0]
    d1 = dirichlet[w, k1]
    v0 = (one - ay) * ((one - ax) * cell_value(field, w, k0, iy, ix, d0) + ax * cell_value(field, w, k0, iy, ix + 1, d0)) \
        + ay * ((one - ax) * cell_value(field, w, k0, iy + 1, ix, d0) + ax * cell_value(field, w, k0, iy + 1, ix + 1, d0))
    v1 = (one - ay) * ((one - ax) * cell_value(field, w, k1, iy, ix, d1) + ax * cell_value(field, w, k1, iy, ix + 1, d1)) \
        + ay * ((one - ax) * cell_value(field, w, k1, iy + 1, ix, d1) + ax * cell_value(field, w, k1, iy + 1, ix + 1, d1))
    return (one - at) * v0 + at * v1


@wp.kernel
def query(
    # In:
    world: int,
    origin_x: wp.float64,
    origin_y: wp.float64,
    resolution: wp.float64,
    dtheta: wp.float64,
    t0: wp.float64,
    dh0: wp.float64,
    field: wp.array4d(dtype=vec8),
    dirichlet: wp.array2d(dtype=int),
    states: wp.array2d(dtype=wp.float64),
    # Out:
    sample_out: wp.array2d(dtype=wp.float64),
):
    """Evaluate h, grad h = (dh/dx, dh/dy, dh/dtheta) and dh/dt at M world states; ``states`` rows are
    (x, y, theta, t).

    Inside the window (the box of cell edges): trilinear interpolation, with ghost cells mirrored across the
    border so that a Dirichlet border reads h = 0 on the window edge. Outside: the conservative answer
    h = min(h*(t), 0) - dh0 d, where h* is the field at the nearest window point and d the distance to it;
    grad = -dh0 (p - p*) / d in x, y (pointing back in) and dh*/dtheta, dh/dt = dh*/dt where h* < 0 (else 0).
    Non-finite states or times give NaN outputs and status 2. ``sample_out`` rows are
    [h, dh/dx, dh/dy, dh/dtheta, dh/dt, status] (one array, so one copy back to the host). Launch over M."""
    i = wp.tid()
    x = states[i, 0]
    y = states[i, 1]
    th = states[i, 2]
    t = states[i, 3]
    nan = wp.float64(wp.nan)
    if not (wp.isfinite(x) and wp.isfinite(y) and wp.isfinite(th) and wp.isfinite(t)):
        for j in range(5):
            sample_out[i, j] = nan
        sample_out[i, 5] = wp.float64(float(STATUS_INVALID))
        return
    nx = field.shape[3]
    ny = field.shape[2]
    lx = (x - origin_x) / resolution
    ly = (y - origin_y) / resolution
    cx = wp.clamp(lx, wp.float64(0.0), wp.float64(float(nx)))
    cy = wp.clamp(ly, wp.float64(0.0), wp.float64(float(ny)))
    half = wp.float64(0.5)
    v = interpolate(field, dirichlet, world, cx - half, cy - half, th / dtheta)
    tau = t - t0
    h = v[0] + v[4] * tau
    gx = v[1] + v[5] * tau
    gy = v[2] + v[6] * tau
    gt = v[3] + v[7] * tau
    d = v[4]
    ox = (lx - cx) * resolution
    oy = (ly - cy) * resolution
    dist = wp.sqrt(ox * ox + oy * oy)
    status = STATUS_INSIDE
    if dist > wp.float64(0.0):
        status = STATUS_OUTSIDE
        if h >= wp.float64(0.0):
            h = wp.float64(0.0)
            gt = wp.float64(0.0)
            d = wp.float64(0.0)
        h = h - dh0 * dist
        gx = -dh0 * ox / dist
        gy = -dh0 * oy / dist
    sample_out[i, 0] = h
    sample_out[i, 1] = gx
    sample_out[i, 2] = gy
    sample_out[i, 3] = gt
    sample_out[i, 4] = d
    sample_out[i, 5] = wp.float64(float(status))
