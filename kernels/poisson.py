"""Poisson kernels: the Shortley-Weller system of eq. (Q Poisson) per orientation slice, and its solvers.

The discrete system is documented in :mod:`layered_safety.poisson`. Grids are [world, k, iy, ix];
phi (float32, metres) decides the finest level's operator (coarse levels: stored arms, ``coarse_arms``); h, right-hand sides and residuals are float64 and use the
*scaled* rows (every row multiplied by res^2, so the regular stencil has unit weights):

    sum_a w_a (v_a - h_i) = b_i,    w_a = 2 / (s_a (s_minus + s_plus))  per axis,

with s_a the arm length in cells (1 to a neighbour of the same sign, the linear zero crossing of phi
towards a neighbour of the other sign, 1/2 to a Dirichlet window border) and v_a the neighbour's value
or 0 on a boundary. A Neumann border arm has s = 1 and no term. Cells with an arm shorter than
``s_min``, or with phi exactly 0, are pinned: h_i = 0.
"""

from typing import Any

import warp as wp

from .native import SLICE_ROWS

# Columns of the per-world frame scalars (``frame``: [w, column], float64; whole numbers where integral): the
# window shift since the last frame in cells (x, y), warm start 0/1, has a previous frame 0/1, dt (s), the dh/dt
# low-pass factor alpha.
FRAME_SHIFT_X = wp.constant(0)
FRAME_SHIFT_Y = wp.constant(1)
FRAME_WARM = wp.constant(2)
FRAME_HAS_PREV = wp.constant(3)
FRAME_DT = wp.constant(4)
FRAME_ALPHA = wp.constant(5)
FRAME_COLUMNS = 6
CAPPED_REGISTERS = 64
"""``cuda_max_registers`` of the kernels whose heavy path is rare (a cut cell's row beside many plain cells): without
the cap the compiler sizes every thread for that path (69-108 registers), which leaves an SM few threads to hide
the plain cells' loads with. Measured on an H200, 2026-12-13, at 512 x 512 x 64 (120 x 120 x 18), one launch
inside a graph: residual norms 392 -> 296 us (15.9 -> 13.1), row packing 542 -> 291 (11.7 -> 10.9), right-hand
side 463 -> 381 (10.5 -> 9.2), region statistics 242 -> 188 (17.3 -> 14.4); a cap of 32 was slower everywhere,
and the restriction (80 registers) slower at 120 x 120 x 18 with the cap (5.7 -> 6.4 us), so it has none. The
tiled coarse arms (only used from 16 finest cells a coarse side, i.e. on the large grids), H100: its four launches
at 512 x 512 x 64 1235 -> 1083 us, its three at 256 x 256 x 32 205 -> 181 us (now ``ARMS_TILED_REGISTERS``); the
other coarse-arms kernels gain at those sizes too (by 18-38 %) but lose 4-16 % at 120 x 120 x 18, so they have no
cap, and capped twins (``coarse_arms_capped``, ``coarse_arms_split_capped``) that the large launches take."""
ARMS_TILED_REGISTERS = 80
"""``cuda_max_registers`` of ``coarse_arms_tiled``. H200, 2026-12-22, one launch inside a graph with 64 / 80 registers:
183.3 / 152.2, 95.7 / 80.1, 33.9 / 30.5, 22.8 / 19.1 us (its four largest launches at 512 x 512 x 64), 34.7 / 32.9,
21.1 / 19.7, 11.3 / 10.2 us (256 x 256 x 32); 96 registers no faster (154.3 at the first)."""

@wp.func
def arm(p: float, inside: int, q: float, vq: wp.float64, dirichlet: int):
    """Arm of the stencil towards one neighbour: (length in cells, active 0/1, value at its end)."""
    if inside == 1:
        if (p > 0.0) == (q > 0.0):
            return wp.float64(1.0), wp.float64(1.0), vq
        return wp.float64(p) / (wp.float64(p) - wp.float64(q)), wp.float64(1.0), wp.float64(0.0)
    if dirichlet == 1:
        return wp.float64(0.5), wp.float64(1.0), wp.float64(0.0)
    return wp.float64(1.0), wp.float64(0.0), wp.float64(0.0)


@wp.func
def cut_cell_row(p: float, ql: float, qr: float, qd: float, qu: float, il: int, ir: int, id: int, iu: int,
                 ul: wp.float64, ur: wp.float64, ud: wp.float64, uu: wp.float64, dirichlet: int, s_min: wp.float64):
    """(W, S, pinned) of a cell with clearance p from its four neighbours' clearances q, inside-window flags i and
    values u (-x, +x, -y, +y): the finest level's arms from phi (``arm``), then ``sw_row`` (global arrays and
    block tiles)."""
    if il == 1 and ir == 1 and id == 1 and iu == 1 and p != 0.0:
        # Fast path (most cells): all four neighbours inside the window on the same side, the plain 5-point row
        # (no divisions; the general formulas below give the same W = 4 and S).
        pos = p > 0.0
        if (ql > 0.0) == pos and (qr > 0.0) == pos and (qd > 0.0) == pos and (qu > 0.0) == pos:
            return wp.float64(4.0), ul + ur + ud + uu, 0
    sl, al, vl = arm(p, il, ql, ul, dirichlet)
    sr, ar, vr = arm(p, ir, qr, ur, dirichlet)
    sd, ad, vd = arm(p, id, qd, ud, dirichlet)
    su, au, vu = arm(p, iu, qu, uu, dirichlet)
    return sw_row(p, sl, al, vl, sr, ar, vr, sd, ad, vd, su, au, vu, s_min)


@wp.func
def arms_pinned(p: float, sl: wp.float64, sr: wp.float64, sd: wp.float64, su: wp.float64, s_min: wp.float64):
    """1 where a row with clearance p and arm lengths s (-x, +x, -y, +y) is pinned, h = 0: an arm shorter than
    ``s_min``, or phi = 0 (``sw_row``, ``row_weights``, ``fine_pinned``)."""
    if wp.min(wp.min(sl, sr), wp.min(sd, su)) < s_min or p == 0.0:
        return 1
    return 0


@wp.func
def arm_weights(sl: wp.float64, al: wp.float64, sr: wp.float64, ar: wp.float64, sd: wp.float64, ad: wp.float64,
                su: wp.float64, au: wp.float64):
    """The Shortley-Weller weights of a cell's four neighbours (-x, +x, -y, +y) from its arms' lengths s and
    active flags a: 2 a / (s (s + s_opposite)) (``sw_row``, ``row_weights``)."""
    two = wp.float64(2.0)
    return (al * two / (sl * (sl + sr)), ar * two / (sr * (sl + sr)), ad * two / (sd * (sd + su)),
            au * two / (su * (sd + su)))


@wp.func
def sw_row(p: float, sl: wp.float64, al: wp.float64, vl: wp.float64, sr: wp.float64, ar: wp.float64, vr: wp.float64,
           sd: wp.float64, ad: wp.float64, vd: wp.float64, su: wp.float64, au: wp.float64, vu: wp.float64,
           s_min: wp.float64):
    """(W, S, pinned) of a cell from its four arms (length, active, value at the end; -x, +x, -y, +y)."""
    pinned = arms_pinned(p, sl, sr, sd, su, s_min)
    wl, wr, wd, wu = arm_weights(sl, al, sr, ar, sd, ad, su, au)
    W = wl + wr + wd + wu
    S = wl * vl + wr * vr + wd * vd + wu * vu
    return W, S, pinned


# Coarse levels store their arms (``coarse_arms``): one float per arm, -x, +x, -y, +y: ARM_LINK a plain link to the
# neighbour (length 1, its value), a length in [0, 1] a cut (the value 0 at that distance; below ``s_min`` the
# cell is pinned, as on the finest level), ARM_BORDER (negative) the window border's arm (as ``arm`` outside the
# window).
ARM_LINK = wp.constant(2.0)
ARM_BORDER = wp.constant(-1.0)


@wp.func
def coarse_arm(code: float, vq: wp.float64, dirichlet: int):
    """(length, active, value at its end) of a stored coarse arm (see ``ARM_LINK``)."""
    if code > 1.5:
        return wp.float64(1.0), wp.float64(1.0), vq
    if code >= 0.0:
        return wp.float64(code), wp.float64(1.0), wp.float64(0.0)
    if dirichlet == 1:
        return wp.float64(0.5), wp.float64(1.0), wp.float64(0.0)
    return wp.float64(1.0), wp.float64(0.0), wp.float64(0.0)


@wp.func
def arms_row(p: float, a: wp.vec4, ul: wp.float64, ur: wp.float64, ud: wp.float64, uu: wp.float64, dirichlet: int,
             s_min: wp.float64):
    """(W, S, pinned) of a coarse cell with clearance p (its sign; 0: pinned) and stored arms ``a`` from its four
    neighbours' values (0 where outside the window)."""
    if p != 0.0 and a[0] > 1.5 and a[1] > 1.5 and a[2] > 1.5 and a[3] > 1.5:
        return wp.float64(4.0), ul + ur + ud + uu, 0
    sl, al, vl = coarse_arm(a[0], ul, dirichlet)
    sr, ar, vr = coarse_arm(a[1], ur, dirichlet)
    sd, ad, vd = coarse_arm(a[2], ud, dirichlet)
    su, au, vu = coarse_arm(a[3], uu, dirichlet)
    W, S, pinned = sw_row(p, sl, al, vl, sr, ar, vr, sd, ad, vd, su, au, vu, s_min)
    if W == wp.float64(0.0):  # no active arm (a one-cell level between Neumann borders): no equation, h = 0
        pinned = 1
    return W, S, pinned


@wp.func
def stencil(phi: wp.array4d(dtype=float), arms: wp.array4d(dtype=wp.vec4), use_arms: int,
            u: wp.array4d(dtype=wp.float64), w: int, k: int, iy: int, ix: int, dirichlet: int, s_min: wp.float64):
    """(W, S, pinned) of cell i on any level: the row reads S - W h_i = b_i; pinned cells read h_i = 0.
    ``use_arms`` = 1 (coarse levels): the stored ``arms`` (``coarse_arms``), phi giving the sign only; 0 (the
    finest level, where ``arms`` is not read): ``stencil_fine``."""
    if use_arms == 1:
        return stencil_arms(phi, arms, u, w, k, iy, ix, dirichlet, s_min)
    return stencil_fine(phi, u, w, k, iy, ix, dirichlet, s_min)


@wp.func
def stencil_arms(phi: wp.array4d(dtype=float), arms: wp.array4d(dtype=wp.vec4), u: wp.array4d(dtype=wp.float64),
                 w: int, k: int, iy: int, ix: int, dirichlet: int, s_min: wp.float64):
    """(W, S, pinned) of cell i of a coarse level: its stored arms (``arms_row``)."""
    ny = phi.shape[2]
    nx = phi.shape[3]
    zero = wp.float64(0.0)
    ul = zero
    ur = zero
    ud = zero
    uu = zero
    if ix > 0:
        ul = u[w, k, iy, ix - 1]
    if ix < nx - 1:
        ur = u[w, k, iy, ix + 1]
    if iy > 0:
        ud = u[w, k, iy - 1, ix]
    if iy < ny - 1:
        uu = u[w, k, iy + 1, ix]
    return arms_row(phi[w, k, iy, ix], arms[w, k, iy, ix], ul, ur, ud, uu, dirichlet, s_min)


@wp.func
def stencil_fine(phi: wp.array4d(dtype=float), u: wp.array4d(dtype=wp.float64), w: int, k: int, iy: int, ix: int,
                 dirichlet: int, s_min: wp.float64):
    """(W, S, pinned) of cell i of the finest level, its arms from phi (``cut_cell_row``)."""
    ny = phi.shape[2]
    nx = phi.shape[3]
    p = phi[w, k, iy, ix]
    zero = wp.float64(0.0)
    if ix > 0 and iy > 0 and ix < nx - 1 and iy < ny - 1 and p != 0.0:
        # Fast path (most cells): all four neighbours on the same side, the regular 5-point stencil.
        pos = p > 0.0
        if ((phi[w, k, iy, ix - 1] > 0.0) == pos and (phi[w, k, iy, ix + 1] > 0.0) == pos
                and (phi[w, k, iy - 1, ix] > 0.0) == pos and (phi[w, k, iy + 1, ix] > 0.0) == pos):
            return wp.float64(4.0), (u[w, k, iy, ix - 1] + u[w, k, iy, ix + 1] + u[w, k, iy - 1, ix]
                                     + u[w, k, iy + 1, ix]), 0
    ql = p
    qr = p
    qd = p
    qu = p
    ul = zero
    ur = zero
    ud = zero
    uu = zero
    il = 0
    ir = 0
    id = 0
    iu = 0
    if ix > 0:
        ql = phi[w, k, iy, ix - 1]
        ul = u[w, k, iy, ix - 1]
        il = 1
    if ix < nx - 1:
        qr = phi[w, k, iy, ix + 1]
        ur = u[w, k, iy, ix + 1]
        ir = 1
    if iy > 0:
        qd = phi[w, k, iy - 1, ix]
        ud = u[w, k, iy - 1, ix]
        id = 1
    if iy < ny - 1:
        qu = phi[w, k, iy + 1, ix]
        uu = u[w, k, iy + 1, ix]
        iu = 1
    return cut_cell_row(p, ql, qr, qd, qu, il, ir, id, iu, ul, ur, ud, uu, dirichlet, s_min)


@wp.func
def clamped_neighbours(iy: int, ix: int, ny: int, nx: int):
    """(-x, +x) columns and (-y, +y) rows of cell (iy, ix)'s neighbours, clamped to the grid: the kernels that load
    every value before their first branch read there, and an edge cell's row ignores the clamped one."""
    return wp.max(ix - 1, 0), wp.min(ix + 1, nx - 1), wp.max(iy - 1, 0), wp.min(iy + 1, ny - 1)


@wp.func
def slice_view(a: wp.array4d(dtype=Any), w: int, k: int):
    """Slice (w, k) of a [w, k, y, x] grid as a (1, 1, y, x) array (indexed at [0, 0, y, x]): the same memory, its
    row and column strides those of a row-major slice (the grids' layout, shard views over k included). An access
    through it costs a row and a column (32-bit, a constant element stride) instead of four 64-bit index products
    on the array's run-time strides: the kernels that make many accesses a thread are bound by that integer work on
    CUDA (the finest packed tiles at 512 x 512 x 64, H200, ncu: 29 % of the executed instructions IMAD, 3 % DADD /
    DFMA). H100, 2026-12-22, frame graph with the packed tiles on slice views / on [w, k, y, x]: 2.890-2.896 /
    3.020 ms at 256 x 256 x 32, 13.97 / 14.70-14.75 ms at 512 x 512 x 64."""
    return wp.array(ptr=a[w, k].ptr, shape=(1, 1, a.shape[2], a.shape[3]), dtype=a.dtype)


@wp.func
def rows_view(a: wp.array3d(dtype=Any), w: int, k: int):
    """Slice (w, k) of a [w, k, i] array of packed rows as a (1, 1, i) array (indexed at [0, 0, i])."""
    return wp.array(ptr=a[w, k].ptr, shape=(1, 1, a.shape[2]), dtype=a.dtype)


@wp.func
def world_view(a: wp.array4d(dtype=Any), w: int):
    """World w of a [w, k, y, x] grid as a flat array over (k, y, x): an access costs one index (see ``slice_view``).
    The world's slices must follow each other in memory: the solver's grids and their shard views over k (a world's
    slices k0..k1 are contiguous there), never a view that cuts y or x."""
    return wp.array(ptr=a[w].ptr, shape=(a.shape[1] * a.shape[2] * a.shape[3],), dtype=a.dtype)


@wp.func
def sor_value(old: wp.float64, S: wp.float64, b: wp.float64, W: wp.float64, omega: wp.float64):
    """The SOR update of one unpinned row S - W h = b: old + omega ((S - b) / W - old) (every Warp form of the
    sweeps; the C++ rows spell it out in the same order)."""
    return old + omega * ((S - b) / W - old)


@wp.func
def relax_cell(omega: wp.float64, s_min: wp.float64, phi: wp.array4d(dtype=float), arms: wp.array4d(dtype=wp.vec4),
               use_arms: int, rhs: wp.array4d(dtype=wp.float64), dirichlet: int, u: wp.array4d(dtype=wp.float64),
               w: int, k: int, iy: int, ix: int):
    """SOR update of one cell in place: h_i += omega ((S - b_i) / W - h_i); pinned cells: h_i = 0."""
    W, S, pinned = stencil(phi, arms, use_arms, u, w, k, iy, ix, dirichlet, s_min)
    if pinned == 1:
        u[w, k, iy, ix] = wp.float64(0.0)
    else:
        u[w, k, iy, ix] = sor_value(u[w, k, iy, ix], S, rhs[w, k, iy, ix], W, omega)


@wp.kernel
def sweep(
    # In:
    color: int,
    omega: wp.float64,
    s_min: wp.float64,
    phi: wp.array4d(dtype=float),
    arms: wp.array4d(dtype=wp.vec4),
    use_arms: int,
    rhs: wp.array4d(dtype=wp.float64),
    dirichlet: wp.array2d(dtype=int),
    active: wp.array(dtype=int),
    # Out:
    u_out: wp.array4d(dtype=wp.float64),
):
    """One colour of a red-black SOR / Gauss-Seidel sweep (in place on ``u_out``; cells of the other colour
    are only read). ``arms``/``use_arms``: see ``stencil``. Launch over [w, k, iy, ceil(nx/2)]; worlds with
    ``active[w] == 0`` are left alone."""
    w, k, iy, jx = wp.tid()
    if active[w] == 0:
        return
    ix = 2 * jx + ((iy + color) % 2)
    if ix >= phi.shape[3]:
        return
    relax_cell(omega, s_min, phi, arms, use_arms, rhs, dirichlet[w, k], u_out, w, k, iy, ix)


@wp.func
def packed_sum_of(c: wp.vec4d, ul: wp.float64, ur: wp.float64, ud: wp.float64, uu: wp.float64):
    """The neighbour sum of a packed row ``c`` (weights -x, +x, -y, +y; ``pack_block_level``) on neighbour values
    already loaded: an arm of weight 0 (unlinked) contributes 0 whatever its value."""
    zero = wp.float64(0.0)
    if c[0] == zero:
        ul = zero
    if c[1] == zero:
        ur = zero
    if c[2] == zero:
        ud = zero
    if c[3] == zero:
        uu = zero
    return c[0] * ul + c[1] * ur + c[2] * ud + c[3] * uu


@wp.func
def packed_value_residual(reg: wp.uint8, rows: wp.array3d(dtype=wp.vec4d), diag: wp.array3d(dtype=wp.float64),
                          w: int, k: int, i: int, b: wp.float64, uc: wp.float64, ul: wp.float64, ur: wp.float64,
                          ud: wp.float64, uu: wp.float64):
    """``cell_residual`` of cell ``i`` (row-major) of a per-cell level on its mask byte and u values already loaded
    (``restrict_residual_packed``); the packed row is read only for a cell off the plain-cell mask."""
    if reg == wp.uint8(1):
        return b - (ul + ur + ud + uu - wp.float64(4.0) * uc)
    W = diag[w, k, i]
    if W == wp.float64(0.0):
        return -uc
    return b - (packed_sum_of(rows[w, k, i], ul, ur, ud, uu) - W * uc)


@wp.func
def packed_relaxed(reg: wp.uint8, rows: wp.array3d(dtype=wp.vec4d), diag: wp.array3d(dtype=wp.float64), w: int,
                   k: int, i: int, b: wp.float64, old: wp.float64, ul: wp.float64, ur: wp.float64, ud: wp.float64,
                   uu: wp.float64, omega: wp.float64):
    """The SOR value of cell ``i`` (row-major) of a per-cell level on its mask byte and u values already loaded
    (``sweep_packed``; pinned: 0); the packed row is read only for a cell off the plain-cell mask."""
    if reg == wp.uint8(1):
        return sor_value(old, ul + ur + ud + uu, b, wp.float64(4.0), omega)
    W = diag[w, k, i]
    if W == wp.float64(0.0):
        return W
    return sor_value(old, packed_sum_of(rows[w, k, i], ul, ur, ud, uu), b, W, omega)


@wp.kernel
def restrict_residual_packed(
    # In:
    regular: wp.array4d(dtype=wp.uint8),
    rows: wp.array3d(dtype=wp.vec4d),
    diag: wp.array3d(dtype=wp.float64),
    u: wp.array4d(dtype=wp.float64),
    rhs: wp.array4d(dtype=wp.float64),
    # Out:
    rhs_coarse_out: wp.array4d(dtype=wp.float64),
    u_coarse_out: wp.array4d(dtype=wp.float64),
):
    """``restrict_residual`` of a per-cell level from its packed rows (``sweep_packed``): the four children's
    ``packed_value_residual`` summed in row-major order. Their masks, right-hand sides and the 4 x 4 block of u
    around them (corners aside; clamped at the grid's edge, as ``sweep_packed``) are loaded before any branch, the
    packed rows of the cells off the mask after it.
    Launch over the coarse grid."""
    w, k, iy, ix = wp.tid()
    restrict_packed_at(regular, rows, diag, u, rhs, rhs_coarse_out, u_coarse_out, w, k, iy, ix)


@wp.func
def restrict_packed_at(regular: wp.array4d(dtype=wp.uint8), rows: wp.array3d(dtype=wp.vec4d),
                       diag: wp.array3d(dtype=wp.float64), u: wp.array4d(dtype=wp.float64),
                       rhs: wp.array4d(dtype=wp.float64), rhs_coarse_out: wp.array4d(dtype=wp.float64),
                       u_coarse_out: wp.array4d(dtype=wp.float64), w: int, k: int, iy: int, ix: int):
    """``restrict_residual_packed``'s thread: coarse cell (w, k, iy, ix)."""
    nx = u.shape[3]
    ny = u.shape[2]
    fy = 2 * iy
    fx = 2 * ix
    ym = wp.max(fy - 1, 0)
    yp = wp.min(fy + 2, ny - 1)
    xm = wp.max(fx - 1, 0)
    xp = wp.min(fx + 2, nx - 1)
    u_s = slice_view(u, w, k)  # the slice's views, indexed at [0, 0, ...] (see slice_view)
    reg_s = slice_view(regular, w, k)
    rhs_s = slice_view(rhs, w, k)
    rows_s = rows_view(rows, w, k)
    diag_s = rows_view(diag, w, k)
    # u around the children: a* the row above, b* / c* the children's rows, d* the row below
    a0 = u_s[0, 0, ym, fx]
    a1 = u_s[0, 0, ym, fx + 1]
    bl = u_s[0, 0, fy, xm]
    b0 = u_s[0, 0, fy, fx]
    b1 = u_s[0, 0, fy, fx + 1]
    br = u_s[0, 0, fy, xp]
    cl = u_s[0, 0, fy + 1, xm]
    c0 = u_s[0, 0, fy + 1, fx]
    c1 = u_s[0, 0, fy + 1, fx + 1]
    cr = u_s[0, 0, fy + 1, xp]
    d0 = u_s[0, 0, yp, fx]
    d1 = u_s[0, 0, yp, fx + 1]
    i0 = fy * nx + fx
    i1 = i0 + nx
    r = wp.float64(0.0)  # + the children in order, from 0 (as the C++ rows: the sum of four -0 is +0)
    r += packed_value_residual(reg_s[0, 0, fy, fx], rows_s, diag_s, 0, 0, i0, rhs_s[0, 0, fy, fx], b0, bl, b1, a0, c0)
    r += packed_value_residual(reg_s[0, 0, fy, fx + 1], rows_s, diag_s, 0, 0, i0 + 1, rhs_s[0, 0, fy, fx + 1], b1, b0,
                               br, a1, c1)
    r += packed_value_residual(reg_s[0, 0, fy + 1, fx], rows_s, diag_s, 0, 0, i1, rhs_s[0, 0, fy + 1, fx], c0, cl, c1,
                               b0, d0)
    r += packed_value_residual(reg_s[0, 0, fy + 1, fx + 1], rows_s, diag_s, 0, 0, i1 + 1, rhs_s[0, 0, fy + 1, fx + 1],
                               c1, c0, cr, b1, d1)
    slice_view(rhs_coarse_out, w, k)[0, 0, iy, ix] = r
    slice_view(u_coarse_out, w, k)[0, 0, iy, ix] = wp.float64(0.0)


@wp.func_native(SLICE_ROWS + """
    const int nxc = rc.shape[3];
    const int nx = u.shape[3];
    const int ny = u.shape[2];
    const long sy = u.strides[2] / long(sizeof(double));
    const long by = b.strides[2] / long(sizeof(double));
    const int fy = 2 * iy;
    const double* U = (const double*)row_of(u, fy);
    const double* B = (const double*)row_of(b, fy);
    const unsigned char* R = (const unsigned char*)row_of(regular, fy);
    const long ry = regular.strides[2];
    const double* C = (const double*)slice_of(rows) + 4 * size_t(fy) * nx;
    const double* D = (const double*)slice_of(diag) + size_t(fy) * nx;
    double* RC = (double*)row_of(rc, iy);
    double* UC = (double*)row_of(uc, iy);
    auto residual = [&](int dy, int fx) -> double {  // packed_value_residual of fine cell (fy + dy, fx)
        const double* Uq = U + dy * sy + fx;
        if (R[dy * ry + fx] == 1)
            return B[dy * by + fx] - (Uq[-1] + Uq[1] + Uq[-sy] + Uq[sy] - 4.0 * Uq[0]);
        const double W = D[dy * nx + fx];
        if (W == 0.0)
            return -Uq[0];
        const double* c = C + 4 * (size_t(dy) * nx + fx);  // unlinked: weight 0 (relax_row_packed)
        const long l = fx > 0 ? -1 : 0;
        const long r = fx < nx - 1 ? 1 : 0;
        const long d = fy + dy > 0 ? -sy : 0;
        const long t = fy + dy < ny - 1 ? sy : 0;
        const double S = c[0] * Uq[l] + c[1] * Uq[r] + c[2] * Uq[d] + c[3] * Uq[t];
        return B[dy * by + fx] - (S - W * Uq[0]);
    };
    for (int ix = 0; ix < nxc; ++ix) {
        const int fx = 2 * ix;
        double r = 0.0;  // the children in restrict_residual_packed's order
        r += residual(0, fx);
        r += residual(0, fx + 1);
        r += residual(1, fx);
        r += residual(1, fx + 1);
        RC[ix] = r;
        UC[ix] = 0.0;
    }
""")
def restrict_row_packed(regular: wp.array4d(dtype=wp.uint8), rows: wp.array3d(dtype=wp.vec4d),
                        diag: wp.array3d(dtype=wp.float64), u: wp.array4d(dtype=wp.float64),
                        b: wp.array4d(dtype=wp.float64), rc: wp.array4d(dtype=wp.float64),
                        uc: wp.array4d(dtype=wp.float64), w: int, k: int, iy: int):
    """``restrict_residual_packed`` of the coarse row ``iy``: each coarse cell the sum of its four children's
    ``packed_value_residual`` (in the order of its loop), its correction zeroed."""
    ...


@wp.kernel
def restrict_residual_packed_rows(
    # In:
    regular: wp.array4d(dtype=wp.uint8),
    rows: wp.array3d(dtype=wp.vec4d),
    diag: wp.array3d(dtype=wp.float64),
    u: wp.array4d(dtype=wp.float64),
    rhs: wp.array4d(dtype=wp.float64),
    # Out:
    rhs_coarse_out: wp.array4d(dtype=wp.float64),
    u_coarse_out: wp.array4d(dtype=wp.float64),
):
    """``restrict_residual_packed`` with one thread per coarse row, in C++ (``restrict_row_packed``; the CPU form).
    Launch over [w, k, coarse iy]."""
    w, k, iy = wp.tid()
    restrict_row_packed(regular, rows, diag, u, rhs, rhs_coarse_out, u_coarse_out, w, k, iy)


@wp.kernel
def sweep_packed(
    # In:
    color: int,
    omega: wp.float64,
    regular: wp.array4d(dtype=wp.uint8),
    rows: wp.array3d(dtype=wp.vec4d),
    diag: wp.array3d(dtype=wp.float64),
    rhs: wp.array4d(dtype=wp.float64),
    active: wp.array(dtype=int),
    # Out:
    u_out: wp.array4d(dtype=wp.float64),
):
    """``sweep`` of a per-cell level on CUDA from its plain-cell mask and its packed rows (``pack_block_level``
    into [w, k, iy * nx + ix], once a frame): a plain cell reads one byte and its five values, any other its
    packed row, so no thread rebuilds a cut-cell row from phi (divisions on every cut cell, every half sweep,
    and the registers of both row forms). The same values as ``sweep``. Launch over [w, k, iy, half row]."""
    w, k, iy, jx = wp.tid()
    sweep_packed_at(color, omega, regular, rows, diag, rhs, active, u_out, w, k, iy, jx)


@wp.func
def sweep_packed_at(color: int, omega: wp.float64, regular: wp.array4d(dtype=wp.uint8),
                    rows: wp.array3d(dtype=wp.vec4d), diag: wp.array3d(dtype=wp.float64),
                    rhs: wp.array4d(dtype=wp.float64), active: wp.array(dtype=int), u_out: wp.array4d(dtype=wp.float64),
                    w: int, k: int, iy: int, jx: int):
    """``sweep_packed``'s thread (w, k, iy, jx): cell jx of row iy's cells of colour ``color``."""
    nx = u_out.shape[3]
    ix = 2 * jx + ((iy + color) % 2)
    if ix >= nx:
        return
    # Every value the cell may need is loaded before the first branch, so that the loads go out together (the
    # sweep is latency-bound: a load that waits on another costs a round trip to L2). Neighbours at clamped
    # indices (an edge cell is never plain, and its packed row gives an unlinked arm weight 0).
    act = active[w]
    reg_s = slice_view(regular, w, k)  # the slice's views, indexed at [0, 0, ...] (see slice_view)
    u_s = slice_view(u_out, w, k)
    reg = reg_s[0, 0, iy, ix]
    jl, jr, jd, ju = clamped_neighbours(iy, ix, u_out.shape[2], nx)
    old = u_s[0, 0, iy, ix]
    ul = u_s[0, 0, iy, jl]
    ur = u_s[0, 0, iy, jr]
    ud = u_s[0, 0, jd, ix]
    uu = u_s[0, 0, ju, ix]
    b = slice_view(rhs, w, k)[0, 0, iy, ix]
    if act == 0:
        return
    u_s[0, 0, iy, ix] = packed_relaxed(reg, rows_view(rows, w, k), rows_view(diag, w, k), 0, 0, iy * nx + ix, b, old,
                                       ul, ur, ud, uu, omega)


# The CPU's row loops on packed rows, in C++ (``kernels.native``).
@wp.func_native(SLICE_ROWS + """
    const int nx = u.shape[3];
    const int ny = u.shape[2];
    const long sy = u.strides[2] / long(sizeof(double));
    double* U = (double*)row_of(u, iy);
    const double* B = (const double*)row_of(b, iy);
    const unsigned char* R = (const unsigned char*)row_of(regular, iy);
    const double* C = (const double*)slice_of(rows) + 4 * size_t(iy) * nx;
    const double* D = (const double*)slice_of(diag) + size_t(iy) * nx;
    for (int ix = start; ix < nx; ix += 2) {
        const double old = U[ix];
        if (R[ix] == 1) {
            const double S = U[ix - 1] + U[ix + 1] + U[ix - sy] + U[ix + sy];
            U[ix] = old + omega * ((S - B[ix]) / 4.0 - old);
        } else {
            const double W = D[ix];
            if (W == 0.0) {
                U[ix] = W;
                continue;
            }
            // An unlinked neighbour has weight 0 (packed_sum_of reads it as 0): read the cell itself there
            // (in the window, finite) instead of branching on each weight (14 % faster sweeps).
            const double* c = C + 4 * ix;
            const long l = ix > 0 ? ix - 1 : ix;
            const long r = ix < nx - 1 ? ix + 1 : ix;
            const long d = iy > 0 ? ix - sy : ix;
            const long t = iy < ny - 1 ? ix + sy : ix;
            const double S = c[0] * U[l] + c[1] * U[r] + c[2] * U[d] + c[3] * U[t];
            U[ix] = old + omega * ((S - B[ix]) / W - old);
        }
    }
""")
def relax_row_packed(u: wp.array4d(dtype=wp.float64), b: wp.array4d(dtype=wp.float64),
                     regular: wp.array4d(dtype=wp.uint8), rows: wp.array3d(dtype=wp.vec4d),
                     diag: wp.array3d(dtype=wp.float64), w: int, k: int, iy: int, start: int, omega: wp.float64):
    """``sweep_packed``'s update of every cell of row ``iy`` from column ``start`` in steps of 2 (one colour of the
    row; the cells of one colour do not read each other, so their order does not matter)."""
    ...


@wp.func
def relax_slice_packed(u: wp.array4d(dtype=wp.float64), rhs: wp.array4d(dtype=wp.float64),
                       regular: wp.array4d(dtype=wp.uint8), rows: wp.array3d(dtype=wp.vec4d),
                       diag: wp.array3d(dtype=wp.float64), sweeps: int, omega: wp.float64, w: int, k: int):
    """``sweeps`` red-black sweeps of slice (w, k) on the level's packed rows, row by row in C++
    (``relax_row_packed``): the CPU's sweeps (``sweep_slices_packed`` and the fused steps). Each sweep is one pass
    down the rows: row iy's first colour, then row iy - 1's second, whose neighbours of the first colour (rows iy - 2
    to iy) are done by then, while row iy's first colour read the second colour's old values (rows iy - 1 to iy + 1,
    not yet relaxed): the values of a whole first-colour pass then a whole second-colour pass, with each row's cache
    lines read once a sweep instead of twice."""
    ny = u.shape[2]
    for _s in range(sweeps):
        for iy in range(ny + 1):
            if iy < ny:
                relax_row_packed(u, rhs, regular, rows, diag, w, k, iy, iy % 2, omega)
            if iy > 0:
                relax_row_packed(u, rhs, regular, rows, diag, w, k, iy - 1, iy % 2, omega)


@wp.kernel
def sweep_slices_packed(
    # In:
    sweeps: int,
    omega: wp.float64,
    regular: wp.array4d(dtype=wp.uint8),
    rows: wp.array3d(dtype=wp.vec4d),
    diag: wp.array3d(dtype=wp.float64),
    rhs: wp.array4d(dtype=wp.float64),
    active: wp.array(dtype=int),
    # Out:
    u_out: wp.array4d(dtype=wp.float64),
):
    """``sweeps`` red-black sweeps of one slice per thread on the level's packed rows (``sweep_packed``'s values;
    the CPU form, rows in C++: ``relax_row_packed``). Launch over [w, k]."""
    w, k = wp.tid()
    if active[w] == 0:
        return
    relax_slice_packed(u_out, rhs, regular, rows, diag, sweeps, omega, w, k)


@wp.kernel
def smooth_restrict_slices_packed(
    # In:
    sweeps: int,
    omega: wp.float64,
    regular: wp.array4d(dtype=wp.uint8),
    rows: wp.array3d(dtype=wp.vec4d),
    diag: wp.array3d(dtype=wp.float64),
    rhs: wp.array4d(dtype=wp.float64),
    active: wp.array(dtype=int),
    # Out:
    u_out: wp.array4d(dtype=wp.float64),
    rhs_coarse_out: wp.array4d(dtype=wp.float64),
    u_coarse_out: wp.array4d(dtype=wp.float64),
):
    """``sweep_slices_packed`` then ``restrict_residual_packed_rows`` of the same slice by the same thread, while
    the slice is in its core's cache (the CPU's pre-smoothing step; slices are independent, so the values are those
    of the two launches). Launch over [w, k]."""
    w, k = wp.tid()
    smooth_restrict_slice(active[w], sweeps, omega, regular, rows, diag, rhs, u_out, rhs_coarse_out, u_coarse_out,
                          w, k)


@wp.func
def smooth_restrict_slice(act: int, sweeps: int, omega: wp.float64, regular: wp.array4d(dtype=wp.uint8),
                          rows: wp.array3d(dtype=wp.vec4d), diag: wp.array3d(dtype=wp.float64),
                          rhs: wp.array4d(dtype=wp.float64), u: wp.array4d(dtype=wp.float64),
                          rhs_coarse: wp.array4d(dtype=wp.float64), u_coarse: wp.array4d(dtype=wp.float64), w: int,
                          k: int):
    """The CPU's pre-smoothing step of slice (w, k) (its world active: ``act`` 1) and the restriction of its residual
    (``smooth_restrict_slices_packed``, ``vcycle_slices_packed``)."""
    if act == 1:
        relax_slice_packed(u, rhs, regular, rows, diag, sweeps, omega, w, k)
    for iy in range(rhs_coarse.shape[2]):
        restrict_row_packed(regular, rows, diag, u, rhs, rhs_coarse, u_coarse, w, k, iy)


@wp.kernel
def prolong_smooth_slices_packed(
    # In:
    scale: wp.float64,
    e: wp.array4d(dtype=wp.float64),
    dirichlet: wp.array2d(dtype=int),
    sweeps: int,
    omega: wp.float64,
    regular: wp.array4d(dtype=wp.uint8),
    rows: wp.array3d(dtype=wp.vec4d),
    diag: wp.array3d(dtype=wp.float64),
    rhs: wp.array4d(dtype=wp.float64),
    active: wp.array(dtype=int),
    # Out:
    u_out: wp.array4d(dtype=wp.float64),
):
    """``prolong_add_rows`` then ``sweep_slices_packed`` of the same slice by the same thread (the CPU's
    post-smoothing step; the values of the two launches). Launch over [w, k]."""
    w, k = wp.tid()
    if active[w] == 0:
        return
    prolong_smooth_slice(scale, e, ghost_sign(dirichlet[w, k]), sweeps, omega, regular, rows, diag, rhs, u_out, w, k)


@wp.func
def prolong_smooth_slice(scale: wp.float64, e: wp.array4d(dtype=wp.float64), gs: wp.float64, sweeps: int,
                         omega: wp.float64, regular: wp.array4d(dtype=wp.uint8), rows: wp.array3d(dtype=wp.vec4d),
                         diag: wp.array3d(dtype=wp.float64), rhs: wp.array4d(dtype=wp.float64),
                         u: wp.array4d(dtype=wp.float64), w: int, k: int):
    """The CPU's prolongation of the coarse correction ``e`` into slice (w, k) (border mirror sign ``gs``) and its
    post-smoothing step (``prolong_smooth_slices_packed``, ``vcycle_slices_packed``)."""
    for iy in range(u.shape[2]):
        prolong_row(scale, e, gs, u, w, k, iy)
    relax_slice_packed(u, rhs, regular, rows, diag, sweeps, omega, w, k)


@wp.struct
class CellLevel:
    """One level's arrays as the kernels that walk several levels read them: u, the right-hand side, the plain-cell
    mask and the packed rows (``pack_block_level`` / ``pack_level_rows``). The grid V-cycle (of its block level only
    u and rhs are read) and the CPU's V-cycle a slice at a time (``vcycle_slices_packed``)."""

    u: wp.array4d(dtype=wp.float64)
    rhs: wp.array4d(dtype=wp.float64)
    regular: wp.array4d(dtype=wp.uint8)
    rows: wp.array3d(dtype=wp.vec4d)
    diag: wp.array3d(dtype=wp.float64)


@wp.kernel
def vcycle_slices_packed(
    # In:
    top: int,
    pre_smooth: int,
    post_smooth: int,
    coarse_pre_smooth: int,
    coarse_post_smooth: int,
    coarse_sweeps: int,
    omega: wp.float64,
    coarse_omega: wp.float64,
    scale: wp.float64,
    levels: wp.array(dtype=CellLevel),
    dirichlet: wp.array2d(dtype=int),
    active: wp.array(dtype=int),
    norms: int,
    s_min: wp.float64,
    phi: wp.array4d(dtype=float),
    off_cells: wp.array3d(dtype=int),
    off_count: wp.array2d(dtype=int),
    native: int,
    skip: wp.array(dtype=int),
    # Out:
    r2_out: wp.array(dtype=wp.float64),
    b2_out: wp.array(dtype=wp.float64),
):
    """A whole V-cycle from level ``top`` of ``levels`` (the CPU's packed levels, finest first) a slice a thread
    (``pre_smooth`` / ``post_smooth`` sweeps on level 0, ``coarse_pre_smooth`` / ``coarse_post_smooth`` below it):
    the launches of ``smooth_restrict_slices_packed`` down, ``sweep_slices_packed`` on the coarsest level and
    ``prolong_smooth_slices_packed`` up, each slice through every level before the next (slices are independent,
    so the values are those launches'), so a slice's levels stay in its core's cache through the cycle. With
    ``norms`` 1 (``top`` 0) the slice's residual norms too, as ``residual_norms_slices`` adds them (the same
    slices in the same order: the same bits; none while ``skip[0]`` > 0), while its finest level is still in
    cache. Launch over [w, k]."""
    w, k = wp.tid()
    act = active[w]
    last = levels.shape[0] - 1
    for li in range(top, last):
        f = levels[li]
        c = levels[li + 1]
        pre = coarse_pre_smooth
        if li == 0:
            pre = pre_smooth
        smooth_restrict_slice(act, pre, omega, f.regular, f.rows, f.diag, f.rhs, f.u, c.rhs, c.u, w, k)
    d = dirichlet[w, k]
    if act == 1:
        c = levels[last]
        relax_slice_packed(c.u, c.rhs, c.regular, c.rows, c.diag, coarse_sweeps, coarse_omega, w, k)
        gs = ghost_sign(d)
        for j in range(last - top):
            li = last - 1 - j
            f = levels[li]
            c = levels[li + 1]
            post = coarse_post_smooth
            if li == 0:
                post = post_smooth
            prolong_smooth_slice(scale, c.u, gs, post, omega, f.regular, f.rows, f.diag, f.rhs, f.u, w, k)
    if norms == 1 and skip[0] == 0:
        f = levels[top]
        add_slice_norms(s_min, phi, f.u, f.rhs, d, f.regular, off_cells, off_count[w, k], native, w, k, r2_out,
                        b2_out)


@wp.kernel
def sweep_slices(
    # In:
    sweeps: int,
    omega: wp.float64,
    s_min: wp.float64,
    phi: wp.array4d(dtype=float),
    arms: wp.array4d(dtype=wp.vec4),
    use_arms: int,
    rhs: wp.array4d(dtype=wp.float64),
    dirichlet: wp.array2d(dtype=int),
    active: wp.array(dtype=int),
    regular: wp.array4d(dtype=wp.uint8),
    # Out:
    u_out: wp.array4d(dtype=wp.float64),
):
    """``sweeps`` red-black sweeps of one slice per thread, in the same order as ``sweep`` (so the result is
    the same): the CPU form, where threads run one after another anyway and launches cost more than cells.
    Launch over [w, k]."""
    w, k = wp.tid()
    if active[w] == 0:
        return
    ny = phi.shape[2]
    nx = phi.shape[3]
    d = dirichlet[w, k]
    for _s in range(sweeps):
        for color in range(2):
            for iy in range(ny):
                for ix in range((iy + color) % 2, nx, 2):
                    if regular[w, k, iy, ix] == wp.uint8(1):
                        old = u_out[w, k, iy, ix]
                        S = u_out[w, k, iy, ix - 1] + u_out[w, k, iy, ix + 1] + u_out[w, k, iy - 1, ix] + u_out[w, k, iy + 1, ix]
                        u_out[w, k, iy, ix] = sor_value(old, S, rhs[w, k, iy, ix], wp.float64(4.0), omega)
                    else:
                        relax_cell(omega, s_min, phi, arms, use_arms, rhs, d, u_out, w, k, iy, ix)


@wp.kernel
def mark_regular(
    # In:
    lanes: int,
    phi: wp.array4d(dtype=float),
    arms: wp.array4d(dtype=wp.vec4),
    use_arms: int,
    # Out:
    regular_out: wp.array4d(dtype=wp.uint8),
):
    """1 where the cell's row is the plain 5-point one: its four neighbours inside the window and on its side
    (coarse levels, ``use_arms`` = 1: its four stored arms plain links) and phi != 0."""
    w, k, iy, lane = wp.tid()
    ny = phi.shape[2]
    nx = phi.shape[3]
    phi_s = slice_view(phi, w, k)  # the slice's views, indexed at [0, 0, y, x] (see slice_view)
    out_s = slice_view(regular_out, w, k)
    for ix in range(lane, nx, lanes):
        r = wp.uint8(0)
        p = phi_s[0, 0, iy, ix]
        if use_arms == 1:
            a = arms[w, k, iy, ix]
            if p != 0.0 and a[0] > 1.5 and a[1] > 1.5 and a[2] > 1.5 and a[3] > 1.5:
                r = wp.uint8(1)
        else:
            # The four neighbours loaded before the first branch (clamped: an edge cell is never plain).
            jl, jr, jd, ju = clamped_neighbours(iy, ix, ny, nx)
            ql = phi_s[0, 0, iy, jl]
            qr = phi_s[0, 0, iy, jr]
            qd = phi_s[0, 0, jd, ix]
            qu = phi_s[0, 0, ju, ix]
            pos = p > 0.0
            if (ix > 0 and iy > 0 and ix < nx - 1 and iy < ny - 1 and p != 0.0 and (ql > 0.0) == pos
                    and (qr > 0.0) == pos and (qd > 0.0) == pos and (qu > 0.0) == pos):
                r = wp.uint8(1)
        out_s[0, 0, iy, ix] = r


@wp.func_native(SLICE_ROWS + """
    const int nx = phi.shape[3];
    const int ny = phi.shape[2];
    unsigned char* R = (unsigned char*)row_of(regular, iy);
    const float* P = (const float*)row_of(phi, iy);
    if (use_arms == 1) {
        const float* A = (const float*)row_of(arms, iy);  // 4 floats a cell
        for (int ix = 0; ix < nx; ++ix) {
            const float* a = A + 4 * ix;
            R[ix] = (P[ix] != 0.0f && a[0] > 1.5f && a[1] > 1.5f && a[2] > 1.5f && a[3] > 1.5f) ? 1 : 0;
        }
        return;
    }
    if (iy == 0 || iy == ny - 1) {
        for (int ix = 0; ix < nx; ++ix) R[ix] = 0;
        return;
    }
    R[0] = 0;
    R[nx - 1] = 0;
    const float* Pd = (const float*)row_of(phi, iy - 1);
    const float* Pu = (const float*)row_of(phi, iy + 1);
    for (int ix = 1; ix < nx - 1; ++ix) {
        const float p = P[ix];
        const bool pos = p > 0.0f;
        R[ix] = (p != 0.0f && (P[ix - 1] > 0.0f) == pos && (P[ix + 1] > 0.0f) == pos && (Pd[ix] > 0.0f) == pos
                 && (Pu[ix] > 0.0f) == pos) ? 1 : 0;
    }
""")
def mark_regular_row(phi: wp.array4d(dtype=float), arms: wp.array4d(dtype=wp.vec4), use_arms: int,
                     regular: wp.array4d(dtype=wp.uint8), w: int, k: int, iy: int):
    """``mark_regular`` of the cells of row ``iy``."""
    ...


@wp.kernel
def mark_regular_rows(
    # In:
    phi: wp.array4d(dtype=float),
    arms: wp.array4d(dtype=wp.vec4),
    use_arms: int,
    # Out:
    regular_out: wp.array4d(dtype=wp.uint8),
):
    """``mark_regular`` a row a thread, in C++ (the CPU; ``mark_regular_row``). Launch over [w, k, iy]."""
    w, k, iy = wp.tid()
    mark_regular_row(phi, arms, use_arms, regular_out, w, k, iy)


@wp.func_native(SLICE_ROWS + """
    // Four partial sums, one a column mod 4, added pairwise at the end: four independent chains of adds instead of
    // one (the loop was bound by its adds' latency). The plain cells are inner cells (an edge cell is never plain).
    const int nx = u.shape[3];
    const int ny = u.shape[2];
    const long sy = u.strides[2] / long(sizeof(double));
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
    for (int iy = 1; iy < ny - 1; ++iy) {
        const double* U = (const double*)row_of(u, iy);
        const double* B = (const double*)row_of(b, iy);
        const unsigned char* R = (const unsigned char*)row_of(regular, iy);
        auto sq = [&](int ix) -> double {  // the plain residual's square, 0 off the mask
            const double r = B[ix] - (U[ix - 1] + U[ix + 1] + U[ix - sy] + U[ix + sy] - 4.0 * U[ix]);
            return R[ix] == 1 ? r * r : 0.0;
        };
        int ix = 1;
        for (; ix + 3 < nx - 1; ix += 4) {
            s0 += sq(ix);
            s1 += sq(ix + 1);
            s2 += sq(ix + 2);
            s3 += sq(ix + 3);
        }
        for (; ix < nx - 1; ++ix)
            s0 += sq(ix);
    }
    return (s0 + s1) + (s2 + s3);
""")
def plain_residual_squares(u: wp.array4d(dtype=wp.float64), b: wp.array4d(dtype=wp.float64),
                           regular: wp.array4d(dtype=wp.uint8), w: int, k: int) -> wp.float64:
    """The sum of ``plain_residual``^2 over the plain cells of slice (w, k) (inner cells: an edge cell is never
    plain), in four partial sums (a column mod 4 each, then (s0 + s1) + (s2 + s3)): the one chain of adds had bound
    the loop by their latency. CPU, 120 x 120 x 18: a check's norms 1.07 -> 0.70 ms with ``slice_squares``
    (2026-12-22)."""
    ...


@wp.func_native(SLICE_ROWS + """
    // fine_residual of the cells listed in off_cells[w, k, :count] (stencil_fine, cut_cell_row, arm, sw_row and
    // row_residual, their operations in the same order), their squares added to r2 in list order.
    const int nx = u.shape[3];
    const int ny = u.shape[2];
    const long sy = u.strides[2] / long(sizeof(double));
    const long py = phi.strides[2] / long(sizeof(float));
    const int* C = (const int*)slice_of(off_cells);
    auto arm = [&](float p, int inside, float q, double vq, double& len, double& act, double& val) {
        if (inside == 1) {
            if ((p > 0.0f) == (q > 0.0f)) {
                len = 1.0; act = 1.0; val = vq;
            } else {
                len = double(p) / (double(p) - double(q)); act = 1.0; val = 0.0;
            }
        } else if (dirichlet == 1) {
            len = 0.5; act = 1.0; val = 0.0;
        } else {
            len = 1.0; act = 0.0; val = 0.0;
        }
    };
    auto mn = [](double a, double b) { return (a <= b) ? a : ((b == b) ? b : a); };  // wp.min on the CPU
    for (int j = 0; j < count; ++j) {
        const int c = C[j];
        const int iy = c / nx;
        const int ix = c - iy * nx;
        const float* P = (const float*)row_of(phi, iy) + ix;
        const double* U = (const double*)row_of(u, iy) + ix;
        const double b = ((const double*)row_of(rhs, iy))[ix];
        const float p = P[0];
        const int il = ix > 0 ? 1 : 0, ir = ix < nx - 1 ? 1 : 0, id = iy > 0 ? 1 : 0, iu = iy < ny - 1 ? 1 : 0;
        float ql = p, qr = p, qd = p, qu = p;
        double ul = 0.0, ur = 0.0, ud = 0.0, uu = 0.0;
        if (il) { ql = P[-1]; ul = U[-1]; }
        if (ir) { qr = P[1]; ur = U[1]; }
        if (id) { qd = P[-py]; ud = U[-sy]; }
        if (iu) { qu = P[py]; uu = U[sy]; }
        double W, S;
        int pinned = 0;
        const bool pos = p > 0.0f;
        if (il && ir && id && iu && p != 0.0f && (ql > 0.0f) == pos && (qr > 0.0f) == pos && (qd > 0.0f) == pos
                && (qu > 0.0f) == pos) {
            W = 4.0;
            S = ul + ur + ud + uu;
        } else {
            double sl, al, vl, sr, ar, vr, sd, ad, vd, su, au, vu;
            arm(p, il, ql, ul, sl, al, vl);
            arm(p, ir, qr, ur, sr, ar, vr);
            arm(p, id, qd, ud, sd, ad, vd);
            arm(p, iu, qu, uu, su, au, vu);
            pinned = (mn(mn(sl, sr), mn(sd, su)) < s_min || p == 0.0f) ? 1 : 0;
            const double wl = al * 2.0 / (sl * (sl + sr));
            const double wr = ar * 2.0 / (sr * (sl + sr));
            const double wd = ad * 2.0 / (sd * (sd + su));
            const double wu = au * 2.0 / (su * (sd + su));
            W = wl + wr + wd + wu;
            S = wl * vl + wr * vr + wd * vd + wu * vu;
        }
        const double r = pinned == 1 ? -U[0] : b - (S - W * U[0]);
        r2 += r * r;
    }
    return r2;
""")
def off_mask_residual_squares(r2: wp.float64, s_min: wp.float64, phi: wp.array4d(dtype=float),
                              u: wp.array4d(dtype=wp.float64), rhs: wp.array4d(dtype=wp.float64), dirichlet: int,
                              off_cells: wp.array3d(dtype=int), count: int, w: int, k: int) -> wp.float64:
    """``r2`` + the sum of ``fine_residual``^2 over the ``count`` cells ``off_cells[w, k]`` lists, in that order
    (``residual_norms_slices``' loop in C++)."""
    ...


@wp.func_native(SLICE_ROWS + """
    double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;  // four chains, added pairwise (see plain_residual_squares)
    const int nx = b.shape[3];
    for (int iy = 0; iy < b.shape[2]; ++iy) {
        const double* B = (const double*)row_of(b, iy);
        int ix = 0;
        for (; ix + 3 < nx; ix += 4) {
            s0 += B[ix] * B[ix];
            s1 += B[ix + 1] * B[ix + 1];
            s2 += B[ix + 2] * B[ix + 2];
            s3 += B[ix + 3] * B[ix + 3];
        }
        for (; ix < nx; ++ix)
            s0 += B[ix] * B[ix];
    }
    return (s0 + s1) + (s2 + s3);
""")
def slice_squares(b: wp.array4d(dtype=wp.float64), w: int, k: int) -> wp.float64:
    """The sum of b^2 over slice (w, k), in four partial sums as ``plain_residual_squares``."""
    ...


@wp.kernel
def list_off_mask(
    # In:
    regular: wp.array4d(dtype=wp.uint8),
    # Out:
    cells_out: wp.array3d(dtype=int),
    count_out: wp.array2d(dtype=int),
):
    """The cells off a level's plain-cell mask, per slice: their row-major indices into ``cells_out[w, k, :n]``,
    n into ``count_out[w, k]`` (``list_off_mask_slice``, in C++). Launch over [w, k]."""
    w, k = wp.tid()
    count_out[w, k] = list_off_mask_slice(regular, cells_out, w, k)


@wp.func_native(SLICE_ROWS + """
    const int nx = regular.shape[3];
    int* C = (int*)slice_of(cells);
    int n = 0;
    for (int iy = 0; iy < regular.shape[2]; ++iy) {
        const unsigned char* R = (const unsigned char*)row_of(regular, iy);
        for (int ix = 0; ix < nx; ++ix) {
            if (R[ix] != 1)
                C[n++] = iy * nx + ix;
        }
    }
    return n;
""")
def list_off_mask_slice(regular: wp.array4d(dtype=wp.uint8), cells: wp.array3d(dtype=int), w: int, k: int) -> int:
    """Slice (w, k)'s cells off the plain-cell mask, row-major, into ``cells[w, k, :n]``; returns n."""
    ...


@wp.kernel
def residual_norms_slices(
    # In:
    s_min: wp.float64,
    phi: wp.array4d(dtype=float),
    u: wp.array4d(dtype=wp.float64),
    rhs: wp.array4d(dtype=wp.float64),
    dirichlet: wp.array2d(dtype=int),
    regular: wp.array4d(dtype=wp.uint8),
    off_cells: wp.array3d(dtype=int),
    off_count: wp.array2d(dtype=int),
    skip: wp.array(dtype=int),
    native: int,
    # Out:
    r2_out: wp.array(dtype=wp.float64),
    b2_out: wp.array(dtype=wp.float64),
):
    """Accumulate ||b - A u||^2 and ||b||^2 per world (zero them first) with one thread per slice (the CPU form;
    ``residual_norms_cells``: CUDA's): the plain cells' residuals in C++
    (``plain_residual_squares``), every other cell's from phi (``fine_residual``, the cells ``list_off_mask``
    listed; ``native`` 1: the same arithmetic in C++, ``off_mask_residual_squares``), never from the packed rows.
    Does nothing while ``skip[0]`` > 0 (a V-cycle whose check ``check_convergence`` skips). Launch over [w, k]."""
    w, k = wp.tid()
    if skip[0] > 0:
        return
    add_slice_norms(s_min, phi, u, rhs, dirichlet[w, k], regular, off_cells, off_count[w, k], native, w, k, r2_out,
                    b2_out)


@wp.func
def add_slice_norms(s_min: wp.float64, phi: wp.array4d(dtype=float), u: wp.array4d(dtype=wp.float64),
                    rhs: wp.array4d(dtype=wp.float64), d: int, regular: wp.array4d(dtype=wp.uint8),
                    off_cells: wp.array3d(dtype=int), count: int, native: int, w: int, k: int,
                    r2_out: wp.array(dtype=wp.float64), b2_out: wp.array(dtype=wp.float64)):
    """Slice (w, k)'s ||b - A u||^2 and ||b||^2 added into ``r2_out[w]`` / ``b2_out[w]`` (``residual_norms_slices``,
    and the end of ``vcycle_slices_packed``'s V-cycle of the slice)."""
    nx = u.shape[3]
    r2 = plain_residual_squares(u, rhs, regular, w, k)
    if native == 1:
        r2 = off_mask_residual_squares(r2, s_min, phi, u, rhs, d, off_cells, count, w, k)
    else:
        for j in range(count):
            c = off_cells[w, k, j]
            iy = c // nx
            r = fine_residual(s_min, phi, u, rhs, d, w, k, iy, c - iy * nx)
            r2 += r * r
    wp.atomic_add(r2_out, w, r2)
    wp.atomic_add(b2_out, w, slice_squares(rhs, w, k))


@wp.func
def cell_norm_terms(s_min: wp.float64, phi: wp.array(dtype=float), u: wp.array(dtype=wp.float64),
                    rhs: wp.array(dtype=wp.float64), dirichlet: wp.array2d(dtype=int), w: int, ny: int, nx: int,
                    i: int):
    """(residual, right-hand side) of the finest level's cell ``i`` (row-major over [k, iy, ix]) of world w, for
    the residual norms (``residual_norms_cells``), on the world's flat views of phi, u and b (``world_view``)."""
    k = i // (ny * nx)
    rem = i - k * ny * nx
    iy = rem // nx
    ix = rem - iy * nx
    # Every value the row may need is loaded before the first branch (as in sweep_packed): neighbours at
    # clamped indices, which the row ignores at the grid's edge.
    jl, jr, jd, ju = clamped_neighbours(iy, ix, ny, nx)
    il = i + jl - ix
    ir = i + jr - ix
    id = i + (jd - iy) * nx
    iu = i + (ju - iy) * nx
    d = dirichlet[w, k]
    p = phi[i]
    ql = phi[il]
    qr = phi[ir]
    qd = phi[id]
    qu = phi[iu]
    uc = u[i]
    ul = u[il]
    ur = u[ir]
    ud = u[id]
    uu = u[iu]
    b = rhs[i]
    r = fine_residual_of(s_min, p, ql, qr, qd, qu, uc, ul, ur, ud, uu, b, int(ix > 0), int(ix < nx - 1),
                         int(iy > 0), int(iy < ny - 1), d)
    return r, b


@wp.kernel(cuda_max_registers=CAPPED_REGISTERS)
def residual_norms_cells(
    # In:
    s_min: wp.float64,
    phi: wp.array4d(dtype=float),
    u: wp.array4d(dtype=wp.float64),
    rhs: wp.array4d(dtype=wp.float64),
    dirichlet: wp.array2d(dtype=int),
    skip: wp.array(dtype=int),
    # Out:
    parts_out: wp.array3d(dtype=wp.float64),
):
    """``residual_norms_slices`` with threads over cells (the CUDA form): thread ``lane`` of block ``blk`` adds the
    cells ``blk * block + lane`` + j x (blocks x block) of world w (one cell each where the grid has at most that
    many: the solver sizes ``blocks`` by the device's SMs, so that on a large grid each thread walks many cells and
    the block reductions are few); each block's two sums (block reductions, no atomics) go to
    ``parts_out[w, block]`` ([.., 0] ||r||^2, [.., 1] ||b||^2), which ``reduce_norms`` adds in a fixed order. Launch
    with ``wp.launch_tiled`` over [w, blocks], blocks = ``parts_out.shape[1]``, block = the block size in effect.
    Does nothing while ``skip[0]`` > 0."""
    w, blk, lane = wp.tid()
    if skip[0] > 0:  # the same for every thread of the block: none reaches the tile stores
        return
    K = phi.shape[1]
    ny = phi.shape[2]
    nx = phi.shape[3]
    phi_w = world_view(phi, w)
    u_w = world_view(u, w)
    rhs_w = world_view(rhs, w)
    r2 = wp.float64(0.0)
    b2 = wp.float64(0.0)
    for i in range(blk * wp.block_dim() + lane, K * ny * nx, parts_out.shape[1] * wp.block_dim()):
        r, b = cell_norm_terms(s_min, phi_w, u_w, rhs_w, dirichlet, w, ny, nx, i)
        r2 += r * r
        b2 += b * b
    sums = wp.tile_sum(wp.tile(wp.vec2d(r2, b2), preserve_type=True))[0]  # one block reduction of both sums
    if lane == 0:
        parts_out[w, blk, 0] = sums[0]
        parts_out[w, blk, 1] = sums[1]


@wp.kernel
def reduce_norms(
    # In:
    parts: wp.array3d(dtype=wp.float64),
    skip: wp.array(dtype=int),
    # Out:
    r2_out: wp.array(dtype=wp.float64),
    b2_out: wp.array(dtype=wp.float64),
):
    """Add ``residual_norms_cells``' per-block partials of world w to ``r2_out[w]`` / ``b2_out[w]`` in a fixed
    order (a fixed stride per thread, then a block reduction; one add per world into the accumulators, which
    their readers zero; nothing while ``skip[0]`` > 0). Launch with ``wp.launch_tiled`` over [w]."""
    w, lane = wp.tid()
    if skip[0] > 0:
        return
    add_norm_parts(parts, w, lane, r2_out, b2_out)


@wp.func
def add_norm_parts(parts: wp.array3d(dtype=wp.float64), w: int, lane: int, r2_out: wp.array(dtype=wp.float64),
                   b2_out: wp.array(dtype=wp.float64)):
    """World w's per-block partials (``parts[w, :, 0]`` ||r||^2, ``[.., 1]`` ||b||^2) added into ``r2_out[w]`` /
    ``b2_out[w]`` by the block (``lane``: this thread): a fixed stride per thread, then a block reduction, one add
    per world (``reduce_norms``, ``reduce_check_convergence``)."""
    r2 = wp.float64(0.0)
    b2 = wp.float64(0.0)
    for b in range(lane, parts.shape[1], wp.block_dim()):
        r2 += parts[w, b, 0]
        b2 += parts[w, b, 1]
    wp.tile_atomic_add(r2_out, wp.tile_sum(wp.tile(r2)), offset=w)
    wp.tile_atomic_add(b2_out, wp.tile_sum(wp.tile(b2)), offset=w)


@wp.func
def row_residual(W: wp.float64, S: wp.float64, pinned: int, ui: wp.float64, bi: wp.float64):
    """b_i - (A u)_i of the scaled row (S - W h_i = b_i; pinned rows: -u_i)."""
    if pinned == 1:
        return -ui
    return bi - (S - W * ui)


@wp.func
def plain_residual(u: wp.array4d(dtype=wp.float64), rhs: wp.array4d(dtype=wp.float64), w: int, k: int, iy: int,
                   ix: int):
    """``row_residual`` of a plain 5-point cell (the plain-cell mask's fast path)."""
    return rhs[w, k, iy, ix] - (u[w, k, iy, ix - 1] + u[w, k, iy, ix + 1] + u[w, k, iy - 1, ix]
                                + u[w, k, iy + 1, ix] - wp.float64(4.0) * u[w, k, iy, ix])


@wp.func
def fine_residual(s_min: wp.float64, phi: wp.array4d(dtype=float), u: wp.array4d(dtype=wp.float64),
                  rhs: wp.array4d(dtype=wp.float64), dirichlet: int, w: int, k: int, iy: int, ix: int):
    """b_i - (A u)_i of a cell of the finest level (``stencil_fine``)."""
    W, S, pinned = stencil_fine(phi, u, w, k, iy, ix, dirichlet, s_min)
    return row_residual(W, S, pinned, u[w, k, iy, ix], rhs[w, k, iy, ix])


@wp.func
def fine_residual_of(s_min: wp.float64, p: float, ql: float, qr: float, qd: float, qu: float, uc: wp.float64,
                     ul: wp.float64, ur: wp.float64, ud: wp.float64, uu: wp.float64, b: wp.float64, il: int, ir: int,
                     id: int, iu: int, dirichlet: int):
    """``fine_residual`` on values already loaded: phi and u of the cell and its four neighbours (``cut_cell_row``
    ignores those its flags il / ir / id / iu put off the grid) and its b."""
    W, S, pinned = cut_cell_row(p, ql, qr, qd, qu, il, ir, id, iu, ul, ur, ud, uu, dirichlet, s_min)
    return row_residual(W, S, pinned, uc, b)


@wp.func
def fine_residual_masked(s_min: wp.float64, phi: wp.array4d(dtype=float), u: wp.array4d(dtype=wp.float64),
                         rhs: wp.array4d(dtype=wp.float64), regular: wp.array4d(dtype=wp.uint8), dirichlet: int,
                         w: int, k: int, iy: int, ix: int):
    """``fine_residual`` reading the plain-cell mask first (the CPU row kernels)."""
    if regular[w, k, iy, ix] == wp.uint8(1):
        return plain_residual(u, rhs, w, k, iy, ix)
    return fine_residual(s_min, phi, u, rhs, dirichlet, w, k, iy, ix)


@wp.func
def cell_residual(s_min: wp.float64, phi: wp.array4d(dtype=float), arms: wp.array4d(dtype=wp.vec4), use_arms: int,
                  u: wp.array4d(dtype=wp.float64), rhs: wp.array4d(dtype=wp.float64), dirichlet: int, w: int, k: int,
                  iy: int, ix: int):
    """b_i - (A u)_i of a cell of any level (``stencil``)."""
    W, S, pinned = stencil(phi, arms, use_arms, u, w, k, iy, ix, dirichlet, s_min)
    return row_residual(W, S, pinned, u[w, k, iy, ix], rhs[w, k, iy, ix])


@wp.func
def coarse_residual_masked(s_min: wp.float64, phi: wp.array4d(dtype=float), arms: wp.array4d(dtype=wp.vec4),
                           u: wp.array4d(dtype=wp.float64), rhs: wp.array4d(dtype=wp.float64),
                           regular: wp.array4d(dtype=wp.uint8), dirichlet: int, w: int, k: int, iy: int, ix: int):
    """``fine_residual_masked`` of a coarse level (``stencil_arms``; the CPU row kernels)."""
    if regular[w, k, iy, ix] == wp.uint8(1):
        return plain_residual(u, rhs, w, k, iy, ix)
    W, S, pinned = stencil_arms(phi, arms, u, w, k, iy, ix, dirichlet, s_min)
    return row_residual(W, S, pinned, u[w, k, iy, ix], rhs[w, k, iy, ix])


@wp.kernel
def restrict_residual(
    # In:
    s_min: wp.float64,
    phi: wp.array4d(dtype=float),
    arms: wp.array4d(dtype=wp.vec4),
    use_arms: int,
    u: wp.array4d(dtype=wp.float64),
    rhs: wp.array4d(dtype=wp.float64),
    dirichlet: wp.array2d(dtype=int),
    regular: wp.array4d(dtype=wp.uint8),
    # Out:
    rhs_coarse_out: wp.array4d(dtype=wp.float64),
    u_coarse_out: wp.array4d(dtype=wp.float64),
):
    """Coarse right-hand side = sum of the four children's scaled residuals b - A u (= 4 x their mean, since
    coarse rows are scaled by (2 res)^2); the coarse correction starts at 0. ``arms``/``use_arms``: the fine
    level's (see ``stencil``; ``regular`` is not read). Launch over the coarse grid."""
    w, k, iy, ix = wp.tid()
    d = dirichlet[w, k]
    r = wp.float64(0.0)
    # The children one after another in a loop Warp does not unroll (its bound is not a constant): one inlined
    # residual instead of four, 98 registers a thread instead of 176 (sm_90), so twice the blocks fit an SM.
    for q in range(4 + 0 * d):
        r += cell_residual(s_min, phi, arms, use_arms, u, rhs, d, w, k, 2 * iy + q // 2, 2 * ix + q % 2)
    rhs_coarse_out[w, k, iy, ix] = r
    u_coarse_out[w, k, iy, ix] = wp.float64(0.0)


@wp.kernel
def restrict_residual_rows(
    # In:
    s_min: wp.float64,
    phi: wp.array4d(dtype=float),
    arms: wp.array4d(dtype=wp.vec4),
    use_arms: int,
    u: wp.array4d(dtype=wp.float64),
    rhs: wp.array4d(dtype=wp.float64),
    dirichlet: wp.array2d(dtype=int),
    regular: wp.array4d(dtype=wp.uint8),
    # Out:
    rhs_coarse_out: wp.array4d(dtype=wp.float64),
    u_coarse_out: wp.array4d(dtype=wp.float64),
):
    """``restrict_residual`` with one thread per coarse row (the CPU form). Launch over [w, k, coarse iy]."""
    w, k, iy = wp.tid()
    d = dirichlet[w, k]
    fy = 2 * iy
    for ix in range(rhs_coarse_out.shape[3]):
        fx = 2 * ix
        r = wp.float64(0.0)
        if use_arms == 0:  # two loops rather than one generic call: the CPU compiler keeps each one lean
            r = (fine_residual_masked(s_min, phi, u, rhs, regular, d, w, k, fy, fx)
                 + fine_residual_masked(s_min, phi, u, rhs, regular, d, w, k, fy, fx + 1)
                 + fine_residual_masked(s_min, phi, u, rhs, regular, d, w, k, fy + 1, fx)
                 + fine_residual_masked(s_min, phi, u, rhs, regular, d, w, k, fy + 1, fx + 1))
        else:
            r = (coarse_residual_masked(s_min, phi, arms, u, rhs, regular, d, w, k, fy, fx)
                 + coarse_residual_masked(s_min, phi, arms, u, rhs, regular, d, w, k, fy, fx + 1)
                 + coarse_residual_masked(s_min, phi, arms, u, rhs, regular, d, w, k, fy + 1, fx)
                 + coarse_residual_masked(s_min, phi, arms, u, rhs, regular, d, w, k, fy + 1, fx + 1))
        rhs_coarse_out[w, k, iy, ix] = r
        u_coarse_out[w, k, iy, ix] = wp.float64(0.0)


@wp.func
def coarse_value(e: wp.array4d(dtype=wp.float64), w: int, k: int, iy: int, ix: int, ghost_sign: wp.float64):
    """Coarse correction at (iy, ix), reflected across the window border (x -1 for Dirichlet, +1 for Neumann)."""
    ny = e.shape[2]
    nx = e.shape[3]
    sgn = wp.float64(1.0)
    if iy < 0:
        iy = 0
        sgn = sgn * ghost_sign
    if iy >= ny:
        iy = ny - 1
        sgn = sgn * ghost_sign
    if ix < 0:
        ix = 0
        sgn = sgn * ghost_sign
    if ix >= nx:
        ix = nx - 1
        sgn = sgn * ghost_sign
    return sgn * e[w, k, iy, ix]


@wp.func
def ghost_sign(dirichlet: int):
    if dirichlet == 1:
        return wp.float64(-1.0)
    return wp.float64(1.0)


@wp.func
def prolonged_sum(e: wp.array4d(dtype=wp.float64), d: int, w: int, k: int, iy: int, ix: int):
    """16 x the bilinear interpolation of the cell-centred coarse correction ``e`` at fine cell (iy, ix) (weights 9,
    3, 3, 1; mirrored across the window border: odd for Dirichlet ``d`` = 1, even for Neumann). Every load comes
    before the first branch (latency-bound; see sweep_packed): the four coarse values at clamped indices, their
    mirror signs applied after (``coarse_value``: sgn * e, and 1 * e = e inside the grid)."""
    ny = e.shape[2]
    nx = e.shape[3]
    cy = iy // 2
    cx = ix // 2
    oy = cy - 1
    if iy % 2 == 1:
        oy = cy + 1
    ox = cx - 1
    if ix % 2 == 1:
        ox = cx + 1
    cyc = wp.min(cy, ny - 1)
    cxc = wp.min(cx, nx - 1)
    oyc = wp.min(wp.max(oy, 0), ny - 1)
    oxc = wp.min(wp.max(ox, 0), nx - 1)
    e0 = e[w, k, cyc, cxc]
    e1 = e[w, k, oyc, cxc]
    e2 = e[w, k, cyc, oxc]
    e3 = e[w, k, oyc, oxc]
    if oy >= 0 and ox >= 0 and oy < ny and ox < nx:
        return wp.float64(9.0) * e0 + wp.float64(3.0) * e1 + wp.float64(3.0) * e2 + e3
    gs = ghost_sign(d)
    one = wp.float64(1.0)
    syc = one  # the mirror sign of each coarse row / column that lies outside the grid
    syo = one
    sxc = one
    sxo = one
    if cy != cyc:
        syc = gs
    if oy != oyc:
        syo = gs
    if cx != cxc:
        sxc = gs
    if ox != oxc:
        sxo = gs
    sc = syc * sxc
    s1 = syo * sxc
    s2 = syc * sxo
    s3 = syo * sxo
    return wp.float64(9.0) * (sc * e0) + wp.float64(3.0) * (s1 * e1) + wp.float64(3.0) * (s2 * e2) + s3 * e3


@wp.func
def corrected(u: wp.float64, scale: wp.float64, e: wp.array4d(dtype=wp.float64), d: int, w: int, k: int, iy: int,
              ix: int):
    """u of fine cell (iy, ix) + ``scale`` x the prolonged coarse correction: ``prolong_add``'s value."""
    return u + scale * prolonged_sum(e, d, w, k, iy, ix) / wp.float64(16.0)


@wp.kernel
def prolong_add(
    # In:
    scale: wp.float64,
    e: wp.array4d(dtype=wp.float64),
    dirichlet: wp.array2d(dtype=int),
    active: wp.array(dtype=int),
    # Out:
    u_out: wp.array4d(dtype=wp.float64),
):
    """u += scale x bilinear interpolation of the cell-centred coarse correction (``prolonged_sum``). Launch over the
    fine grid."""
    w, k, iy, ix = wp.tid()
    prolong_at(scale, e, dirichlet, active, u_out, w, k, iy, ix)


@wp.func
def prolong_at(scale: wp.float64, e: wp.array4d(dtype=wp.float64), dirichlet: wp.array2d(dtype=int),
               active: wp.array(dtype=int), u_out: wp.array4d(dtype=wp.float64), w: int, k: int, iy: int, ix: int):
    """``prolong_add``'s thread: fine cell (w, k, iy, ix)."""
    act = active[w]
    u_s = slice_view(u_out, w, k)  # the slice's views, indexed at [0, 0, ...] (see slice_view)
    v = corrected(u_s[0, 0, iy, ix], scale, slice_view(e, w, k), dirichlet[w, k], 0, 0, iy, ix)
    if act == 0:
        return
    u_s[0, 0, iy, ix] = v


@wp.kernel
def sweep_packed_corrected(
    # In:
    color: int,
    omega: wp.float64,
    scale: wp.float64,
    e: wp.array4d(dtype=wp.float64),
    dirichlet: wp.array2d(dtype=int),
    regular: wp.array4d(dtype=wp.uint8),
    rows: wp.array3d(dtype=wp.vec4d),
    diag: wp.array3d(dtype=wp.float64),
    rhs: wp.array4d(dtype=wp.float64),
    active: wp.array(dtype=int),
    # Out:
    u_out: wp.array4d(dtype=wp.float64),
):
    """``prolong_add`` fused into the first sweep after it: the half sweep of ``color`` of ``sweep_packed`` on u +
    the prolonged correction (``corrected``). ``color`` 0, the first half: the cell and its four neighbours are
    corrected as they are read; 1, the second: only the cell (its neighbours are the first half's, corrected and
    relaxed). The two launches give the bits of ``prolong_add`` + one ``sweep_packed`` sweep and leave every cell
    corrected (a pinned cell: 0). Launch over [w, k, iy, half row]."""
    w, k, iy, jx = wp.tid()
    nx = u_out.shape[3]
    ny = u_out.shape[2]
    ix = 2 * jx + ((iy + color) % 2)
    if ix >= nx:
        return
    act = active[w]
    d = dirichlet[w, k]
    u_s = slice_view(u_out, w, k)  # the slice's views, indexed at [0, 0, ...] (see slice_view)
    e_s = slice_view(e, w, k)
    reg = slice_view(regular, w, k)[0, 0, iy, ix]
    jl, jr, jd, ju = clamped_neighbours(iy, ix, ny, nx)
    old = corrected(u_s[0, 0, iy, ix], scale, e_s, d, 0, 0, iy, ix)
    ul = u_s[0, 0, iy, jl]
    ur = u_s[0, 0, iy, jr]
    ud = u_s[0, 0, jd, ix]
    uu = u_s[0, 0, ju, ix]
    if color == 0:
        ul = corrected(ul, scale, e_s, d, 0, 0, iy, jl)
        ur = corrected(ur, scale, e_s, d, 0, 0, iy, jr)
        ud = corrected(ud, scale, e_s, d, 0, 0, jd, ix)
        uu = corrected(uu, scale, e_s, d, 0, 0, ju, ix)
    b = slice_view(rhs, w, k)[0, 0, iy, ix]
    if act == 0:
        return
    u_s[0, 0, iy, ix] = packed_relaxed(reg, rows_view(rows, w, k), rows_view(diag, w, k), 0, 0, iy * nx + ix, b, old,
                                       ul, ur, ud, uu, omega)


@wp.func_native(SLICE_ROWS + """
    const int nx = u.shape[3];
    const int ncy = e.shape[2];
    const int ncx = e.shape[3];
    const long ey = e.strides[2] / long(sizeof(double));
    const double* E = (const double*)slice_of(e);
    double* U = (double*)row_of(u, iy);
    const int cy = iy / 2;
    const int oy = (iy % 2 == 1) ? cy + 1 : cy - 1;
    auto edge = [&](int ix) {  // a cell whose bilinear stencil leaves the coarse grid: mirrored with sign gs
        const int cx = ix / 2;
        const int ox = (ix % 2 == 1) ? cx + 1 : cx - 1;
        double c[4];
        const int ys[4] = {cy, oy, cy, oy};
        const int xs[4] = {cx, cx, ox, ox};
        for (int q = 0; q < 4; ++q) {
            int y = ys[q], x = xs[q];
            double sgn = 1.0;
            if (y < 0) { y = 0; sgn = sgn * gs; }
            if (y >= ncy) { y = ncy - 1; sgn = sgn * gs; }
            if (x < 0) { x = 0; sgn = sgn * gs; }
            if (x >= ncx) { x = ncx - 1; sgn = sgn * gs; }
            c[q] = sgn * E[y * ey + x];
        }
        const double v = 9.0 * c[0] + 3.0 * c[1] + 3.0 * c[2] + c[3];
        U[ix] = U[ix] + scale * v / 16.0;
    };
    if (oy < 0 || oy >= ncy || nx != 2 * ncx) {  // the first and last rows (and a level of odd width)
        for (int ix = 0; ix < nx; ++ix)
            edge(ix);
        return;
    }
    // inside: fine columns 2 cx (other coarse column cx - 1) and 2 cx + 1 (cx + 1), each sum written as edge's
    // (one expression, so the compiler contracts it alike: the same bits)
    const double* Ec = E + cy * ey;
    const double* Eo = E + oy * ey;
    edge(0);
    for (int cx = 1; cx < ncx; ++cx) {
        const double v = 9.0 * Ec[cx] + 3.0 * Eo[cx] + 3.0 * Ec[cx - 1] + Eo[cx - 1];
        U[2 * cx] = U[2 * cx] + scale * v / 16.0;
    }
    for (int cx = 0; cx < ncx - 1; ++cx) {
        const double v = 9.0 * Ec[cx] + 3.0 * Eo[cx] + 3.0 * Ec[cx + 1] + Eo[cx + 1];
        U[2 * cx + 1] = U[2 * cx + 1] + scale * v / 16.0;
    }
    edge(nx - 1);
""")
def prolong_row(scale: wp.float64, e: wp.array4d(dtype=wp.float64), gs: wp.float64,
                u: wp.array4d(dtype=wp.float64), w: int, k: int, iy: int):
    """``prolong_add`` of every cell of the fine row ``iy``: the rows and columns whose bilinear stencil leaves the
    coarse grid by the mirrored form, the inner cells by even and odd columns without per-cell index arithmetic or
    branches, each sum written as one expression like the mirrored form's (the same bits as the former per-cell
    loop, checked on every level size of the bench grids). The CPU, 120 x 120 x 18: 0.57 -> 0.24 ms a prolongation
    of the finest level (2026-12-22)."""
    ...


@wp.kernel
def prolong_add_rows(
    # In:
    scale: wp.float64,
    e: wp.array4d(dtype=wp.float64),
    dirichlet: wp.array2d(dtype=int),
    active: wp.array(dtype=int),
    # Out:
    u_out: wp.array4d(dtype=wp.float64),
):
    """``prolong_add`` with one thread per fine row, in C++ (``prolong_row``; the CPU form). Launch over [w, k, iy]."""
    w, k, iy = wp.tid()
    if active[w] == 0:
        return
    prolong_row(scale, e, ghost_sign(dirichlet[w, k]), u_out, w, k, iy)


@wp.func_native(SLICE_ROWS + """
    const int nx = phi_c.shape[3];
    float* Pc = (float*)row_of(phi_c, iy);
    const float* P0 = (const float*)row_of(phi, 2 * iy);
    const float* P1 = (const float*)row_of(phi, 2 * iy + 1);
    for (int ix = 0; ix < nx; ++ix) {
        const float a = P0[2 * ix], b = P0[2 * ix + 1], c = P1[2 * ix], d = P1[2 * ix + 1];
        const float v = 0.25f * (a + b + c + d);
        Pc[ix] = (a == 0.0f || b == 0.0f || c == 0.0f || d == 0.0f) ? 0.0f : v;
    }
""")
def coarsen_row(phi: wp.array4d(dtype=float), phi_c: wp.array4d(dtype=float), w: int, k: int, iy: int):
    """``coarsen_clearance`` of the cells of coarse row ``iy``."""
    ...


@wp.func
def coarse_mean(a: float, b: float, c: float, d: float):
    """A coarse cell's phi from its four children (``coarsen_clearance``; ``coarsen_row`` is its C++ twin)."""
    v = 0.25 * (a + b + c + d)
    if a == 0.0 or b == 0.0 or c == 0.0 or d == 0.0:
        v = 0.0
    return v


@wp.kernel
def coarsen_clearance_rows(
    # In:
    phi: wp.array4d(dtype=float),
    # Out:
    phi_coarse_out: wp.array4d(dtype=float),
):
    """``coarsen_clearance`` a coarse row a thread, in C++ (the CPU; ``coarsen_row``). Launch over [w, k, coarse iy]."""
    w, k, iy = wp.tid()
    coarsen_row(phi, phi_coarse_out, w, k, iy)


@wp.kernel
def coarsen_clearance(
    # In:
    phi: wp.array4d(dtype=float),
    # Out:
    phi_coarse_out: wp.array4d(dtype=float),
):
    """Coarse phi from the four children: their mean (so the mean of the finest cells under it, whose sign is the
    coarse cell's side), exactly 0 (a pinned coarse cell, h = 0) where one of them is pinned. The sign is all a
    coarse row takes from phi: its arms are measured on the finest phi (``coarse_arms``). Launch over the coarse
    grid."""
    w, k, iy, ix = wp.tid()
    fy = 2 * iy
    fx = 2 * ix
    phi_coarse_out[w, k, iy, ix] = coarse_mean(phi[w, k, fy, fx], phi[w, k, fy, fx + 1], phi[w, k, fy + 1, fx],
                                               phi[w, k, fy + 1, fx + 1])


SIGN_WORD_BITS = 32
"""Samples a word of ``sign_bits`` holds (one bit each)."""
ARMS_SAMPLES_ONLY = wp.constant(1 << 30)
"""A ``bits_from`` of the coarse arms' kernels from which no level reads the sign bits; passed as this constant, the
compiler leaves the bits' code out of the kernel (``coarse_arms``: 130 -> 108 registers a thread for sm_90)."""


@wp.kernel
def sign_bits(
    # In:
    phi0: wp.array4d(dtype=float),
    # Out:
    bits_out: wp.array4d(dtype=wp.uint32),
):
    """The side of every finest cell as bits, along both axes: ``bits_out[w, k, q, L]``, line L < ny is row L (bit j
    of word q: phi0 at ix = 32 q + j is > 0), line ny + x is column x (the same along iy); bits past the window's
    edge are 0. The coarse arms' walks (``walk_line``) read them to find a line's first change of side without
    loading its samples; neighbouring lines' words are neighbours (a warp's walks of an arm's lines load them
    together). Launch over [w, k, words, ny + nx]."""
    w, k, q, line = wp.tid()
    ny = phi0.shape[2]
    nx = phi0.shape[3]
    n = nx
    if line >= ny:
        n = ny
    base = q * SIGN_WORD_BITS
    word = wp.uint32(0)
    if base < n:
        for j in range(wp.min(SIGN_WORD_BITS, n - base)):
            v = float(0.0)
            if line < ny:
                v = phi0[w, k, line, base + j]
            else:
                v = phi0[w, k, base + j, line - ny]
            if v > 0.0:
                word = word | (wp.uint32(1) << wp.uint32(j))
    bits_out[w, k, q, line] = word


@wp.func_native(SLICE_ROWS + """
    const int nx = phi0.shape[3];
    const int ny = phi0.shape[2];
    const int words = bits.shape[2];
    for (int q = 0; q < words; ++q) {  // word q of every line: bits[w, k, q, :]
        unsigned int* B = (unsigned int*)row_of(bits, q);
        for (int y = 0; y < ny; ++y) {  // rows
            const float* P = (const float*)row_of(phi0, y);
            unsigned int word = 0u;
            for (int j = 0; j < 32 && 32 * q + j < nx; ++j) word |= (P[32 * q + j] > 0.0f ? 1u : 0u) << j;
            B[y] = word;
        }
        unsigned int* C = B + ny;  // columns
        for (int x = 0; x < nx; ++x) C[x] = 0u;
        for (int j = 0; j < 32 && 32 * q + j < ny; ++j) {
            const float* P = (const float*)row_of(phi0, 32 * q + j);
            for (int x = 0; x < nx; ++x) C[x] |= (P[x] > 0.0f ? 1u : 0u) << j;
        }
    }
""")
def sign_bits_slice(phi0: wp.array4d(dtype=float), bits: wp.array4d(dtype=wp.uint32), w: int, k: int):
    """``sign_bits`` of slice k."""
    ...


@wp.kernel
def sign_bits_slices(
    # In:
    phi0: wp.array4d(dtype=float),
    # Out:
    bits_out: wp.array4d(dtype=wp.uint32),
):
    """``sign_bits`` a slice a thread, in C++ (the CPU; ``sign_bits_slice``). Launch over [w, k]."""
    w, k = wp.tid()
    sign_bits_slice(phi0, bits_out, w, k)


@wp.func
def low_bit(x: wp.uint32):
    """Index of the lowest set bit of x (x != 0)."""
    return int(wp.bit_count((x & (~x + wp.uint32(1))) - wp.uint32(1)))


@wp.func
def high_bit(x: wp.uint32):
    """Index of the highest set bit of x (x != 0)."""
    v = x | (x >> wp.uint32(1))
    v = v | (v >> wp.uint32(2))
    v = v | (v >> wp.uint32(4))
    v = v | (v >> wp.uint32(8))
    v = v | (v >> wp.uint32(16))
    return int(wp.bit_count(v)) - 1


@wp.func
def word_mask(q: int, lo: int, hi: int):
    """The bits of word ``q`` that lie in samples [lo, hi]."""
    m = ~wp.uint32(0)
    if q == lo // SIGN_WORD_BITS:
        m = m & (~wp.uint32(0) << wp.uint32(lo % SIGN_WORD_BITS))
    if q == hi // SIGN_WORD_BITS:
        m = m & (~wp.uint32(0) >> wp.uint32(SIGN_WORD_BITS - 1 - hi % SIGN_WORD_BITS))
    return m


@wp.func
def window_side(bits: wp.array4d(dtype=wp.uint32), w: int, k: int, line: int, lo: int, hi: int):
    """1 if every sample of ``line`` in [lo, hi] is > 0, -1 if none is, 0 if they are mixed (``sign_bits``)."""
    pos = int(0)
    neg = int(0)
    for q in range(lo // SIGN_WORD_BITS, hi // SIGN_WORD_BITS + 1):
        m = word_mask(q, lo, hi)
        b = bits[w, k, q, line]
        if (b & m) != wp.uint32(0):
            pos = 1
        if (~b & m) != wp.uint32(0):
            neg = 1
    return pos - neg


@wp.func
def first_other_side(bits: wp.array4d(dtype=wp.uint32), w: int, k: int, line: int, lo: int, hi: int, pos: bool,
                     up: int):
    """The first sample of ``line`` in [lo, hi] (from ``lo`` up if ``up`` = 1, else from ``hi`` down) that is not on
    side ``pos`` (phi > 0), or -1 (``sign_bits``)."""
    q0 = lo // SIGN_WORD_BITS
    q1 = hi // SIGN_WORD_BITS
    found = int(-1)
    i = int(0)
    while i <= q1 - q0 and found < 0:
        q = q0 + i
        if up == 0:
            q = q1 - i
        b = bits[w, k, q, line]
        if pos:
            b = ~b
        b = b & word_mask(q, lo, hi)
        if b != wp.uint32(0):
            if up == 1:
                found = q * SIGN_WORD_BITS + low_bit(b)
            else:
                found = q * SIGN_WORD_BITS + high_bit(b)
        i += 1
    return found


@wp.struct
class ArmWindow:
    """Where the coarse arms' functions find a level's window in the arrays they read: the finest window's cells
    (``ny``, ``nx``) and the window cell at index [.., 0, 0] of the finest phi they are given (``oy``, ``ox``), the
    same for the coarse level's phi (``cny``, ``cnx``; ``coy``, ``cox``). Cells are named in window coordinates
    (a walk's clamps and the border tests use the window), arrays indexed at (y - oy, x - ox): the whole grids
    (``whole_window``) or a block's region of them in shared memory (``coarse_tiles_kernel``)."""

    ny: int
    nx: int
    oy: int
    ox: int
    cny: int
    cnx: int
    coy: int
    cox: int


@wp.func
def whole_window(phi0: wp.array4d(dtype=float), phi_c: wp.array4d(dtype=float)):
    """The ``ArmWindow`` of arrays that hold the whole window (origins 0)."""
    win = ArmWindow()
    win.ny = phi0.shape[2]
    win.nx = phi0.shape[3]
    win.oy = 0
    win.ox = 0
    win.cny = phi_c.shape[2]
    win.cnx = phi_c.shape[3]
    win.coy = 0
    win.cox = 0
    return win


@wp.func
def walk_sample(phi0: wp.array4d(dtype=float), win: ArmWindow, w: int, k: int, axis: int, lane: int, along: int):
    """Finest phi at ``along`` on the walk's axis (clamped to the window: the edge cell repeats beyond it, which adds
    no crossing) and ``lane`` across it (window coordinates, see ``ArmWindow``)."""
    if axis == 0:
        return phi0[w, k, lane - win.oy, wp.clamp(along, 0, win.nx - 1) - win.ox]
    return phi0[w, k, wp.clamp(along, 0, win.ny - 1) - win.oy, lane - win.ox]


@wp.func
def crossing(t_prev: float, prev: float, t: float, v: float):
    """The linear zero crossing between samples (t_prev, prev) and (t, v) of a walk."""
    return t_prev + (t - t_prev) * prev / (prev - v)


@wp.func
def walk_step(v: float, t: float, prev: float, t_prev: float, hit: int, d: float, pos: bool):
    """One sample of ``walk_samples``: the linear zero crossing between (t_prev, prev) and (t, v) if it is the first
    change of side; returns (prev, t_prev, hit, d) for the next sample."""
    if hit == 0 and (v > 0.0) != pos:
        d = crossing(t_prev, prev, t, v)
        hit = 1
    return v, t, hit, d


@wp.func
def walk_samples(phi0: wp.array4d(dtype=float), win: ArmWindow, w: int, k: int, axis: int, step: int, start: int,
                 lane: int, block: int, pos: bool):
    """``walk_line`` through every sample: they are loaded four at a time (a walk is otherwise a chain of
    dependent loads) and taken in order, up to the first change of side."""
    m = start + block // 2 - 1
    first = m + 1
    if step < 0:
        first = m
    last = first + step * (block - 1)
    c0 = walk_sample(phi0, win, w, k, axis, lane, m)
    c1 = walk_sample(phi0, win, w, k, axis, lane, m + 1)
    e0 = walk_sample(phi0, win, w, k, axis, lane, last)
    e1 = walk_sample(phi0, win, w, k, axis, lane, last + step)
    prev = 0.5 * (c0 + c1)
    if (prev > 0.0) != pos:
        return float(0.0), 0, 0
    t_prev = float(0.0)
    d = float(block)
    hit = int(0)
    if block == 2:  # the finest level's children (most coarse cells): two samples, then the end, no loop
        s0 = walk_sample(phi0, win, w, k, axis, lane, first)
        prev, t_prev, hit, d = walk_step(s0, 0.5, prev, t_prev, hit, d, pos)
        prev, t_prev, hit, d = walk_step(e0, 1.5, prev, t_prev, hit, d, pos)
        prev, t_prev, hit, d = walk_step(0.5 * (e0 + e1), 2.0, prev, t_prev, hit, d, pos)
        return wp.min(d / 2.0, 1.0), 1, hit
    i = int(0)
    while i < block and hit == 0:  # after the first change of side no sample changes the result
        j1 = wp.min(i + 1, block - 1)
        j2 = wp.min(i + 2, block - 1)
        j3 = wp.min(i + 3, block - 1)
        s0 = walk_sample(phi0, win, w, k, axis, lane, first + step * i)
        s1 = walk_sample(phi0, win, w, k, axis, lane, first + step * j1)
        s2 = walk_sample(phi0, win, w, k, axis, lane, first + step * j2)
        s3 = walk_sample(phi0, win, w, k, axis, lane, first + step * j3)
        prev, t_prev, hit, d = walk_step(s0, float(i) + 0.5, prev, t_prev, hit, d, pos)
        if i + 1 < block:
            prev, t_prev, hit, d = walk_step(s1, float(i + 1) + 0.5, prev, t_prev, hit, d, pos)
        if i + 2 < block:
            prev, t_prev, hit, d = walk_step(s2, float(i + 2) + 0.5, prev, t_prev, hit, d, pos)
        if i + 3 < block:
            prev, t_prev, hit, d = walk_step(s3, float(i + 3) + 0.5, prev, t_prev, hit, d, pos)
        i += 4
    prev, t_prev, hit, d = walk_step(0.5 * (e0 + e1), float(block), prev, t_prev, hit, d, pos)
    return wp.min(d / float(block), 1.0), 1, hit


@wp.func
def walk_line(phi0: wp.array4d(dtype=float), bits: wp.array4d(dtype=wp.uint32), bits_from: int, win: ArmWindow,
              w: int, k: int, axis: int, step: int, start: int, lane: int, block: int, pos: bool):
    """One fine line (``lane`` across the axis) of an arm of a coarse cell of ``block`` x ``block`` finest cells:
    the piecewise-linear finest phi walked from the cell's centre (between fine cells ``start`` + block/2 - 1 and
    ``start`` + block/2 on the axis) one coarse cell in direction ``step`` (+1/-1), to the neighbour's centre:
    the samples at t = 1/2, 3/2, .. block - 1/2 fine cells, then the neighbour's centre at t = block (samples
    clamped to the window). Returns (distance to the first change of side in coarse cells, 1 without one; 1 if
    the line counts, i.e. its value at the centre is on the cell's side ``pos`` (phi > 0), else 0; 1 if it
    changed side). The sides come from ``bits`` (``sign_bits``): a line whose samples are all on one side loads
    none of them, and one that changes side loads the two samples around its first change (and the centre's):
    the same crossing, the same bits, as a walk through every sample (``walk_samples``, which blocks below
    ``bits_from`` take)."""
    if bits_from >= ARMS_SAMPLES_ONLY or block < bits_from:  # (a constant ARMS_SAMPLES_ONLY: no bits code)
        return walk_samples(phi0, win, w, k, axis, step, start, lane, block, pos)
    n_along = win.nx  # the bits are of the whole window (a region's walks take the samples)
    line = lane
    if axis == 1:
        n_along = win.ny
        line = win.ny + lane
    m = start + block // 2 - 1
    first = m + 1
    if step < 0:
        first = m
    last = first + step * (block - 1)
    lo = wp.max(wp.min(m, last + step), 0)  # every sample the walk reads: the centre's two, the walk, the end's two
    hi = wp.min(wp.max(m + 1, last + step), n_along - 1)
    side = window_side(bits, w, k, line, lo, hi)
    if side != 0:
        if (side > 0) == pos:
            return float(1.0), 1, 0
        return float(0.0), 0, 0
    prev = 0.5 * (walk_sample(phi0, win, w, k, axis, lane, m) + walk_sample(phi0, win, w, k, axis, lane, m + 1))
    if (prev > 0.0) != pos:
        return float(0.0), 0, 0
    up = int(1)
    a = first
    b = wp.min(last, n_along - 1)  # samples past the edge repeat the edge's: no first change among them
    if step < 0:
        up = 0
        a = wp.max(last, 0)
        b = first
    j = first_other_side(bits, w, k, line, a, b, pos, up)
    if j >= 0:
        i = (j - first) * step
        t_prev = float(0.0)
        if i > 0:
            prev = walk_sample(phi0, win, w, k, axis, lane, j - step)
            t_prev = float(i - 1) + 0.5
        d = crossing(t_prev, prev, float(i) + 0.5, walk_sample(phi0, win, w, k, axis, lane, j))
        return wp.min(d / float(block), 1.0), 1, 1
    e0 = walk_sample(phi0, win, w, k, axis, lane, last)
    v = 0.5 * (e0 + walk_sample(phi0, win, w, k, axis, lane, last + step))
    if (v > 0.0) != pos:
        d = crossing(float(block - 1) + 0.5, e0, float(block), v)
        return wp.min(d / float(block), 1.0), 1, 1
    return float(1.0), 1, 0


@wp.func
def arm_walk_frame(iy: int, ix: int, block: int, a: int):
    """(axis, step, start, across) of arm ``a`` (-x, +x, -y, +y) of coarse cell (iy, ix) for ``walk_line``."""
    axis = a // 2
    step = 2 * (a % 2) - 1
    start = ix * block
    across = iy * block
    if axis == 1:
        start = iy * block
        across = ix * block
    return axis, step, start, across


@wp.func
def no_walk_depth(bound: float, block: int):
    """|mean phi| from which a coarse cell of ``block`` x ``block`` finest cells, each with |phi| <= ``bound``, is
    wholly on one side: one cell on the other side would pull the mean below bound (1 - 1 / block^2), and half of
    that margin stays well above the float32 rounding of the means of means up to block 128 (beyond: no shortcut)."""
    if block > 128:
        return float(1.0e38)
    return bound * (1.0 - 0.5 / float(block * block))


@wp.func
def arm_neighbour(win: ArmWindow, iy: int, ix: int, a: int):
    """(jy, jx, inside) of the coarse cell arm ``a`` (-x, +x, -y, +y) of cell (iy, ix) points to; ``inside`` 0: the
    window border."""
    jy = iy
    jx = ix
    step = 2 * (a % 2) - 1
    if a < 2:
        jx = ix + step
    else:
        jy = iy + step
    inside = 1
    if jx < 0 or jy < 0 or jx >= win.cnx or jy >= win.cny:
        inside = 0
    return jy, jx, inside


@wp.func
def arm_needs_walk(phi_c: wp.array4d(dtype=float), win: ArmWindow, w: int, k: int, iy: int, ix: int, a: int,
                   deep: float):
    """0 where arm ``a`` of coarse cell (iy, ix) cannot cross a boundary: the cell and the neighbour (or the window
    border) it points to are wholly on one side, which their mean phi shows when it is within a fraction of a
    cell's share of the bound on |phi| (``deep``, see ``coarse_arms``); else 1."""
    p = phi_c[w, k, iy - win.coy, ix - win.cox]
    if wp.abs(p) < deep:
        return 1
    jy, jx, inside = arm_neighbour(win, iy, ix, a)
    if inside == 0:
        return 0
    q = phi_c[w, k, jy - win.coy, jx - win.cox]
    if wp.abs(q) >= deep and (q > 0.0) == (p > 0.0):
        return 0
    return 1


@wp.func
def coarse_arm_code(phi_c: wp.array4d(dtype=float), win: ArmWindow, w: int, k: int, iy: int, ix: int, a: int,
                    total: float, counted: float, found: float):
    """The stored arm (see ``ARM_LINK``) ``a`` (-x, +x, -y, +y) of coarse cell (iy, ix) from its fine lines'
    walks (``walk_line``: the sum of the distances of the lines that count, their number, how many changed
    side): a cut at the mean distance if a line changes side on the way (so regions apart on the finest level
    stay apart), else a plain link to a neighbour on the same side, else the linear zero crossing of the two
    coarse phi (``arm``); outside the window the border's arm unless a line changes side within half a cell."""
    p = phi_c[w, k, iy - win.coy, ix - win.cox]
    s = float(1.0)
    if counted > 0.0:
        s = total / counted
    jy, jx, inside = arm_neighbour(win, iy, ix, a)
    if inside == 0:
        if found > 0.0 and s < 0.5:
            return s
        return ARM_BORDER
    if found > 0.0:
        return s
    q = phi_c[w, k, jy - win.coy, jx - win.cox]
    if (q > 0.0) == (p > 0.0):
        return ARM_LINK
    return p / (p - q)


@wp.kernel
def coarse_arms(
    # In:
    block: int,
    bound: float,
    phi0: wp.array4d(dtype=float),
    bits: wp.array4d(dtype=wp.uint32),
    bits_from: int,
    phi_c: wp.array4d(dtype=float),
    # Out:
    arms_out: wp.array4d(dtype=wp.vec4),
):
    """The arms (-x, +x, -y, +y) of every cell of a coarse level of ``block`` x ``block`` finest cells
    (``coarse_arm_code`` of the ``block`` fine lines of each arm, ``walk_line``) from the finest phi ``phi0`` and
    the level's own ``phi_c`` (``coarsen_clearance``): the coarse rows keep the fine domains' extent and their
    separations, which the coarse phi alone cannot (with its mean thin gaps and obstacles vanish; pinning every
    cell the boundary crosses shrinks the coarse domains, and the coarse correction of their smooth modes falls
    short: ~0.3 residual reduction a V-cycle on the bench maps instead of ~0.15). Pinned cells (phi_c = 0) get
    plain links (not read). ``bound``: a bound on |phi0| (the lifting's clamp; inf for a phi without one):
    a cell whose mean is within 0.5 / block^2 of it is wholly on one side (``no_walk_depth``), and its arms
    towards a neighbour like it (or the border) need no walk. ``bits``: ``phi0``'s sign bits (``sign_bits``), in
    which the walks of blocks from ``bits_from`` finest cells a side find their first changes of side
    (``walk_line``; below it they load every sample, ``walk_samples``: the same arms). One thread a coarse cell;
    this form (CUDA's 2-cell level) always loads the samples, whatever ``bits_from`` says: the bits' code would
    raise its registers (``ARMS_SAMPLES_ONLY``). ``coarse_arms_rows`` / ``_split`` / ``_tiled``: the same with a
    thread a coarse row / an arm / a block a cell. Launch over the coarse grid."""
    w, k, iy, ix = wp.tid()
    deep = no_walk_depth(bound, block)
    out = wp.vec4(ARM_LINK, ARM_LINK, ARM_LINK, ARM_LINK)
    phi0_s = slice_view(phi0, w, k)  # the slice's views, indexed at [0, 0, ...] (see slice_view)
    bits_s = slice_view(bits, w, k)
    phic_s = slice_view(phi_c, w, k)
    win = whole_window(phi0, phi_c)
    arms = int(4)  # a loop, not four inlined walks (a constant range is unrolled: 150 registers a thread)
    for a in range(arms):
        out[a] = walked_arm(block, deep, phi0_s, bits_s, ARMS_SAMPLES_ONLY, phic_s, win, 0, 0, iy, ix, a)
    arms_out[w, k, iy, ix] = out


@wp.kernel
def coarse_arms_rows(
    # In:
    block: int,
    bound: float,
    phi0: wp.array4d(dtype=float),
    bits: wp.array4d(dtype=wp.uint32),
    bits_from: int,
    phi_c: wp.array4d(dtype=float),
    # Out:
    arms_out: wp.array4d(dtype=wp.vec4),
):
    """``coarse_arms`` with a thread per coarse row (the CPU, where a thread costs more than a small cell's walks).
    Launch over [w, k, coarse ny]."""
    w, k, iy = wp.tid()
    deep = no_walk_depth(bound, block)
    win = whole_window(phi0, phi_c)
    for ix in range(phi_c.shape[3]):
        out = wp.vec4(ARM_LINK, ARM_LINK, ARM_LINK, ARM_LINK)
        for a in range(4):
            out[a] = walked_arm(block, deep, phi0, bits, bits_from, phi_c, win, w, k, iy, ix, a)
        arms_out[w, k, iy, ix] = out


@wp.func
def walked_arm(block: int, deep: float, phi0: wp.array4d(dtype=float), bits: wp.array4d(dtype=wp.uint32),
               bits_from: int, phi_c: wp.array4d(dtype=float), win: ArmWindow, w: int, k: int, iy: int, ix: int,
               a: int):
    """Arm ``a`` of coarse cell (iy, ix) (``coarse_arms``): its ``block`` fine lines walked, unless it needs no
    walk; a pinned cell's arms are plain links."""
    p = phi_c[w, k, iy - win.coy, ix - win.cox]
    if p == 0.0:
        return ARM_LINK
    total = float(block)  # no walk: every line counts, none changes side
    counted = float(block)
    found = float(0.0)
    if arm_needs_walk(phi_c, win, w, k, iy, ix, a, deep) == 1:
        axis, step, start, across = arm_walk_frame(iy, ix, block, a)
        total = float(0.0)
        counted = float(0.0)
        for j in range(block):
            d, c, h = walk_line(phi0, bits, bits_from, win, w, k, axis, step, start, across + j, block, p > 0.0)
            total += d
            counted += float(c)
            found += float(h)
    return coarse_arm_code(phi_c, win, w, k, iy, ix, a, total, counted, found)


@wp.kernel
def coarse_arms_split(
    # In:
    block: int,
    bound: float,
    phi0: wp.array4d(dtype=float),
    bits: wp.array4d(dtype=wp.uint32),
    bits_from: int,
    phi_c: wp.array4d(dtype=float),
    # Out:
    arms_out: wp.array4d(dtype=float),
):
    """``coarse_arms`` with a thread per arm (CUDA, middle blocks: four times the threads, each walking a quarter of
    a cell's lines): ``arms_out`` is the level's arms seen as floats, [w, k, iy, 4 ix + a] (the same memory as
    the vec4 array). Launch over [w, k, iy, 4 x coarse nx]."""
    w, k, iy, t = wp.tid()
    ix = t // 4
    a = t - 4 * ix
    deep = no_walk_depth(bound, block)
    arms_out[w, k, iy, t] = walked_arm(block, deep, slice_view(phi0, w, k), slice_view(bits, w, k), bits_from,
                                       slice_view(phi_c, w, k), whole_window(phi0, phi_c), 0, 0, iy, ix, a)


coarse_arms_capped = wp.kernel(coarse_arms.func, cuda_max_registers=CAPPED_REGISTERS, module="unique",
                               enable_backward=False)
"""``coarse_arms`` built under ``CAPPED_REGISTERS`` (the same code, the same bits): for launches of many threads,
where more threads an SM hide the walks' loads better than the uncapped form's registers do; the small launches
keep the uncapped form (``poisson._ARMS_CAPPED_FROM``)."""
coarse_arms_split_capped = wp.kernel(coarse_arms_split.func, cuda_max_registers=CAPPED_REGISTERS, module="unique",
                                     enable_backward=False)
"""``coarse_arms_split`` under ``CAPPED_REGISTERS`` (see ``coarse_arms_capped``)."""


@wp.kernel(module="unique", enable_backward=False, cuda_max_registers=ARMS_TILED_REGISTERS)
def coarse_arms_tiled(
    # In:
    block: int,
    bound: float,
    phi0: wp.array4d(dtype=float),
    bits: wp.array4d(dtype=wp.uint32),
    bits_from: int,
    phi_c: wp.array4d(dtype=float),
    # Out:
    arms_out: wp.array4d(dtype=wp.vec4),
):
    """``coarse_arms`` with one thread block a coarse cell: its threads share the 4 x ``block`` fine lines, and
    three block reductions of vec4 (fixed order; one component an arm) add them up, so the few cells of the
    coarsest levels (``block`` up to 128 at 512 x 512) do not each walk 4 block^2 samples on one thread. A cell
    that walks no arm (pinned, or wholly on one side like its neighbours: ``arm_needs_walk``) is the same for every
    thread of its block, which then leaves before the reductions: its arms are those of lines that all count and
    none changes side. Its own module: Warp builds a module for each block size a tiled kernel is launched with.
    Launch with ``wp.launch_tiled`` over [w, k, coarse cells]."""
    w0, k0, c, lane = wp.tid()
    cnx = phi_c.shape[3]
    w = 0  # the slice's views, indexed at [0, 0, ...] (see slice_view)
    k = 0
    phi0_s = slice_view(phi0, w0, k0)
    bits_s = slice_view(bits, w0, k0)
    phic_s = slice_view(phi_c, w0, k0)
    win = whole_window(phi0, phi_c)
    iy = c // cnx
    ix = c - iy * cnx
    p = phic_s[w, k, iy, ix]
    deep = no_walk_depth(bound, block)
    walks = wp.vec4i(0)
    if p != 0.0:
        for a in range(4):
            walks[a] = arm_needs_walk(phic_s, win, w, k, iy, ix, a, deep)
    out = wp.vec4(ARM_LINK, ARM_LINK, ARM_LINK, ARM_LINK)
    if walks[0] + walks[1] + walks[2] + walks[3] == 0:  # the block's cell: every thread takes this branch or none
        if lane == 0:
            if p != 0.0:
                for a in range(4):
                    out[a] = coarse_arm_code(phic_s, win, w, k, iy, ix, a, float(block), float(block), 0.0)
            arms_out[w0, k0, iy, ix] = out
        return
    total = wp.vec4(0.0)
    counted = wp.vec4(0.0)
    found = wp.vec4(0.0)
    for t in range(lane, 4 * block, wp.block_dim()):
        a = t // block
        d = float(1.0)
        n = int(1)
        h = int(0)
        if walks[a] == 1:
            axis, step, start, across = arm_walk_frame(iy, ix, block, a)
            d, n, h = walk_line(phi0_s, bits_s, bits_from, win, w, k, axis, step, start, across + t - a * block, block,
                                p > 0.0)
        total[a] = total[a] + d
        counted[a] = counted[a] + float(n)
        found[a] = found[a] + float(h)
    tt = wp.tile_sum(wp.tile(total, preserve_type=True))[0]
    cc = wp.tile_sum(wp.tile(counted, preserve_type=True))[0]
    ff = wp.tile_sum(wp.tile(found, preserve_type=True))[0]
    if lane == 0:
        for a in range(4):
            out[a] = coarse_arm_code(phic_s, win, w, k, iy, ix, a, tt[a], cc[a], ff[a])
        arms_out[w0, k0, iy, ix] = out


# Coarse tiles: the first coarse levels' phi and arms (and the finest phi's sign bits) from one tile of the finest
# phi in shared memory. Each block copies a SIGN_WORD_BITS x SIGN_WORD_BITS tile of the finest phi with a halo of
# one cell of its coarsest level (2^levels finest cells) into shared memory, builds the coarse phi of every level
# there (the region's cells inside the window) and walks its coarse cells' arms on the region: the walks' samples
# and the coarse phi that the per-level kernels (``coarsen_clearance``, ``coarse_arms``) read from global memory,
# one latency-bound chain a line, each come from shared memory here, and the finest phi is read once for all
# the levels instead of once a level. The same functions (``coarse_mean``, ``walked_arm`` on an ``ArmWindow`` of
# the region): the same values bit for bit.

_COARSE_TILES_KERNELS = {}
COARSE_TILE_ARMS = 4 * (SIGN_WORD_BITS // 2) ** 2
"""Arms of a coarse tile's cells on its 2-cell level (4 x 16 x 16), the most of any of its levels."""
COARSE_TILE_LINES = 2 * COARSE_TILE_ARMS
"""Fine lines of a coarse tile's arms on each of its levels: 4 arms x (32 / B)^2 cells x B lines."""


def coarse_tiles_cells(levels: int) -> int:
    """4-byte words of a ``coarse_tiles_kernel(levels)`` block's region (its shared memory): the finest tile and its
    halo, each level's coarse cells under them, a distance and flags a fine line of a level's arms, a flag an arm
    and the tile's three side flags."""
    side = SIGN_WORD_BITS + 2 * (1 << int(levels))
    return sum((side >> lev) ** 2 for lev in range(int(levels) + 1)) + 2 * COARSE_TILE_LINES + COARSE_TILE_ARMS + 4


@wp.func
def tile_arm(iy0: int, ix0: int, n: int, arm: int):
    """(coarse iy, ix, a) of arm ``arm`` (4 cell + a) of a tile's n x n coarse cells from (iy0, ix0)."""
    cell = arm // 4
    ty = cell // n
    return iy0 + ty, ix0 + cell - ty * n, arm - 4 * cell


@wp.func
def lines_arm(block: int, phi_c: wp.array4d(dtype=float), win: ArmWindow, iy: int, ix: int, a: int,
              dist: wp.array(dtype=float), code: wp.array(dtype=int), first: int):
    """``walked_arm`` of an arm that walks (on slice views, [0, 0, ...]) from its lines' walks made already: line j's
    distance at ``dist[first + j]`` and its ``walk_line`` flags at ``code[first + j]`` (counts + 2 x changed
    side), added in the walk's order (the same bits)."""
    total = float(0.0)
    counted = float(0.0)
    found = float(0.0)
    for j in range(block):
        c = code[first + j]
        total += dist[first + j]
        counted += float(c % 2)
        found += float(c // 2)
    return coarse_arm_code(phi_c, win, 0, 0, iy, ix, a, total, counted, found)


def coarse_tiles_kernel(levels: int, registers: int | None = None, regions: bool = False):
    """The kernel of the coarse phi and arms of levels 1..``levels`` (coarse cells of 2, .., 2^levels finest cells a
    side; ``levels`` 1 to 3) and, with ``write_bits`` 1, the finest phi's sign bits (``sign_bits``' words: a tile
    is a word of each of its rows and columns), from one SIGN_WORD_BITS-cell tile of the finest phi a block (see the
    comment above). On each level the block's threads take an arm each (those that walk no line are written
    there, ``arm_needs_walk``), then a fine line each of the arms that walk (``walk_line``, into shared memory),
    then add each such arm's lines in order (``lines_arm``). A region whose cells inside the window are all at
    +``bound`` or all at -``bound`` (deep free space or obstacle, the common tile) walks no arm on any level: its
    arms are plain links (the border's inside it), without the per-arm tests. ``phi_out`` / ``arms_out``: level
    l's coarse phi and arms (as ``coarsen_clearance`` and ``coarse_arms``: the same bits); the arrays of levels
    past ``levels`` are not read (any arrays). ``bound`` as in ``coarse_arms``. Launch with ``wp.launch_tiled``
    over [w, k, ceil(ny / 32) ceil(nx / 32)] (tiles row-major); ``scratch``: ``coarse_tiles_cells(levels)``
    floats, the region on the CPU (Warp runs a block as one thread there; CUDA uses shared memory and never reads
    it). ``registers``: its ``cuda_max_registers``. ``regions``: the block also adds its tile's cells' region
    statistics (``region_terms`` on the region in shared memory; its halo of at least two cells holds every
    neighbour they read) into ``parts_out[((w K + k) tiles + t) 6 + j]`` (``reduce_region_stats`` with ``tiles``
    blocks sums them), so the forcing needs no ``measure_regions_cells`` pass over phi; else ``resolution`` and
    ``parts_out`` are not read. Cached per argument."""
    LEVELS = int(levels)
    REGIONS = bool(regions)
    key = (LEVELS, registers, REGIONS)
    if key in _COARSE_TILES_KERNELS:
        return _COARSE_TILES_KERNELS[key]
    if not 1 <= LEVELS <= 3:
        raise ValueError(f"coarse_tiles_kernel: levels must be 1 to 3, got {levels}")
    TILE = SIGN_WORD_BITS
    HALO = 1 << LEVELS
    SIDE = TILE + 2 * HALO
    PHI = sum((SIDE >> lev) ** 2 for lev in range(LEVELS + 1))
    LINES = COARSE_TILE_LINES
    ARMS = COARSE_TILE_ARMS
    # which: 0 a level's phi (at ``offset``), 1 the lines' distances, 2 their flags, 3 the arms' flags, 4 side flags
    snippet = (f"#if defined(__CUDA_ARCH__)\n    __shared__ float region[{PHI}];\n"
               f"    __shared__ float dist[{LINES}];\n    __shared__ int code[{LINES}];\n"
               f"    __shared__ int need[{ARMS}];\n    __shared__ int sides[4];\n"
               f"    void* p = which == 0 ? (void*)(region + offset) : which == 1 ? (void*)dist : which == 2 ?"
               f" (void*)code : which == 3 ? (void*)need : (void*)sides;\n    return (uint64_t)p;\n#else\n"
               f"    const int at[5] = {{offset, {PHI}, {PHI + LINES}, {PHI + 2 * LINES}, {PHI + 2 * LINES + ARMS}}};\n"
               f"    return (uint64_t)(fallback.data + at[which]);\n#endif\n")

    @wp.func_native(snippet)
    def region_ptr(fallback: wp.array(dtype=float), which: int, offset: int) -> wp.uint64:
        """The block's region of the level whose phi is at ``offset`` (``which`` 0), its lines' distances (1) or
        flags (2), its arms' flags (3) or the tile's side flags (4; ints from 2): shared memory on CUDA,
        ``fallback`` on the CPU."""
        ...

    @wp.func
    def region_of(scratch: wp.array(dtype=float), lev: int):
        """Level ``lev``'s region as a (1, 1, side, side) array."""
        side = SIDE >> lev
        off = int(0)
        for j in range(lev):
            off += (SIDE >> j) * (SIDE >> j)
        return wp.array(ptr=region_ptr(scratch, 0, off), shape=(1, 1, side, side), dtype=float)

    @wp.func
    def ints_of(scratch: wp.array(dtype=float), which: int, n: int):
        return wp.array(ptr=region_ptr(scratch, which, 0), shape=(n,), dtype=int)

    @wp.func
    def coarse_level(lev: int, bound: float, uniform: int, scratch: wp.array(dtype=float),
                     bits_s: wp.array4d(dtype=wp.uint32), ny: int, nx: int, oy: int, ox: int, y0: int, x0: int,
                     lane: int, bd: int, phi_s: wp.array4d(dtype=float), arms_s: wp.array4d(dtype=float), flag: Any):
        """Level ``lev``: its region's coarse phi from the level below's region, then the tile's coarse cells' phi and
        arms (see ``coarse_tiles_kernel``) into the slice views ``phi_s`` and ``arms_s`` (the arms as floats,
        [.., iy, 4 ix + a])."""
        fine = region_of(scratch, lev - 1)
        here = region_of(scratch, lev)
        side = SIDE >> lev
        cny = ny >> lev
        cnx = nx >> lev
        coy = oy >> lev  # exact: oy and ox are multiples of 2^levels
        cox = ox >> lev
        for c in range(lane, side * side, bd):
            ry = c // side
            rx = c - ry * side
            if coy + ry >= 0 and cox + rx >= 0 and coy + ry < cny and cox + rx < cnx:  # its children lie in the window
                here[0, 0, ry, rx] = coarse_mean(fine[0, 0, 2 * ry, 2 * rx], fine[0, 0, 2 * ry, 2 * rx + 1],
                                                 fine[0, 0, 2 * ry + 1, 2 * rx], fine[0, 0, 2 * ry + 1, 2 * rx + 1])
        block_barrier(flag)
        win = ArmWindow()
        win.ny = ny
        win.nx = nx
        win.oy = oy
        win.ox = ox
        win.cny = cny
        win.cnx = cnx
        win.coy = coy
        win.cox = cox
        block = 1 << lev
        n = TILE >> lev  # the tile's coarse cells a side
        iy0 = y0 >> lev
        ix0 = x0 >> lev
        if uniform == 1:  # every arm a plain link, or the border's
            for arm in range(lane, 4 * n * n, bd):
                iy, ix, a = tile_arm(iy0, ix0, n, arm)
                if iy < cny and ix < cnx:
                    v = ARM_LINK
                    jy, jx, inside = arm_neighbour(win, iy, ix, a)
                    if inside == 0:
                        v = ARM_BORDER
                    arms_s[0, 0, iy, 4 * ix + a] = v
                    if a == 0:
                        phi_s[0, 0, iy, ix] = here[0, 0, iy - coy, ix - cox]
            return
        deep = no_walk_depth(bound, block)
        finest = region_of(scratch, 0)
        dist = wp.array(ptr=region_ptr(scratch, 1, 0), shape=(LINES,), dtype=float)
        code = ints_of(scratch, 2, LINES)
        need = ints_of(scratch, 3, ARMS)
        for arm in range(lane, 4 * n * n, bd):  # the arms that walk no line, and which do
            iy, ix, a = tile_arm(iy0, ix0, n, arm)
            walks = int(0)
            if iy < cny and ix < cnx:
                p = here[0, 0, iy - coy, ix - cox]
                if p == 0.0:
                    arms_s[0, 0, iy, 4 * ix + a] = ARM_LINK
                elif arm_needs_walk(here, win, 0, 0, iy, ix, a, deep) == 1:
                    walks = 1
                else:
                    arms_s[0, 0, iy, 4 * ix + a] = coarse_arm_code(here, win, 0, 0, iy, ix, a, float(block),
                                                                   float(block), 0.0)
                if a == 0:
                    phi_s[0, 0, iy, ix] = p
            need[arm] = walks
        block_barrier(flag)
        for t in range(lane, 4 * n * n * block, bd):  # line j of arm ``arm``: t = arm block + j
            arm = t // block
            if need[arm] == 1:
                iy, ix, a = tile_arm(iy0, ix0, n, arm)
                axis, step, start, across = arm_walk_frame(iy, ix, block, a)
                d, counts, changed = walk_line(finest, bits_s, ARMS_SAMPLES_ONLY, win, 0, 0, axis, step, start,
                                               across + t - arm * block, block, here[0, 0, iy - coy, ix - cox] > 0.0)
                dist[t] = d
                code[t] = counts + 2 * changed
        block_barrier(flag)
        for arm in range(lane, 4 * n * n, bd):
            if need[arm] == 1:
                iy, ix, a = tile_arm(iy0, ix0, n, arm)
                arms_s[0, 0, iy, 4 * ix + a] = lines_arm(block, here, win, iy, ix, a, dist, code, arm * block)

    @wp.func
    def arms_floats(arms: wp.array4d(dtype=wp.vec4), w: int, k: int):
        """Slice (w, k) of a level's arms as floats (1, 1, iy, 4 ix + a): the same memory."""
        return wp.array(ptr=arms[w, k].ptr, shape=(1, 1, arms.shape[2], 4 * arms.shape[3]), dtype=float)

    @wp.kernel(module="unique", enable_backward=False, cuda_max_registers=registers)
    def coarse_tiles(
        # In:
        bound: float,
        phi0: wp.array4d(dtype=float),
        write_bits: int,
        scratch: wp.array(dtype=float),
        resolution: float,
        # Out:
        parts_out: wp.array(dtype=float),
        bits_out: wp.array4d(dtype=wp.uint32),
        phi1_out: wp.array4d(dtype=float),
        arms1_out: wp.array4d(dtype=wp.vec4),
        phi2_out: wp.array4d(dtype=float),
        arms2_out: wp.array4d(dtype=wp.vec4),
        phi3_out: wp.array4d(dtype=float),
        arms3_out: wp.array4d(dtype=wp.vec4),
    ):
        w, k, t, lane = wp.tid()
        bd = wp.block_dim()
        ny = phi0.shape[2]
        nx = phi0.shape[3]
        ty, tx = tile_of(t, nx, TILE)
        y0 = ty * TILE
        x0 = tx * TILE
        oy = y0 - HALO  # the region's window cell at its [0, 0]
        ox = x0 - HALO
        phi0_s = slice_view(phi0, w, k)
        bits_s = slice_view(bits_out, w, k)
        finest = region_of(scratch, 0)
        sides = ints_of(scratch, 4, 4)  # 1 where some cell in the window is: not at +-bound, at +bound, at -bound
        flag = wp.tile_zeros(shape=1, dtype=int, storage="shared")
        for c in range(lane, 3, bd):
            sides[c] = 0
        block_barrier(flag)
        other = int(0)
        pos = int(0)
        neg = int(0)
        for c in range(lane, SIDE * SIDE, bd):  # slots outside the window are never read
            ry = c // SIDE
            gy = oy + ry
            gx = ox + c - ry * SIDE
            if gx >= 0 and gy >= 0 and gx < nx and gy < ny:
                v = phi0_s[0, 0, gy, gx]
                finest[0, 0, ry, c - ry * SIDE] = v
                if v == bound:
                    pos = 1
                elif v == -bound:
                    neg = 1
                else:
                    other = 1
        if other == 1:  # (every thread that writes writes 1)
            sides[0] = 1
        if pos == 1:
            sides[1] = 1
        if neg == 1:
            sides[2] = 1
        block_barrier(flag)
        uniform = int(0)
        if sides[0] == 0 and sides[1] + sides[2] == 1:
            uniform = 1
        if wp.static(REGIONS):  # the tile's cells' region statistics (measure_regions_cells' sums, by tile)
            part = wp.spatial_vector()
            for c in range(lane, TILE * TILE, bd):
                cy = c // TILE
                gy = y0 + cy
                gx = x0 + c - cy * TILE
                if gy < ny and gx < nx:
                    part += region_part(finest, ny, nx, oy, ox, gy, gx)
            sums = region_sums(resolution, part)
            if lane == 0:
                tiles = ((ny + TILE - 1) // TILE) * ((nx + TILE - 1) // TILE)
                base = ((w * phi0.shape[1] + k) * tiles + t) * 6
                for j in range(6):
                    parts_out[base + j] = sums[j]
        if write_bits == 1:  # word tx of the tile's rows, word ty of its columns (sign_bits)
            for c in range(lane, 2 * TILE, bd):
                word = wp.uint32(0)
                if c < TILE:
                    if y0 + c < ny:
                        for j in range(wp.min(TILE, nx - x0)):
                            if finest[0, 0, HALO + c, HALO + j] > 0.0:
                                word = word | (wp.uint32(1) << wp.uint32(j))
                        bits_s[0, 0, tx, y0 + c] = word
                elif x0 + c - TILE < nx:
                    for j in range(wp.min(TILE, ny - y0)):
                        if finest[0, 0, HALO + j, HALO + c - TILE] > 0.0:
                            word = word | (wp.uint32(1) << wp.uint32(j))
                    bits_s[0, 0, ty, ny + x0 + c - TILE] = word
        coarse_level(1, bound, uniform, scratch, bits_s, ny, nx, oy, ox, y0, x0, lane, bd,
                     slice_view(phi1_out, w, k), arms_floats(arms1_out, w, k), flag)
        if wp.static(LEVELS >= 2):
            block_barrier(flag)
            coarse_level(2, bound, uniform, scratch, bits_s, ny, nx, oy, ox, y0, x0, lane, bd,
                         slice_view(phi2_out, w, k), arms_floats(arms2_out, w, k), flag)
        if wp.static(LEVELS >= 3):
            block_barrier(flag)
            coarse_level(3, bound, uniform, scratch, bits_s, ny, nx, oy, ox, y0, x0, lane, bd,
                         slice_view(phi3_out, w, k), arms_floats(arms3_out, w, k), flag)

    _COARSE_TILES_KERNELS[key] = coarse_tiles
    return coarse_tiles


@wp.func
def grad_phi(phi: wp.array4d(dtype=float), w: int, k: int, ny: int, nx: int, oy: int, ox: int, iy: int, ix: int):
    """Central-difference gradient of phi (one-sided at the window edge), per cell (units cancel), at window cell
    (iy, ix) of a window of ny x nx cells whose cell (oy, ox) is ``phi[w, k, 0, 0]`` (the whole slice: 0, 0; a
    block's region of it in shared memory: its origin, ``coarse_tiles_kernel``)."""
    x0 = wp.max(ix - 1, 0)
    x1 = wp.min(ix + 1, nx - 1)
    y0 = wp.max(iy - 1, 0)
    y1 = wp.min(iy + 1, ny - 1)
    gx = (phi[w, k, iy - oy, x1 - ox] - phi[w, k, iy - oy, x0 - ox]) / float(x1 - x0)
    gy = (phi[w, k, y1 - oy, ix - ox] - phi[w, k, y0 - oy, ix - ox]) / float(y1 - y0)
    return wp.vec2(gx, gy)


@wp.func
def normal_share(phi: wp.array4d(dtype=float), w: int, k: int, ny: int, nx: int, oy: int, ox: int, iy: int, ix: int,
                 jy: int, jx: int, axis: int):
    """|n_axis| of the interface crossing between cells i and j, n = grad phi / |grad phi| (mean of both cells;
    the window as in ``grad_phi``)."""
    g = grad_phi(phi, w, k, ny, nx, oy, ox, iy, ix) + grad_phi(phi, w, k, ny, nx, oy, ox, jy, jx)
    n = wp.length(g)
    if n <= 0.0:
        return 1.0
    return wp.abs(g[axis]) / n


@wp.func
def region_terms(phi: wp.array4d(dtype=float), w: int, k: int, ny: int, nx: int, oy: int, ox: int, iy: int,
                 ix: int):
    """One cell's share of ``measure_regions``: (free 0/1, window-edge faces, interface length / res, crossings)
    over its +x and +y faces, at window cell (iy, ix) (the window as in ``grad_phi``: it reads the cell's
    neighbours within two cells, inside the window)."""
    free = phi[w, k, iy - oy, ix - ox] > 0.0
    f = float(0.0)
    if free:
        f = 1.0
    faces = float(0.0)
    if ix == 0:
        faces += 1.0
    if ix == nx - 1:
        faces += 1.0
    if iy == 0:
        faces += 1.0
    if iy == ny - 1:
        faces += 1.0
    per = float(0.0)
    cross = float(0.0)
    if ix + 1 < nx:
        if (phi[w, k, iy - oy, ix + 1 - ox] > 0.0) != free:
            per += normal_share(phi, w, k, ny, nx, oy, ox, iy, ix, iy, ix + 1, 0)
            cross += 1.0
    if iy + 1 < ny:
        if (phi[w, k, iy + 1 - oy, ix - ox] > 0.0) != free:
            per += normal_share(phi, w, k, ny, nx, oy, ox, iy, ix, iy + 1, ix, 1)
            cross += 1.0
    return f, faces, per, cross


@wp.func
def region_part(phi: wp.array4d(dtype=float), ny: int, nx: int, oy: int, ox: int, iy: int, ix: int):
    """One cell's ``region_terms`` (slice [0, 0] of ``phi``) as the six sums' parts: (free, obstacle, interface
    crossings' normal shares, free and obstacle window-edge faces, crossings)."""
    f, fc, p, cr = region_terms(phi, 0, 0, ny, nx, oy, ox, iy, ix)
    return wp.spatial_vector(f, 1.0 - f, p, f * fc, (1.0 - f) * fc, cr)


@wp.func
def region_sums(resolution: float, part: wp.spatial_vector):
    """A block's six region sums (``measure_regions_cells``, ``coarse_tiles_kernel``): its threads' ``region_part``
    sums in m^2 and m, added by one block reduction (a vector's components add in the scalar reduction's order)."""
    r2 = resolution * resolution
    scale = wp.spatial_vector(r2, r2, resolution, resolution, resolution, 1.0)
    return wp.tile_sum(wp.tile(wp.cw_mul(part, scale), preserve_type=True))[0]


@wp.kernel
def measure_regions(
    # In:
    resolution: float,
    phi: wp.array4d(dtype=float),
    # Out:
    stats_out: wp.array3d(dtype=float),
):
    """Per (world, slice) accumulate [A_free, A_obs, P_interface, border_free, border_obs, crossings]
    (areas m^2, lengths m; zero ``stats_out`` first). Interface crossings between neighbours along axis a
    contribute res |n_a|, which sums to the true length of a straight boundary. Launch over [w, k, iy] (the CPU
    form; ``measure_regions_cells`` is the CUDA one)."""
    w, k, iy = wp.tid()
    a_free = float(0.0)
    b_free = float(0.0)
    b_obs = float(0.0)
    per = float(0.0)
    cross = float(0.0)
    nx = phi.shape[3]
    for ix in range(nx):
        free, faces, p, c = region_terms(phi, w, k, phi.shape[2], nx, 0, 0, iy, ix)
        a_free += free
        b_free += free * faces
        b_obs += (1.0 - free) * faces
        per += p
        cross += c
    r2 = resolution * resolution
    wp.atomic_add(stats_out, w, k, 0, a_free * r2)
    wp.atomic_add(stats_out, w, k, 1, (float(nx) - a_free) * r2)
    wp.atomic_add(stats_out, w, k, 2, per * resolution)
    wp.atomic_add(stats_out, w, k, 3, b_free * resolution)
    wp.atomic_add(stats_out, w, k, 4, b_obs * resolution)
    wp.atomic_add(stats_out, w, k, 5, cross)


@wp.kernel(cuda_max_registers=CAPPED_REGISTERS)
def measure_regions_cells(
    # In:
    resolution: float,
    blocks: int,
    phi: wp.array4d(dtype=float),
    # Out:
    parts_out: wp.array(dtype=float),
):
    """``measure_regions`` with threads over cells (the CUDA form): thread ``lane`` of block ``blk`` adds the cells
    ``blk * block + lane`` + j x (blocks x block) of slice (w, k), so that a large grid needs few block reductions
    (``residual_norms_cells``); each block's six sums (block reductions, no atomics) go to the flat view of the
    [world, K, blocks, 6] partials, which ``reduce_region_stats`` sums in a fixed order, so the statistics (and the
    forcing, h) are the same bits every run. Launch with ``wp.launch_tiled`` over [w, k, blocks], blocks at most
    ceil(ny nx / block), block = the block size in effect."""
    w, k, blk, lane = wp.tid()
    ny = phi.shape[2]
    nx = phi.shape[3]
    part = wp.spatial_vector()
    phi_s = slice_view(phi, w, k)  # indexed at [0, 0, y, x]
    for i in range(blk * wp.block_dim() + lane, ny * nx, blocks * wp.block_dim()):
        iy = i // nx
        part += region_part(phi_s, ny, nx, 0, 0, iy, i - iy * nx)
    sums = region_sums(resolution, part)
    if lane == 0:
        base = ((w * phi.shape[1] + k) * blocks + blk) * 6
        for j in range(6):
            parts_out[base + j] = sums[j]


@wp.kernel
def reduce_region_stats(
    # In:
    num_theta: int,
    blocks: int,
    parts: wp.array(dtype=float),
    # Out:
    stats_out: wp.array(dtype=float),
):
    """The (world, K, 6) region statistics (flat view) as the sums of ``measure_regions_cells``' per-block partials
    (flat [world, K, blocks, 6]): each thread of a block adds a fixed stride of them, then a block reduction, so
    the order is the same every run. Launch with ``wp.launch_tiled`` over [w, k]."""
    w, k, lane = wp.tid()
    wk = w * num_theta + k
    s = wp.spatial_vector()
    for b in range(lane, blocks, wp.block_dim()):
        for j in range(6):
            s[j] = s[j] + parts[(wk * blocks + b) * 6 + j]
    sums = wp.tile_sum(wp.tile(s, preserve_type=True))[0]  # one block reduction of the six sums
    if lane == 0:
        for j in range(6):
            stats_out[wk * 6 + j] = sums[j]


@wp.kernel
def compute_forcing(
    # In:
    flux: int,
    dh0: float,
    forcing_value: float,
    border_dirichlet: int,
    stats: wp.array3d(dtype=float),
    # Out:
    forcing_out: wp.array3d(dtype=wp.float64),
    dirichlet_out: wp.array2d(dtype=int),
):
    """Per (world, slice): Dirichlet flag of the window border (Neumann slices without any interface fall back
    to Dirichlet, else the problem is singular) and the forcing [f_free, f_obs] (1/m). Launch over [w, k]."""
    w, k = wp.tid()
    d = border_dirichlet
    if stats[w, k, 5] == 0.0:
        d = 1
    dirichlet_out[w, k] = d
    f_free = forcing_value
    f_obs = -forcing_value
    if flux == 1:
        p_free = stats[w, k, 2]
        p_obs = stats[w, k, 2]
        if d == 1:
            p_free += stats[w, k, 3]
            p_obs += stats[w, k, 4]
        f_free = 0.0
        f_obs = 0.0
        if stats[w, k, 0] > 0.0:
            f_free = -dh0 * p_free / stats[w, k, 0]
        if stats[w, k, 1] > 0.0:
            f_obs = dh0 * p_obs / stats[w, k, 1]
    forcing_out[w, k, 0] = wp.float64(f_free)
    forcing_out[w, k, 1] = wp.float64(f_obs)


@wp.func
def fine_pinned(p: float, ql: float, qr: float, qd: float, qu: float, il: int, ir: int, id: int, iu: int,
                dirichlet: int, s_min: wp.float64):
    """1 where the finest level's row of a cell (``cut_cell_row``: clearance p, its neighbours' q, inside-window
    flags i) is pinned, h = 0: an arm shorter than ``s_min``, or phi = 0; from phi alone (no values, no weights)."""
    zero = wp.float64(0.0)
    sl, al, vl = arm(p, il, ql, zero, dirichlet)
    sr, ar, vr = arm(p, ir, qr, zero, dirichlet)
    sd, ad, vd = arm(p, id, qd, zero, dirichlet)
    su, au, vu = arm(p, iu, qu, zero, dirichlet)
    return arms_pinned(p, sl, sr, sd, su, s_min)


@wp.func
def pack_fine_row(p: float, ql: float, qr: float, qd: float, qu: float, il: int, ir: int, id: int, iu: int,
                  dirichlet: int, s_min: wp.float64, rows_out: wp.array3d(dtype=wp.vec4d),
                  diag_out: wp.array3d(dtype=wp.float64), w: int, k: int, c: int):
    """The finest level's packed row of a cell from phi (clearance p, its neighbours' q, inside-window flags i)
    into slot ``c`` (``pack_cell``; ``assemble_rhs`` with ``pack``); returns ``fine_pinned`` (the same arms'
    lengths)."""
    one = wp.float64(1.0)
    sl, al, vl = arm(p, il, ql, one, dirichlet)
    sr, ar, vr = arm(p, ir, qr, one, dirichlet)
    sd, ad, vd = arm(p, id, qd, one, dirichlet)
    su, au, vu = arm(p, iu, qu, one, dirichlet)
    weights, W = row_weights(p, sl, al, vl, sr, ar, vr, sd, ad, vd, su, au, vu, s_min)
    rows_out[w, k, c] = weights
    diag_out[w, k, c] = W
    return arms_pinned(p, sl, sr, sd, su, s_min)


@wp.kernel(cuda_max_registers=CAPPED_REGISTERS)
def assemble_rhs(
    # In:
    lanes: int,
    resolution: float,
    s_min: wp.float64,
    phi: wp.array4d(dtype=float),
    forcing: wp.array3d(dtype=wp.float64),
    dirichlet: wp.array2d(dtype=int),
    regular: wp.array4d(dtype=wp.uint8),
    pack: int,
    # Out:
    rhs_out: wp.array4d(dtype=wp.float64),
    rows_out: wp.array3d(dtype=wp.vec4d),
    diag_out: wp.array3d(dtype=wp.float64),
):
    """b_i = res^2 f(sign phi_i), 0 on pinned cells (``fine_pinned``). ``regular``: the level's plain-cell mask
    (``mark_regular``; all 0 where it is not kept): a plain cell is never pinned, so only the others read their
    neighbours, all four at once. ``pack`` = 1: those cells' packed rows too (``pack_fine_row``, what
    ``pack_block_level`` with ``masked`` = 1 writes for the finest level; the mask must be kept), from the same
    loads. Launch over [w, k, iy, lanes]: lane i does cells ix = i, i + lanes, ... (``lanes``: nx on CUDA, a
    thread a cell; 1 on the CPU, a thread a row: Warp's cost per CPU thread exceeds a cell's)."""
    w, k, iy, lane = wp.tid()
    ny = phi.shape[2]
    nx = phi.shape[3]
    f_free = forcing[w, k, 0]
    f_occupied = forcing[w, k, 1]
    d = dirichlet[w, k]
    scale = wp.float64(resolution) * wp.float64(resolution)
    phi_s = slice_view(phi, w, k)  # the slice's views, indexed at [0, 0, ...] (see slice_view)
    reg_s = slice_view(regular, w, k)
    rhs_s = slice_view(rhs_out, w, k)
    for ix in range(lane, nx, lanes):
        p = phi_s[0, 0, iy, ix]
        plain = reg_s[0, 0, iy, ix]
        pinned = int(0)
        if plain != wp.uint8(1):
            jl, jr, jd, ju = clamped_neighbours(iy, ix, ny, nx)
            ql = phi_s[0, 0, iy, jl]
            qr = phi_s[0, 0, iy, jr]
            qd = phi_s[0, 0, jd, ix]
            qu = phi_s[0, 0, ju, ix]
            il = int(ix > 0)
            ir = int(ix < nx - 1)
            id = int(iy > 0)
            iu = int(iy < ny - 1)
            if pack == 1:
                pinned = pack_fine_row(p, ql, qr, qd, qu, il, ir, id, iu, d, s_min, rows_view(rows_out, w, k),
                                       rows_view(diag_out, w, k), 0, 0, iy * nx + ix)
            else:
                pinned = fine_pinned(p, ql, qr, qd, qu, il, ir, id, iu, d, s_min)
        f = f_occupied
        if p > 0.0:
            f = f_free
        if pinned == 1:
            f = wp.float64(0.0)
        rhs_s[0, 0, iy, ix] = scale * f


@wp.func
def convergence_check(
    # In:
    tolerance: wp.float64,
    mg_sweeps: int,
    sor_sweeps: int,
    max_sweeps: int,
    max_cycles: int,
    slow_ratio: wp.float64,
    slow_limit: int,
    max_skip: int,
    min_rate: wp.float64,
    r2: wp.array(dtype=wp.float64),
    b2: wp.array(dtype=wp.float64),
    # Out:
    state_out: wp.array(dtype=int),
    rel_out: wp.array(dtype=wp.float64),
    active_out: wp.array(dtype=int),
    mode_out: wp.array(dtype=int),
    skip_out: wp.array(dtype=int),
):
    """After one chunk (a V-cycle or ``check_every`` SOR sweeps): per-world relative residual and active flag
    (``r2`` and ``b2`` are read and zeroed), then the loop state [continue, mode (1 multigrid, 0 SOR), sweeps,
    cycles, fallback, slow cycles, cycles at the last check, checks in the loop]; ``mode_out[0]`` = 1 while the
    multigrid loop goes on (continue and multigrid: the condition of the solver's first loop; the SOR loop after it
    runs while ``state_out[0]``).
    Multigrid falls back to SOR after ``slow_limit`` cycles in a row that shrink the worst residual by less than
    ``slow_ratio`` (or grow it).

    Skipped checks (multigrid, ``max_skip`` > 0): at every check of the loop, the first included (its previous
    residual is the initial one, ``start_solve``'s), each active world's residual reduction per V-cycle since the
    previous check, q (else no skipping: below ``min_rate`` or not shrinking), says how many more V-cycles
    n = ceil(log(rel / tolerance) / log q) it needs at that rate; the next min over worlds of n - 1 V-cycles (at most
    ``max_skip`` and twice the interval just measured, once at the first check, so that a solve that stalls after a
    fast start reaches its SOR fallback within three V-cycles; never one at the cycle or sweep cap) skip their
    residual norms (which return at once while ``skip_out[0]`` > 0) and this check, which
    only counts them. A V-cycle's reduction shrinks as a solve goes on
    (the error's smoothest part remains), so the estimate errs towards checking early; the loop still stops only
    at a check, on the residual of the iterate it returns.
    Does nothing once the loop has ended (``state_out[0]`` = 0: a chunk of several cycles, see
    ``poisson._CYCLES_PER_CHECK``). One thread (``check_convergence``, ``reduce_check_convergence``)."""
    if state_out[0] == 0:
        return
    nw = r2.shape[0]
    mode = state_out[1]
    if mode == 1:
        state_out[2] = state_out[2] + mg_sweeps
        state_out[3] = state_out[3] + 1
    else:
        state_out[2] = state_out[2] + sor_sweeps
    if skip_out[0] > 0:  # a V-cycle without norms: counted above, nothing else (but a switch to SOR: see below)
        skip_out[0] = skip_out[0] - 1
        mode_out[0] = state_out[0] * state_out[1]  # (the grid V-cycle's barrier timeout may have set SOR)
        return
    cycles = int(1)  # V-cycles since the previous check
    if mode == 1:
        cycles = wp.max(state_out[3] - state_out[6], 1)
    worst = wp.float64(0.0)
    prev_worst = wp.float64(0.0)
    need = max_cycles  # V-cycles the soonest world still needs at its rate (1: no skipping)
    for w in range(nw):
        rel = wp.sqrt(r2[w])
        if b2[w] > wp.float64(0.0):
            rel = wp.sqrt(r2[w] / b2[w])
        r2[w] = wp.float64(0.0)  # the next norms launch accumulates into zeros (no memset per cycle)
        b2[w] = wp.float64(0.0)
        if active_out[w] == 1:
            prev = rel_out[w]
            prev_worst = wp.max(prev_worst, prev)
            rel_out[w] = rel
            if rel <= tolerance:
                active_out[w] = 0
            else:
                worst = wp.max(worst, rel)
                n_w = int(1)
                if wp.isfinite(rel) and rel < prev:
                    rate = wp.pow(prev / rel, wp.float64(1.0) / wp.float64(cycles))
                    if rate >= min_rate:
                        n_w = int(wp.ceil(wp.log(rel / tolerance) / wp.log(rate)))
                need = wp.min(need, n_w)
    if mode == 1 and worst > wp.float64(0.0):
        if worst > wp.pow(slow_ratio, wp.float64(cycles)) * prev_worst or not wp.isfinite(worst):
            state_out[5] = state_out[5] + cycles
        else:
            state_out[5] = 0
        if state_out[5] >= slow_limit:
            state_out[1] = 0
            state_out[4] = 1
    go = int(0)
    for w in range(nw):
        if active_out[w] == 1:
            go = int(1)
    if state_out[2] >= max_sweeps:
        go = int(0)
    if state_out[1] == 1 and state_out[3] >= max_cycles:
        go = int(0)
    if go == 0:  # the loop ends: no world is relaxed further (a chunk's later cycles, see _CYCLES_PER_CHECK)
        for w in range(nw):
            active_out[w] = 0
    elif state_out[1] == 1 and max_skip > 0:
        cap = 2 * cycles  # twice the interval measured; once at the loop's first check (a stall found as soon)
        if state_out[7] == 0:
            cap = cycles
        s = wp.min(need - 1, wp.min(max_skip, cap))
        s = wp.min(s, max_cycles - state_out[3] - 1)
        s = wp.min(s, (max_sweeps - state_out[2] - 1) // wp.max(mg_sweeps, 1))
        skip_out[0] = wp.max(s, 0)
    state_out[6] = state_out[3]
    state_out[7] = state_out[7] + 1
    state_out[0] = go
    mode_out[0] = go * state_out[1]  # the multigrid loop's condition (the SOR loop's is state_out[0])


@wp.kernel
def check_convergence(

    # In:
    tolerance: wp.float64,
    mg_sweeps: int,
    sor_sweeps: int,
    max_sweeps: int,
    max_cycles: int,
    slow_ratio: wp.float64,
    slow_limit: int,
    max_skip: int,
    min_rate: wp.float64,
    r2: wp.array(dtype=wp.float64),
    b2: wp.array(dtype=wp.float64),
    # Out:
    state_out: wp.array(dtype=int),
    rel_out: wp.array(dtype=wp.float64),
    active_out: wp.array(dtype=int),
    mode_out: wp.array(dtype=int),
    skip_out: wp.array(dtype=int),
):
    """``convergence_check`` after one chunk (its norms already in ``r2`` / ``b2``). Launch with dim 1."""
    convergence_check(tolerance, mg_sweeps, sor_sweeps, max_sweeps, max_cycles, slow_ratio, slow_limit, max_skip, min_rate, r2, b2, state_out, rel_out, active_out, mode_out, skip_out)


@wp.kernel
def reduce_check_convergence(
    parts: wp.array3d(dtype=wp.float64),

    # In:
    tolerance: wp.float64,
    mg_sweeps: int,
    sor_sweeps: int,
    max_sweeps: int,
    max_cycles: int,
    slow_ratio: wp.float64,
    slow_limit: int,
    max_skip: int,
    min_rate: wp.float64,
    r2: wp.array(dtype=wp.float64),
    b2: wp.array(dtype=wp.float64),
    # Out:
    state_out: wp.array(dtype=int),
    rel_out: wp.array(dtype=wp.float64),
    active_out: wp.array(dtype=int),
    mode_out: wp.array(dtype=int),
    skip_out: wp.array(dtype=int),
):
    """``reduce_norms`` of ``residual_norms_cells``' partials into ``r2`` / ``b2`` (skipped while ``skip_out[0]`` >
    0), then ``convergence_check`` by thread 0: one launch instead of two a check (CUDA). Launch with
    ``wp.launch_tiled`` over [1]."""
    _one, lane = wp.tid()
    if skip_out[0] == 0:  # the same for every thread of the block
        for w in range(parts.shape[0]):
            add_norm_parts(parts, w, lane, r2, b2)
    flag = wp.tile_zeros(shape=1, dtype=int, storage="shared")
    block_barrier(flag)  # the sums are in r2 / b2 for thread 0
    if lane == 0:
        convergence_check(tolerance, mg_sweeps, sor_sweeps, max_sweeps, max_cycles, slow_ratio, slow_limit, max_skip,
                          min_rate, r2, b2, state_out, rel_out, active_out, mode_out, skip_out)


@wp.kernel
def start_solve(
    # In:
    use_multigrid: int,
    sweeps0: int,
    cycles0: int,
    r2: wp.array(dtype=wp.float64),
    b2: wp.array(dtype=wp.float64),
    tolerance: wp.float64,
    # Out:
    state_out: wp.array(dtype=int),
    rel_out: wp.array(dtype=wp.float64),
    active_out: wp.array(dtype=int),
    mode_out: wp.array(dtype=int),
    skip_out: wp.array(dtype=int),
):
    """Initialise the loop state from the residual of the initial guess (``r2``, ``b2`` read and zeroed; a warm
    start may already be converged;
    ``sweeps0``/``cycles0`` count the work of a full-multigrid start). Launch with dim 1."""
    nw = r2.shape[0]
    go = int(0)
    for w in range(nw):
        rel = wp.sqrt(r2[w])
        if b2[w] > wp.float64(0.0):
            rel = wp.sqrt(r2[w] / b2[w])
        r2[w] = wp.float64(0.0)
        b2[w] = wp.float64(0.0)
        rel_out[w] = rel
        active_out[w] = 0
        if rel > tolerance:
            active_out[w] = 1
            go = int(1)
    state_out[0] = go
    state_out[1] = use_multigrid
    state_out[2] = sweeps0
    state_out[3] = cycles0
    state_out[4] = 0
    state_out[5] = 0
    state_out[6] = cycles0
    state_out[7] = 0
    mode_out[0] = go * use_multigrid
    skip_out[0] = 0


@wp.kernel
def shift_initial_guess(
    # In:
    lanes: int,
    u_prev: wp.array4d(dtype=wp.float64),
    phi: wp.array4d(dtype=float),
    forcing: wp.array3d(dtype=wp.float64),
    forcing_prev: wp.array3d(dtype=wp.float64),
    frame: wp.array2d(dtype=wp.float64),
    # Out:
    u_out: wp.array4d(dtype=wp.float64),
):
    """Initial guess: the previous solution on the same world cells (window shift in whole cells), scaled by
    f_new / f_old of the cell's region (h is linear in f, and the flux forcing changes a little every frame),
    0 for cells that entered the window or without a warm start. Launch over [w, k, iy, lanes]: lane i does cells ix = i, i + lanes, ... (``lanes``: nx on CUDA, a
    thread a cell; 1 on the CPU, a thread a row: Warp's cost per CPU thread exceeds a cell's)."""
    w, k, iy, lane = wp.tid()
    # Every value is loaded before the first branch (the shifted cell at clamped indices).
    warm = frame[w, FRAME_WARM] == wp.float64(1.0)
    sx_off = int(frame[w, FRAME_SHIFT_X])
    sy = iy + int(frame[w, FRAME_SHIFT_Y])
    ny_prev = u_prev.shape[2]
    nx_prev = u_prev.shape[3]
    cy = wp.clamp(sy, 0, ny_prev - 1)
    f_new0 = forcing[w, k, 0]
    f_new1 = forcing[w, k, 1]
    f_old0 = forcing_prev[w, k, 0]
    f_old1 = forcing_prev[w, k, 1]
    for ix in range(lane, u_out.shape[3], lanes):
        sx = ix + sx_off
        prev = u_prev[w, k, cy, wp.clamp(sx, 0, nx_prev - 1)]
        p = phi[w, k, iy, ix]
        v = wp.float64(0.0)
        if warm and sx >= 0 and sy >= 0 and sx < nx_prev and sy < ny_prev:
            v = prev
            old = f_old1
            new = f_new1
            if p > 0.0:
                old = f_old0
                new = f_new0
            if old != wp.float64(0.0):
                v = v * new / old
        u_out[w, k, iy, ix] = v


@wp.kernel
def time_derivative(
    # In:
    lanes: int,
    u: wp.array4d(dtype=wp.float64),
    u_prev: wp.array4d(dtype=wp.float64),
    dhdt_prev: wp.array4d(dtype=wp.float64),
    frame: wp.array2d(dtype=wp.float64),
    # Out:
    dhdt_out: wp.array4d(dtype=wp.float64),
):
    """dh/dt = (h0 - h_-1) / (t0 - t_-1) on the same world cells (eq. extrapolation), low-passed as
    d = d_prev + alpha (raw - d_prev) (alpha = 1: off). First frame and cells new to the window: 0.
    Launch over [w, k, iy, lanes]: lane i does cells ix = i, i + lanes, ... (``lanes``: nx on CUDA, a
    thread a cell; 1 on the CPU, a thread a row: Warp's cost per CPU thread exceeds a cell's)."""
    w, k, iy, lane = wp.tid()
    # Every value is loaded before the first branch (the shifted cell at clamped indices).
    has_prev = frame[w, FRAME_HAS_PREV] == wp.float64(1.0)
    sx_off = int(frame[w, FRAME_SHIFT_X])
    sy = iy + int(frame[w, FRAME_SHIFT_Y])
    dt = frame[w, FRAME_DT]
    alpha = frame[w, FRAME_ALPHA]
    ny_prev = u_prev.shape[2]
    nx_prev = u_prev.shape[3]
    cy = wp.clamp(sy, 0, ny_prev - 1)
    for ix in range(lane, dhdt_out.shape[3], lanes):
        sx = ix + sx_off
        cx = wp.clamp(sx, 0, nx_prev - 1)
        now = u[w, k, iy, ix]
        prev = u_prev[w, k, cy, cx]
        old = dhdt_prev[w, k, cy, cx]
        d = wp.float64(0.0)
        if has_prev and sx >= 0 and sy >= 0 and sx < nx_prev and sy < ny_prev:
            d = old + alpha * ((now - prev) / dt - old)
        dhdt_out[w, k, iy, ix] = d


@wp.func_native(SLICE_ROWS + """
    const int nx = u_out.shape[3];
    double* U = (double*)row_of(u_out, iy);
    if (!warm) {
        for (int ix = 0; ix < nx; ++ix) U[ix] = 0.0;
        return;
    }
    const int sy = iy + sy_off;
    const bool row_in = sy >= 0 && sy < u_prev.shape[2];
    const double* P = row_in ? (const double*)row_of(u_prev, sy) : nullptr;
    const float* Q = (const float*)row_of(phi, iy);
    for (int ix = 0; ix < nx; ++ix) {
        double v = 0.0;
        const int sx = ix + sx_off;
        if (row_in && sx >= 0 && sx < u_prev.shape[3]) {
            v = P[sx];
            const int region = Q[ix] > 0.0f ? 0 : 1;
            const double old = region == 0 ? f_old0 : f_old1;
            if (old != 0.0) v = v * (region == 0 ? f_new0 : f_new1) / old;
        }
        U[ix] = v;
    }
""")
def shift_row(u_prev: wp.array4d(dtype=wp.float64), phi: wp.array4d(dtype=float), warm: int, sx_off: int,
              sy_off: int, f_new0: wp.float64, f_new1: wp.float64, f_old0: wp.float64, f_old1: wp.float64,
              u_out: wp.array4d(dtype=wp.float64), w: int, k: int, iy: int):
    """``shift_initial_guess`` of the cells of row ``iy``."""
    ...


@wp.kernel
def shift_initial_guess_rows(
    # In:
    u_prev: wp.array4d(dtype=wp.float64),
    phi: wp.array4d(dtype=float),
    forcing: wp.array3d(dtype=wp.float64),
    forcing_prev: wp.array3d(dtype=wp.float64),
    frame: wp.array2d(dtype=wp.float64),
    # Out:
    u_out: wp.array4d(dtype=wp.float64),
):
    """``shift_initial_guess`` a row a thread, in C++ (the CPU). Launch over [w, k, iy]."""
    w, k, iy = wp.tid()
    warm = int(frame[w, FRAME_WARM] == wp.float64(1.0))
    shift_row(u_prev, phi, warm, int(frame[w, FRAME_SHIFT_X]), int(frame[w, FRAME_SHIFT_Y]), forcing[w, k, 0],
              forcing[w, k, 1], forcing_prev[w, k, 0], forcing_prev[w, k, 1], u_out, w, k, iy)


@wp.func_native(SLICE_ROWS + """
    const int nx = dhdt_out.shape[3];
    double* D = (double*)row_of(dhdt_out, iy);
    const int sy = iy + sy_off;
    if (!has_prev || sy < 0 || sy >= u_prev.shape[2]) {
        for (int ix = 0; ix < nx; ++ix) D[ix] = 0.0;
        return;
    }
    const double* U = (const double*)row_of(u, iy);
    const double* P = (const double*)row_of(u_prev, sy);
    const double* O = (const double*)row_of(dhdt_prev, sy);
    for (int ix = 0; ix < nx; ++ix) {
        double d = 0.0;
        const int sx = ix + sx_off;
        if (sx >= 0 && sx < u_prev.shape[3]) {
            const double raw = (U[ix] - P[sx]) / dt;
            const double old = O[sx];
            d = old + alpha * (raw - old);
        }
        D[ix] = d;
    }
""")
def dhdt_row(u: wp.array4d(dtype=wp.float64), u_prev: wp.array4d(dtype=wp.float64),
             dhdt_prev: wp.array4d(dtype=wp.float64), has_prev: int, sx_off: int, sy_off: int, dt: wp.float64,
             alpha: wp.float64, dhdt_out: wp.array4d(dtype=wp.float64), w: int, k: int, iy: int):
    """``time_derivative`` of the cells of row ``iy``."""
    ...


@wp.kernel
def time_derivative_rows(
    # In:
    u: wp.array4d(dtype=wp.float64),
    u_prev: wp.array4d(dtype=wp.float64),
    dhdt_prev: wp.array4d(dtype=wp.float64),
    frame: wp.array2d(dtype=wp.float64),
    # Out:
    dhdt_out: wp.array4d(dtype=wp.float64),
):
    """``time_derivative`` a row a thread, in C++ (the CPU). Launch over [w, k, iy]."""
    w, k, iy = wp.tid()
    dhdt_row(u, u_prev, dhdt_prev, int(frame[w, FRAME_HAS_PREV] == wp.float64(1.0)), int(frame[w, FRAME_SHIFT_X]),
             int(frame[w, FRAME_SHIFT_Y]), frame[w, FRAME_DT], frame[w, FRAME_ALPHA], dhdt_out, w, k, iy)


# ---------------------------------------------------------------------------------------------------------------
# Block V-cycle: the coarse end of the hierarchy (or all of it) relaxed, restricted and prolonged inside one thread
# block per (world, slice), its levels in global scratch arrays that stay in the SM's cache (CUDA: one launch
# instead of ~10 per level; the CPU runs the same code).


@wp.func
def row_weights(p: float, sl: wp.float64, al: wp.float64, vl: wp.float64, sr: wp.float64, ar: wp.float64,
                vr: wp.float64, sd: wp.float64, ad: wp.float64, vd: wp.float64, su: wp.float64, au: wp.float64,
                vu: wp.float64, s_min: wp.float64):
    """``sw_row``'s row as data: (the weights of the four neighbours' values, -x, +x, -y, +y; W), from arms whose
    value ``v`` is 1 for a plain link and 0 for a cut or border arm (whose end value is 0). W = 0: pinned (as
    ``arms_row``, a row without active arms too). ``packed_sum_of`` then gives ``sw_row``'s S with the same
    operations in the same order."""
    zero = wp.float64(0.0)
    wl, wr, wd, wu = arm_weights(sl, al, sr, ar, sd, ad, su, au)
    W = wl + wr + wd + wu
    if arms_pinned(p, sl, sr, sd, su, s_min) == 1 or W == zero:
        return wp.vec4d(zero, zero, zero, zero), zero
    return wp.vec4d(wl * vl, wr * vr, wd * vd, wu * vu), W


@wp.func
def packed_row_values(R: wp.array(dtype=wp.vec4d), D: wp.array(dtype=wp.float64), U: wp.array(dtype=wp.float64),
                      B: wp.array(dtype=wp.float64), slot: int, nx: int):
    """(W, the row's weights, u, its four neighbours' u (-x, +x, -y, +y), b) of the packed row at ``slot`` of a
    level stored row-major (``nx`` cells a row) in the 1-D arrays, all loaded before any branch (the block
    V-cycle's passes wait on their loads): the neighbours at indices clamped to the storage. Where the row has no
    link that value may be another row's, another level's, or a cell of the colour being relaxed (another thread
    may be writing it): only ``packed_sum_of`` replacing it by 0 (not multiplying it by a 0 weight, which would let
    a NaN or inf through) keeps it out of the result."""
    last = U.shape[0] - 1
    return (D[slot], R[slot], U[slot], U[wp.max(slot - 1, 0)], U[wp.min(slot + 1, last)], U[wp.max(slot - nx, 0)],
            U[wp.min(slot + nx, last)], B[slot])


@wp.func
def packed_residual(R: wp.array(dtype=wp.vec4d), D: wp.array(dtype=wp.float64), U: wp.array(dtype=wp.float64),
                    B: wp.array(dtype=wp.float64), slot: int, nx: int):
    """``row_residual`` of the packed row at ``slot`` (``packed_row_values``, ``packed_sum_of``; W = 0: pinned)."""
    W, c, uc, ul, ur, ud, uu, b = packed_row_values(R, D, U, B, slot, nx)
    if W == wp.float64(0.0):
        return -uc
    return b - (packed_sum_of(c, ul, ur, ud, uu) - W * uc)


@wp.func
def tile_coarse_value(u: Any, offset: int, nx: int, ny: int, iy: int, ix: int, ghost: wp.float64):
    """``coarse_value`` on 1-D level storage (``tile_cut_cell``)."""
    sgn = wp.float64(1.0)
    if iy < 0:
        iy = 0
        sgn = sgn * ghost
    if iy >= ny:
        iy = ny - 1
        sgn = sgn * ghost
    if ix < 0:
        ix = 0
        sgn = sgn * ghost
    if ix >= nx:
        ix = nx - 1
        sgn = sgn * ghost
    return sgn * u[offset + iy * nx + ix]


@wp.func
def tile_prolonged(u: Any, offset: int, nx: int, ny: int, iy: int, ix: int, ghost: wp.float64):
    """``prolong_add``'s bilinear correction at fine cell (iy, ix) from the coarse level at ``offset``."""
    cy = iy // 2
    cx = ix // 2
    oy = cy - 1
    if iy % 2 == 1:
        oy = cy + 1
    ox = cx - 1
    if ix % 2 == 1:
        ox = cx + 1
    v = (wp.float64(9.0) * tile_coarse_value(u, offset, nx, ny, cy, cx, ghost)
         + wp.float64(3.0) * tile_coarse_value(u, offset, nx, ny, oy, cx, ghost)
         + wp.float64(3.0) * tile_coarse_value(u, offset, nx, ny, cy, ox, ghost)
         + tile_coarse_value(u, offset, nx, ny, oy, ox, ghost))
    return v / wp.float64(16.0)


@wp.func
def tile_of(t: int, nx: int, tile: int):
    """(row, column) of tile ``t`` of a slice's ``tile`` x ``tile`` tiles, row-major over ``nx`` cells a row."""
    ntx = (nx + tile - 1) // tile
    ty = t // ntx
    return ty, t - ty * ntx


@wp.func
def block_barrier(flag: Any):
    """Wait for every thread of the block (writing an element of a shared tile syncs the block, see
    ``tile_element_assign``); global memory written before it is visible to the whole block after it."""
    flag[0] = 0


@wp.func
def held_relax(W: wp.float64, c: wp.vec4d, b: wp.float64, U: wp.array(dtype=wp.float64), slot: int, nx: int,
               om: wp.float64):
    """SOR update of the packed row at ``slot`` in place from its W, weights ``c`` and ``b`` (``packed_relax``, and
    ``slice_smooth_held`` with them in registers): the u of ``packed_row_values`` (neighbours at clamped indices),
    then ``sor_value`` (W = 0: pinned, u = 0)."""
    last = U.shape[0] - 1
    old = U[slot]
    ul = U[wp.max(slot - 1, 0)]
    ur = U[wp.min(slot + 1, last)]
    ud = U[wp.max(slot - nx, 0)]
    uu = U[wp.min(slot + nx, last)]
    if W == wp.float64(0.0):
        U[slot] = W
    else:
        U[slot] = sor_value(old, packed_sum_of(c, ul, ur, ud, uu), b, W, om)


@wp.func
def packed_relax(R: wp.array(dtype=wp.vec4d), D: wp.array(dtype=wp.float64), U: wp.array(dtype=wp.float64),
                 B: wp.array(dtype=wp.float64), slot: int, nx: int, om: wp.float64):
    """SOR update of the packed row at ``slot`` in place (``relax_cell``'s arithmetic on the row's W, weights, b
    and the u of ``packed_row_values``, every load before the branch; W = 0: pinned, u = 0)."""
    held_relax(D[slot], R[slot], B[slot], U, slot, nx, om)


@wp.func
def slice_smooth(R: wp.array(dtype=wp.vec4d), D: wp.array(dtype=wp.float64), U: wp.array(dtype=wp.float64),
                 B: wp.array(dtype=wp.float64), loff: int, lnx: int, lny: int, sweeps: int, om: wp.float64,
                 lane: int, bd: int, flag: Any):
    """``sweeps`` red-black SOR sweeps of the level at ``loff`` (``sweep``'s arithmetic and colours) on its packed
    rows."""
    hx = (lnx + 1) // 2
    half = hx * lny
    for _s in range(2 * sweeps):
        color = _s % 2
        for h in range(lane, half, bd):
            iy = h // hx
            ix = 2 * (h - iy * hx) + (iy + color) % 2
            if ix < lnx:
                packed_relax(R, D, U, B, loff + iy * lnx + ix, lnx, om)
        block_barrier(flag)


@wp.func
def slice_smooth_held(R: wp.array(dtype=wp.vec4d), D: wp.array(dtype=wp.float64), U: wp.array(dtype=wp.float64),
                      B: wp.array(dtype=wp.float64), loff: int, lnx: int, lny: int, sweeps: int, om: wp.float64,
                      lane: int, bd: int, flag: Any):
    """``slice_smooth`` of a level whose cells of one colour fit the block (ceil(lnx / 2) lny <= ``bd``; the
    coarsest level's many sweeps, any block level's 2 + 2): each thread loads the W, weights and b of its cell of each colour once and
    keeps them in registers across the sweeps, so a pass reads only u. The same cells, colours and values."""
    hx = (lnx + 1) // 2
    half = hx * lny
    iy = lane // hx
    jx = lane - iy * hx
    ix0 = 2 * jx + iy % 2  # this thread's cell of colour 0, then of colour 1 (slice_smooth's h = lane)
    ix1 = 2 * jx + (iy + 1) % 2
    has0 = lane < half and ix0 < lnx
    has1 = lane < half and ix1 < lnx
    s0 = loff
    s1 = loff
    if has0:
        s0 = loff + iy * lnx + ix0
    if has1:
        s1 = loff + iy * lnx + ix1
    W0 = D[s0]
    c0 = R[s0]
    b0 = B[s0]
    W1 = D[s1]
    c1 = R[s1]
    b1 = B[s1]
    for _s in range(sweeps):
        if has0:
            held_relax(W0, c0, b0, U, s0, lnx, om)
        block_barrier(flag)
        if has1:
            held_relax(W1, c1, b1, U, s1, lnx, om)
        block_barrier(flag)


@wp.func
def packed_restrict_cell(R: wp.array(dtype=wp.vec4d), D: wp.array(dtype=wp.float64), U: wp.array(dtype=wp.float64),
                         B: wp.array(dtype=wp.float64), f: int, nx: int, c: int):
    """Coarse cell ``c``'s right-hand side = the sum of the residuals of its 2 x 2 fine cells (the first at ``f``), its
    u = 0."""
    B[c] = (packed_residual(R, D, U, B, f, nx) + packed_residual(R, D, U, B, f + 1, nx)
            + packed_residual(R, D, U, B, f + nx, nx) + packed_residual(R, D, U, B, f + nx + 1, nx))
    U[c] = wp.float64(0.0)


@wp.func
def slice_restrict(R: wp.array(dtype=wp.vec4d), D: wp.array(dtype=wp.float64), U: wp.array(dtype=wp.float64),
                   B: wp.array(dtype=wp.float64), loff: int, lnx: int, lny: int, lane: int, bd: int, flag: Any):
    """The residual of the level at ``loff`` restricted to the next (``restrict_residual``), whose u becomes 0."""
    cnx = lnx >> 1
    ncell = cnx * (lny >> 1)
    coff = loff + lnx * lny
    for c in range(lane, ncell, bd):
        cy = c // cnx
        packed_restrict_cell(R, D, U, B, loff + 2 * cy * lnx + 2 * (c - cy * cnx), lnx, coff + c)
    block_barrier(flag)


@wp.func
def slice_prolong(U: wp.array(dtype=wp.float64), loff: int, lnx: int, lny: int, scale: wp.float64, gs: wp.float64,
                  lane: int, bd: int, flag: Any):
    """u of the level at ``loff`` += ``scale`` x the bilinear prolongation of the next level's (``prolong_add``)."""
    cells = lnx * lny
    for c in range(lane, cells, bd):
        iy = c // lnx
        ix = c - iy * lnx
        U[loff + c] = U[loff + c] + scale * tile_prolonged(U, loff + cells, lnx >> 1, lny >> 1, iy, ix, gs)
    block_barrier(flag)


@wp.func
def slice_level_step(R: wp.array(dtype=wp.vec4d), D: wp.array(dtype=wp.float64), U: wp.array(dtype=wp.float64),
                     B: wp.array(dtype=wp.float64), loff: int, lnx: int, lny: int, prolong: int, sweeps: int,
                     om: wp.float64, restrict: int, scale: wp.float64, gs: wp.float64, lane: int, bd: int, flag: Any,
                     held: int):
    """One step of a V-cycle on the level at ``loff``: with ``prolong`` u += the prolonged correction of the next
    level first, then ``sweeps`` sweeps (``held`` = 1: several sweeps of a level whose colours fit the block by
    ``slice_smooth_held``), then with ``restrict`` the residual restricted to the next level (one place for all
    the block V-cycle's passes, so the kernel inlines each once)."""
    if prolong == 1:
        slice_prolong(U, loff, lnx, lny, scale, gs, lane, bd, flag)
    if held == 1 and sweeps > 1 and ((lnx + 1) // 2) * lny <= bd:
        slice_smooth_held(R, D, U, B, loff, lnx, lny, sweeps, om, lane, bd, flag)
    else:
        slice_smooth(R, D, U, B, loff, lnx, lny, sweeps, om, lane, bd, flag)
    if restrict == 1:
        slice_restrict(R, D, U, B, loff, lnx, lny, lane, bd, flag)


@wp.func
def pack_cell(offset: int, s_min: wp.float64, phi: wp.array4d(dtype=float), arms: wp.array4d(dtype=wp.vec4),
              use_arms: int, d: int, rows_out: wp.array3d(dtype=wp.vec4d), diag_out: wp.array3d(dtype=wp.float64),
              w: int, k: int, iy: int, ix: int):
    """The packed row of one cell (``pack_block_level``) into ``rows_out`` / ``diag_out`` at ``offset`` + its
    row-major index: from its stored arms (a coarse level) or from phi (the finest, ``pack_fine_row``)."""
    ny = phi.shape[2]
    nx = phi.shape[3]
    p = phi[w, k, iy, ix]
    c = offset + iy * nx + ix
    if use_arms == 0:
        ql = p
        qr = p
        qd = p
        qu = p
        il = 0
        ir = 0
        id = 0
        iu = 0
        if ix > 0:
            ql = phi[w, k, iy, ix - 1]
            il = 1
        if ix < nx - 1:
            qr = phi[w, k, iy, ix + 1]
            ir = 1
        if iy > 0:
            qd = phi[w, k, iy - 1, ix]
            id = 1
        if iy < ny - 1:
            qu = phi[w, k, iy + 1, ix]
            iu = 1
        pack_fine_row(p, ql, qr, qd, qu, il, ir, id, iu, d, s_min, rows_out, diag_out, w, k, c)
        return
    one = wp.float64(1.0)
    a = arms[w, k, iy, ix]
    sl, al, vl = coarse_arm(a[0], one, d)
    sr, ar, vr = coarse_arm(a[1], one, d)
    sd, ad, vd = coarse_arm(a[2], one, d)
    su, au, vu = coarse_arm(a[3], one, d)
    weights, W = row_weights(p, sl, al, vl, sr, ar, vr, sd, ad, vd, su, au, vu, s_min)
    rows_out[w, k, c] = weights
    diag_out[w, k, c] = W


@wp.kernel(cuda_max_registers=CAPPED_REGISTERS)
def pack_block_level(
    # In:
    offset: int,
    s_min: wp.float64,
    phi: wp.array4d(dtype=float),
    arms: wp.array4d(dtype=wp.vec4),
    use_arms: int,
    dirichlet: wp.array2d(dtype=int),
    masked: int,
    regular: wp.array4d(dtype=wp.uint8),
    # Out:
    rows_out: wp.array3d(dtype=wp.vec4d),
    diag_out: wp.array3d(dtype=wp.float64),
):
    """One level's rows into the block V-cycle's scratch at ``offset`` (``slice_vcycle_kernel``), or a per-cell
    level's own (offset 0), once a frame, after the forcing (the border's rows depend on ``dirichlet``): the
    weights of the four neighbours and W (``row_weights``; 0: pinned), from the stored arms (``use_arms`` = 1, a
    coarse level; ``arms_row``) or from phi (0, the finest level; ``cut_cell_row``), so no pass rebuilds a row.
    ``masked`` = 1 (a per-cell level): only the cells off the plain-cell mask ``regular``, the only rows that
    ``sweep_packed`` and ``restrict_residual_packed`` read (the block V-cycle reads every row: 0). Launch over the
    level's [w, k, iy, ix]."""
    w, k, iy, ix = wp.tid()
    if masked == 1:
        if regular[w, k, iy, ix] == wp.uint8(1):
            return
    pack_cell(offset, s_min, phi, arms, use_arms, dirichlet[w, k], rows_out, diag_out, w, k, iy, ix)


@wp.kernel
def pack_level_rows(
    # In:
    s_min: wp.float64,
    phi: wp.array4d(dtype=float),
    arms: wp.array4d(dtype=wp.vec4),
    use_arms: int,
    dirichlet: wp.array2d(dtype=int),
    regular: wp.array4d(dtype=wp.uint8),
    # Out:
    rows_out: wp.array3d(dtype=wp.vec4d),
    diag_out: wp.array3d(dtype=wp.float64),
):
    """``pack_block_level`` of a per-cell level (offset 0) with one thread per row, for the cells off its plain-cell
    mask only: the only rows its packed kernels read (the CPU form). Launch over [w, k, iy]."""
    w, k, iy = wp.tid()
    d = dirichlet[w, k]
    for ix in range(phi.shape[3]):
        if regular[w, k, iy, ix] != wp.uint8(1):
            pack_cell(0, s_min, phi, arms, use_arms, d, rows_out, diag_out, w, k, iy, ix)


@wp.kernel
def pack_listed_rows(
    # In:
    s_min: wp.float64,
    phi: wp.array4d(dtype=float),
    arms: wp.array4d(dtype=wp.vec4),
    use_arms: int,
    dirichlet: wp.array2d(dtype=int),
    cells: wp.array3d(dtype=int),
    count: wp.array2d(dtype=int),
    # Out:
    rows_out: wp.array3d(dtype=wp.vec4d),
    diag_out: wp.array3d(dtype=wp.float64),
):
    """``pack_level_rows`` of the cells ``cells[w, k, :count[w, k]]`` lists (``list_off_mask``: those off the level's
    plain-cell mask), a slice a thread: the same rows without a pass over the mask. Launch over [w, k]."""
    w, k = wp.tid()
    nx = phi.shape[3]
    d = dirichlet[w, k]
    for j in range(count[w, k]):
        c = cells[w, k, j]
        iy = c // nx
        pack_cell(0, s_min, phi, arms, use_arms, d, rows_out, diag_out, w, k, iy, c - iy * nx)


_SLICE_VCYCLE_KERNELS = {}


def slice_vcycle_kernel(nx0: int, ny0: int, levels: int, block_dim: int, shared: bool = False, held: bool = False):
    """The kernel running ``cycles`` V-cycles (the solver launches one a time) over ``levels`` levels whose finest is
    ``nx0`` x ``ny0`` (each coarser one half as large on both axes): the same smoothing, restriction and
    prolongation as the per-level kernels, every level in global scratch arrays (``r_s``/``d_s``/``u_s``/``b_s``:
    [w, k, cells of all levels], row-major level after level), the levels' rows packed there once a frame
    (``pack_block_level``: the neighbours' weights and W, so no pass rebuilds a row from arms or phi, which kept
    the kernel's registers within the 64 a thread that 1024 threads allow; built from rows, the kernel spilled ~2
    KB a thread). The block level can be any level, the finest included: then one launch is a whole V-cycle of a
    slice.
    One thread block per (world, slice); the passes are separated by block barriers, so no two threads ever race:
    a colour's cells only read the other colour, the restriction and the prolongation only read the level they do
    not write. ``fmg`` = 1: instead of the V-cycles from the guess, the full-multigrid start of
    ``_full_multigrid`` from u = 0 (b restricted to the coarsest level, then on each finer level the prolonged
    coarser solution improved by one V-cycle). With ``norms`` = 1 the launch also writes ||b - A u||^2 and
    ||b||^2 of its finest level, per slice, to ``norm_parts_out[w, k]`` (``reduce_norms`` adds them). Launch with
    ``wp.launch_tiled`` over [w, k] and ``block_dim`` threads a block (CUDA: the kernel's launch bound, so the
    compiler keeps to 65536 / block_dim registers a thread). ``held``: a level's several sweeps in a row (the coarsest
    level's, and any level's 2 or more) with each thread's rows in registers where its colours fit the block (``slice_smooth_held``; the same
    values). Cached per (shape, block_dim, shared, held)."""
    return _slice_vcycle(nx0, ny0, levels, block_dim, shared, held)[1]


BLOCK_SHARED_BYTES = 48 * 1024
"""CUDA's limit on a block's static shared memory: the block V-cycle keeps its levels' u and b there
(``slice_vcycle_kernel(shared=True)``) and the packed tiles their regions (``packed_tile_kernel``) only where they
fit it beside Warp's own (``warp_shared_bytes``)."""


def warp_shared_bytes(block_dim: int) -> int:
    """Static shared memory Warp's kernels reserve beside a tile kernel's own: 4 B a thread (its tile base), and 1 KB
    of margin."""
    return 4 * int(block_dim) + 1024


def block_shared_fits(nx0: int, ny0: int, levels: int, block_dim: int) -> bool:
    """Whether the u and b of a block V-cycle's levels (``nx0`` x ``ny0`` and ``levels`` - 1 halvings) fit
    ``BLOCK_SHARED_BYTES`` beside Warp's own for ``block_dim`` threads."""
    cells = sum((nx0 >> lev) * (ny0 >> lev) for lev in range(levels))
    return 16 * cells + warp_shared_bytes(block_dim) <= BLOCK_SHARED_BYTES


def _slice_vcycle(nx0: int, ny0: int, levels: int, block_dim: int, shared: bool = False, held: bool = False):
    """(``slice_vcycle_body``, ``slice_vcycle``) of ``slice_vcycle_kernel``: the function one thread block runs for one
    (world, slice), which the grid V-cycle (``grid_vcycle_kernel``) calls too, and the kernel. ``shared`` (where
    ``block_shared_fits``): u and b of the levels in the block's shared memory on CUDA instead of the global scratch
    ``u_s`` / ``b_s`` (which the CPU keeps using)."""
    shared = bool(shared) and block_shared_fits(nx0, ny0, levels, block_dim)
    key = (int(nx0), int(ny0), int(levels), int(block_dim), shared, bool(held))
    if key in _SLICE_VCYCLE_KERNELS:
        return _SLICE_VCYCLE_KERNELS[key]
    NX0, NY0, LEVELS, _, _, _ = key
    HELD = int(held)
    CELLS = sum((NX0 >> lev) * (NY0 >> lev) for lev in range(LEVELS))

    on_cuda = (f"__shared__ double scratch[2 * {CELLS}];\n    return (uint64_t)(scratch + which * {CELLS});" if shared
               else "return (uint64_t)fallback.data;")

    snippet = f"#if defined(__CUDA_ARCH__)\n    {on_cuda}\n#else\n    return (uint64_t)fallback.data;\n#endif\n"

    @wp.func_native(snippet)
    def scratch_ptr(fallback: wp.array(dtype=wp.float64), which: int) -> wp.uint64:
        """The address of the block's u (``which`` 0) or b (1) of every level: shared memory (``shared``, CUDA) or
        the slice's global scratch ``fallback``."""
        ...

    @wp.func
    def slice_vcycle_body(
        cycles: int,
        fmg: int,
        pre_smooth: int,
        post_smooth: int,
        coarse_pre_smooth: int,
        coarse_post_smooth: int,
        coarse_sweeps: int,
        smooth_omega: wp.float64,
        coarse_omega: wp.float64,
        correction_scale: wp.float64,
        norms: int,
        rhs: wp.array4d(dtype=wp.float64),
        dirichlet: wp.array2d(dtype=int),
        r_s: wp.array3d(dtype=wp.vec4d),
        d_s: wp.array3d(dtype=wp.float64),
        u_s: wp.array3d(dtype=wp.float64),
        b_s: wp.array3d(dtype=wp.float64),
        u_out: wp.array4d(dtype=wp.float64),
        w: int,
        k: int,
        lane: int,
        bd: int,
        flag: Any,
    ):
        """The block V-cycle of slice (w, k) by the ``bd`` threads of one block (``lane``: this thread); returns
        this thread's share of the slice's ||b - A u||^2 and ||b||^2 with ``norms`` = 1 (else 0, 0). Smoothing:
        ``pre_smooth`` / ``post_smooth`` sweeps on the block's own level, ``coarse_pre_smooth`` /
        ``coarse_post_smooth`` on the levels below it but the coarsest (``coarse_sweeps``)."""
        gs = ghost_sign(dirichlet[w, k])
        zero = wp.float64(0.0)
        R = r_s[w, k]
        D = d_s[w, k]
        U = wp.array(ptr=scratch_ptr(u_s[w, k], 0), shape=(CELLS,), dtype=wp.float64)
        B = wp.array(ptr=scratch_ptr(b_s[w, k], 1), shape=(CELLS,), dtype=wp.float64)
        n0 = NX0 * NY0
        for c in range(lane, n0, bd):
            iy = c // NX0
            ix = c - iy * NX0
            u0 = zero
            if fmg == 0:
                u0 = u_out[w, k, iy, ix]
            U[c] = u0
            B[c] = rhs[w, k, iy, ix]
        block_barrier(flag)
        passes = cycles
        if fmg == 1:  # b (u = 0: the residual) restricted down to the coarsest level, then one V-cycle a level
            passes = LEVELS
            off = int(0)
            for lev in range(LEVELS - 1):
                slice_level_step(R, D, U, B, off, NX0 >> lev, NY0 >> lev, 0, 0, smooth_omega, 1, correction_scale,
                                 gs, lane, bd, flag, HELD)
                off += (NX0 >> lev) * (NY0 >> lev)
        for p in range(passes):
            top = int(0)
            loff = int(0)
            if fmg == 1:  # from level top; its u is 0, the coarser level's solution is prolonged first
                top = LEVELS - 1 - p
                for m in range(top):
                    loff += (NX0 >> m) * (NY0 >> m)
            depth = LEVELS - top
            for step in range(2 * depth - 1):
                # down (pre-smoothing, restriction), the coarsest level (its sweeps), up (prolongation, post-smoothing)
                lev = top + step
                up = int(0)
                if step >= depth:
                    lev = top + 2 * (depth - 1) - step
                    up = 1
                lnx = NX0 >> lev
                lny = NY0 >> lev
                prolong = up
                sweeps = coarse_post_smooth
                if lev == 0:
                    sweeps = post_smooth
                om = smooth_omega
                restrict = int(0)
                if up == 1:
                    loff -= lnx * lny
                elif step == depth - 1:
                    sweeps = coarse_sweeps
                    om = coarse_omega
                else:
                    sweeps = coarse_pre_smooth
                    if lev == 0:
                        sweeps = pre_smooth
                    restrict = 1
                    if step == 0 and fmg == 1 and top < LEVELS - 1:
                        prolong = 1
                slice_level_step(R, D, U, B, loff, lnx, lny, prolong, sweeps, om, restrict, correction_scale, gs,
                                 lane, bd, flag, HELD)
                if restrict == 1:
                    loff += lnx * lny
        r2 = zero
        b2 = zero
        for c in range(lane, n0, bd):
            iy = c // NX0
            ix = c - iy * NX0
            u_out[w, k, iy, ix] = U[c]
            if norms == 1:
                r = packed_residual(R, D, U, B, c, NX0)
                r2 += r * r
                b2 += B[c] * B[c]
        return r2, b2

    @wp.kernel(module="unique", enable_backward=False, launch_bounds=key[3])
    def slice_vcycle(
        # In:
        cycles: int,
        fmg: int,
        pre_smooth: int,
        post_smooth: int,
        coarse_pre_smooth: int,
        coarse_post_smooth: int,
        coarse_sweeps: int,
        smooth_omega: wp.float64,
        coarse_omega: wp.float64,
        correction_scale: wp.float64,
        norms: int,
        rhs: wp.array4d(dtype=wp.float64),
        dirichlet: wp.array2d(dtype=int),
        active: wp.array(dtype=int),
        r_s: wp.array3d(dtype=wp.vec4d),
        d_s: wp.array3d(dtype=wp.float64),
        u_s: wp.array3d(dtype=wp.float64),
        b_s: wp.array3d(dtype=wp.float64),
        # Out:
        u_out: wp.array4d(dtype=wp.float64),
        norm_parts_out: wp.array3d(dtype=wp.float64),
    ):
        w, k, lane = wp.tid()
        if active[w] == 0:
            if norms == 1:  # an inactive world's slices add nothing (reduce_norms reads every partial)
                wp.tile_store(norm_parts_out[w, k], wp.tile_zeros(shape=2, dtype=wp.float64))
            return
        flag = wp.tile_zeros(shape=1, dtype=int, storage="shared")
        r2, b2 = slice_vcycle_body(cycles, fmg, pre_smooth, post_smooth, coarse_pre_smooth, coarse_post_smooth,
                                   coarse_sweeps, smooth_omega, coarse_omega, correction_scale, norms, rhs, dirichlet,
                                   r_s, d_s, u_s, b_s, u_out, w, k, lane, wp.block_dim(), flag)
        if norms == 1:  # this slice's sums; reduce_norms adds the slices in a fixed order
            wp.tile_store(norm_parts_out[w, k], wp.tile_sum(wp.tile(r2)), offset=0)
            wp.tile_store(norm_parts_out[w, k], wp.tile_sum(wp.tile(b2)), offset=1)

    _SLICE_VCYCLE_KERNELS[key] = (slice_vcycle_body, slice_vcycle)
    return _SLICE_VCYCLE_KERNELS[key]


# ---------------------------------------------------------------------------------------------------------------
# Grid V-cycle: one V-cycle of every level as one persistent launch (CUDA: one block an SM, every block resident),
# its passes separated by grid barriers instead of kernel boundaries; the per-cell levels' cells by grid-stride
# loops over the per-launch kernels' own per-cell functions, the block level's slices by the block V-cycle's body.

GRID_LEVELS = 4
"""Most per-cell levels above the block level that ``grid_vcycle_kernel`` takes (``CellLevel`` arguments L0..L3;
L4 .. : the block level)."""
GRID_BARRIER_TIMEOUT_NS = 50_000_000
"""A grid barrier that has waited this long (ns, wall time) gives up: the blocks of the launch are not all resident
(e.g. an MPS SM limit, or another persistent kernel beside it), so it would wait for ever (or, rarely, the context
was switched out for that long). It switches the solve to its SOR fallback (``state[1]`` = 0, ``state[4]`` = 1: the
diagnostics say ``fallback``) and the launch goes on unsynchronised; its residual norms then report an infinite
residual (no convergence on that u), and the SOR loop solves from whatever u the launch left (red-black SOR converges
from any start), to the tolerance on its own norms. (A timeout inside a full-multigrid start is not recorded:
``start_solve`` resets the state, and the loop's first grid V-cycle times out in turn.)"""


@wp.func_native("""
    int late = 0;
#if defined(__CUDA_ARCH__)
    __syncthreads();
    if (threadIdx.x == 0) {
        int* c = (int*)counter.data;
        __threadfence();
        atomicAdd(c, 1);
        const int target = epoch * static_cast<int>(gridDim.x);
        unsigned long long t0, t;
        asm volatile("mov.u64 %0, %%globaltimer;" : "=l"(t0));
        while (*((volatile int*)c) < target) {
            __nanosleep(32);
            asm volatile("mov.u64 %0, %%globaltimer;" : "=l"(t));
            if (t - t0 > static_cast<unsigned long long>(timeout_ns)) {
                int* st = (int*)state.data;
                atomicExch(st + 1, 0);
                atomicExch(st + 4, 1);
                late = 1;
                break;
            }
        }
        __threadfence();
    }
    late = __syncthreads_or(late);
#endif
    return late;
""")
def grid_barrier(counter: wp.array(dtype=int), epoch: int, timeout_ns: int, state: wp.array(dtype=int)) -> int:
    """Every thread of the launch waits here for every other (CUDA; a no-op on the CPU, where the grid V-cycle runs
    as one block of one thread): the ``epoch``-th barrier of the launch (1, 2, ...; ``counter[0]`` = 0 when the
    launch starts, ``grid_exit`` leaves it so). Thread 0 of each block publishes the block's writes (fence), arrives
    (atomic add) and waits on a volatile read of the count; the fence after it orders the block's later reads after
    every arrival. Returns 1 (to every thread of the block) where this block's wait timed out
    (``GRID_BARRIER_TIMEOUT_NS``), else 0."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    __syncthreads();
    if (threadIdx.x == 0) {
        int* c = (int*)counter.data;
        __threadfence();
        if (atomicAdd(c + 1, 1) == static_cast<int>(gridDim.x) - 1) {
            __threadfence();
            atomicExch(c, 0);
            atomicExch(c + 1, 0);
        }
    }
#endif
""")
def grid_exit(counter: wp.array(dtype=int)):
    """The end of a grid V-cycle's launch: the last block out zeroes the barrier's count (``counter[0]``) and the
    exit count (``counter[1]``), once every block has passed every barrier, for the next launch."""
    ...


@wp.func
def grid_cell(c: int, K: int, ny: int, nx: int):
    """(w, k, iy, ix) of flat index ``c`` of a [w, k, iy, ix] launch grid of K x ny x nx cells a world."""
    r = c // nx
    q = r // ny
    return q // K, q % K, r % ny, c % nx


@wp.func
def grid_half_sweep(L: CellLevel, color: int, omega: wp.float64, active: wp.array(dtype=int), start: int,
                    stride: int):
    """``sweep_packed`` of one colour over level L, cells start, start + stride, ... of its launch grid."""
    K = L.u.shape[1]
    ny = L.u.shape[2]
    hx = (L.u.shape[3] + 1) // 2
    for c in range(start, L.u.shape[0] * K * ny * hx, stride):
        w, k, iy, jx = grid_cell(c, K, ny, hx)
        sweep_packed_at(color, omega, L.regular, L.rows, L.diag, L.rhs, active, L.u, w, k, iy, jx)


@wp.func
def grid_restrict(F: CellLevel, C: CellLevel, start: int, stride: int):
    """``restrict_residual_packed`` from F to C (its rhs; its u = 0), coarse cells start, start + stride, ..."""
    K = C.u.shape[1]
    ny = C.u.shape[2]
    nx = C.u.shape[3]
    for c in range(start, C.u.shape[0] * K * ny * nx, stride):
        w, k, iy, ix = grid_cell(c, K, ny, nx)
        restrict_packed_at(F.regular, F.rows, F.diag, F.u, F.rhs, C.rhs, C.u, w, k, iy, ix)


@wp.func
def grid_prolong(F: CellLevel, C: CellLevel, scale: wp.float64, dirichlet: wp.array2d(dtype=int),
                 active: wp.array(dtype=int), start: int, stride: int):
    """``prolong_add`` of C's u into F's, fine cells start, start + stride, ..."""
    K = F.u.shape[1]
    ny = F.u.shape[2]
    nx = F.u.shape[3]
    for c in range(start, F.u.shape[0] * K * ny * nx, stride):
        w, k, iy, ix = grid_cell(c, K, ny, nx)
        prolong_at(scale, C.u, dirichlet, active, F.u, w, k, iy, ix)


@wp.func
def grid_level_pass(kind: int, li: int, color: int, omega: wp.float64, scale: wp.float64,
                    dirichlet: wp.array2d(dtype=int), active: wp.array(dtype=int), L0: CellLevel, L1: CellLevel,
                    L2: CellLevel, L3: CellLevel, L4: CellLevel, start: int, stride: int):
    """One pass of per-cell level ``li`` (0-3; level li + 1 is the next coarser, L4 the block level at most):
    ``kind`` 0 a half sweep of ``color``, 1 the restriction to level li + 1, 2 the prolongation from it."""
    if li == 0:
        if kind == 0:
            grid_half_sweep(L0, color, omega, active, start, stride)
        elif kind == 1:
            grid_restrict(L0, L1, start, stride)
        else:
            grid_prolong(L0, L1, scale, dirichlet, active, start, stride)
    elif li == 1:
        if kind == 0:
            grid_half_sweep(L1, color, omega, active, start, stride)
        elif kind == 1:
            grid_restrict(L1, L2, start, stride)
        else:
            grid_prolong(L1, L2, scale, dirichlet, active, start, stride)
    elif li == 2:
        if kind == 0:
            grid_half_sweep(L2, color, omega, active, start, stride)
        elif kind == 1:
            grid_restrict(L2, L3, start, stride)
        else:
            grid_prolong(L2, L3, scale, dirichlet, active, start, stride)
    else:
        if kind == 0:
            grid_half_sweep(L3, color, omega, active, start, stride)
        elif kind == 1:
            grid_restrict(L3, L4, start, stride)
        else:
            grid_prolong(L3, L4, scale, dirichlet, active, start, stride)


@wp.func
def grid_sync(counter: wp.array(dtype=int), epoch: int, timeout_ns: int, state: wp.array(dtype=int), late: int):
    """The grid V-cycle's next barrier (``grid_barrier`` number ``epoch`` + 1): (that number, ``late`` or whether
    this one timed out)."""
    return epoch + 1, late | grid_barrier(counter, epoch + 1, timeout_ns, state)


_GRID_VCYCLE_KERNELS = {}


def grid_vcycle_kernel(block_nx: int, block_ny: int, block_levels: int, block_dim: int, shared: bool = False):
    """The kernel of one V-cycle over every level from ``top`` down in one launch: ``levels`` (1 .. ``GRID_LEVELS``)
    per-cell levels (L0 the finest, as ``CellLevel``; L[levels] .. L4 the block level, whose slices ``block_nx`` x
    ``block_ny`` and ``block_levels`` levels down are ``slice_vcycle_kernel``'s), then optionally the finest level's
    residual norms; with ``prolong_first`` = 1 level top first gets the prolonged correction of the next coarser
    level (the full-multigrid start's step, ``PoissonSafetyFunction._full_multigrid``).
    The same passes in the same order as the per-level launches (``PoissonSafetyFunction._vcycle``): on level 0 ..
    levels - 1 ``pre_smooth`` red-black sweeps (``sweep_packed``) and the restriction (``restrict_residual_packed``),
    the block level's slices one block each (``slice_vcycle_body``; block-uniform), then up each level the
    prolongation (``prolong_add``) and ``post_smooth`` sweeps; so the same bits (a colour's cells, a restriction's or
    a prolongation's are independent: any thread may take any of them). With ``norms`` = 1 and ``skip[0]`` = 0 each
    block writes its partial ||b - A u||^2 and ||b||^2 of world w (``cell_norm_terms`` on the finest phi) to
    ``parts_out[w, block]`` (``reduce_check_convergence`` adds them).
    Launch with ``wp.launch_tiled`` over [blocks] and ``block_dim`` threads (the launch bound): on CUDA every block
    must be resident at once (one block an SM; ``grid_barrier``), on the CPU one block (of Warp's one thread)."""
    key = (int(block_nx), int(block_ny), int(block_levels), int(block_dim), bool(shared))
    if key in _GRID_VCYCLE_KERNELS:
        return _GRID_VCYCLE_KERNELS[key]
    body = _slice_vcycle(*key)[0]

    @wp.kernel(module="unique", enable_backward=False, launch_bounds=key[3])
    def grid_vcycle(
        # In:
        top: int,
        prolong_first: int,
        levels: int,
        pre_smooth: int,
        post_smooth: int,
        coarse_sweeps: int,
        smooth_omega: wp.float64,
        coarse_omega: wp.float64,
        correction_scale: wp.float64,
        norms: int,
        s_min: wp.float64,
        phi: wp.array4d(dtype=float),
        dirichlet: wp.array2d(dtype=int),
        active: wp.array(dtype=int),
        skip: wp.array(dtype=int),
        L0: CellLevel,
        L1: CellLevel,
        L2: CellLevel,
        L3: CellLevel,
        L4: CellLevel,
        r_s: wp.array3d(dtype=wp.vec4d),
        d_s: wp.array3d(dtype=wp.float64),
        u_s: wp.array3d(dtype=wp.float64),
        b_s: wp.array3d(dtype=wp.float64),
        timeout_ns: int,
        # Out:
        counter: wp.array(dtype=int),
        state: wp.array(dtype=int),
        parts_out: wp.array3d(dtype=wp.float64),
    ):
        blk, lane = wp.tid()
        bd = wp.block_dim()
        blocks = parts_out.shape[1]
        start = blk * bd + lane
        stride = blocks * bd
        flag = wp.tile_zeros(shape=1, dtype=int, storage="shared")
        zero = wp.float64(0.0)
        epoch = int(0)
        late = int(0)  # a barrier of this block timed out: this launch's u is not to be certified
        if prolong_first == 1:  # the full-multigrid start: level top's u (0) += the prolonged coarser solution
            grid_level_pass(2, top, 0, smooth_omega, correction_scale, dirichlet, active, L0, L1, L2, L3, L4, start,
                            stride)
            epoch, late = grid_sync(counter, epoch, timeout_ns, state, late)
        for li in range(top, levels):  # down
            for s in range(2 * pre_smooth):
                grid_level_pass(0, li, s % 2, smooth_omega, zero, dirichlet, active, L0, L1, L2, L3, L4, start, stride)
                epoch, late = grid_sync(counter, epoch, timeout_ns, state, late)
            grid_level_pass(1, li, 0, smooth_omega, zero, dirichlet, active, L0, L1, L2, L3, L4, start, stride)
            epoch, late = grid_sync(counter, epoch, timeout_ns, state, late)
        nslices = active.shape[0] * dirichlet.shape[1]
        for sl in range(blk, nslices, blocks):  # the block level: a slice a block
            w = sl // dirichlet.shape[1]
            if active[w] != 0:
                # (every level the same sweeps: the solver uses this kernel only then, see _make_grid_vcycle)
                body(1, 0, pre_smooth, post_smooth, pre_smooth, post_smooth, coarse_sweeps, smooth_omega, coarse_omega,
                     correction_scale, 0, L4.rhs, dirichlet, r_s, d_s, u_s, b_s, L4.u, w, sl % dirichlet.shape[1],
                     lane, bd, flag)
        epoch, late = grid_sync(counter, epoch, timeout_ns, state, late)
        for up in range(levels - top):  # up
            li = levels - 1 - up
            grid_level_pass(2, li, 0, smooth_omega, correction_scale, dirichlet, active, L0, L1, L2, L3, L4, start,
                            stride)
            epoch, late = grid_sync(counter, epoch, timeout_ns, state, late)
            for s in range(2 * post_smooth):
                grid_level_pass(0, li, s % 2, smooth_omega, zero, dirichlet, active, L0, L1, L2, L3, L4, start, stride)
                if s < 2 * post_smooth - 1 or li > top or norms == 1:
                    epoch, late = grid_sync(counter, epoch, timeout_ns, state, late)
        if norms == 1 and skip[0] == 0:
            cells = phi.shape[1] * phi.shape[2] * phi.shape[3]
            for w in range(active.shape[0]):
                r2 = zero
                b2 = zero
                phi_w = world_view(phi, w)
                u_w = world_view(L0.u, w)
                rhs_w = world_view(L0.rhs, w)
                for i in range(start, cells, stride):
                    r, b = cell_norm_terms(s_min, phi_w, u_w, rhs_w, dirichlet, w, phi.shape[2], phi.shape[3], i)
                    r2 += r * r
                    b2 += b * b
                if late != 0:
                    r2 = wp.float64(wp.inf)
                wp.tile_store(parts_out[w, blk], wp.tile_sum(wp.tile(r2)), offset=0)
                wp.tile_store(parts_out[w, blk], wp.tile_sum(wp.tile(b2)), offset=1)
        grid_exit(counter)

    _GRID_VCYCLE_KERNELS[key] = grid_vcycle
    return grid_vcycle


# ---------------------------------------------------------------------------------------------------------------
# Tile smoother: all the red-black Gauss-Seidel sweeps of one smoothing step in one launch. Each block owns a
# tile x tile tile and relaxes it together with a halo of 2 x sweeps + 1 cells in shared memory: every half sweep
# leaves one more ring at the region's edge stale, so after 2 x sweeps half sweeps the tile and the ring around it
# hold exactly what the global sweeps (``sweep``) give, and the tile's residuals are exact too. Reads ``u_in`` (optionally plus the prolonged coarse correction) and
# writes ``u_out``: the result does not depend on the order blocks run in.

_TILE_KERNELS = {}


def tile_smoother_kernel(sweeps: int, tile: int = 16):
    """The kernel of ``sweeps`` exact red-black sweeps per launch on ``tile`` x ``tile`` tiles (see above).
    Launch with ``wp.launch_tiled`` over [w, k, ceil(ny / tile) ceil(nx / tile)] (tiles row-major). Cached per
    (sweeps, tile); shared memory 20 B per cell of the (tile + 4 sweeps + 2)^2 region.

    One more halo ring than the sweeps need makes the residual of every tile cell exact after them, so the same
    launch can also restrict it to the coarse level (``residual_mode`` 1, as ``restrict_residual``; ``tile`` even)
    or accumulate the residual norms (``residual_mode`` 2, as ``residual_norms_slices``)."""
    key = (int(sweeps), int(tile))
    if key in _TILE_KERNELS:
        return _TILE_KERNELS[key]
    SWEEPS, TILE = key
    HALO = 2 * SWEEPS + 1
    HALF = TILE // 2
    TILE_SLOTS = TILE * TILE + 1
    SIDE = TILE + 2 * HALO
    CELLS = SIDE * SIDE
    SLOTS = CELLS + 1  # the last is written by threads without a cell (every thread must reach each tile write)

    @wp.kernel(module="unique", enable_backward=False, launch_bounds=512)  # the largest block it launches with
    def smooth_tiles(
        # In:
        omega: wp.float64,
        s_min: wp.float64,
        prolong: int,
        scale: wp.float64,
        phi: wp.array4d(dtype=float),
        rhs: wp.array4d(dtype=wp.float64),
        dirichlet: wp.array2d(dtype=int),
        active: wp.array(dtype=int),
        e: wp.array4d(dtype=wp.float64),
        u_in: wp.array4d(dtype=wp.float64),
        residual_mode: int,
        # Out:
        u_out: wp.array4d(dtype=wp.float64),
        rhs_coarse_out: wp.array4d(dtype=wp.float64),
        u_coarse_out: wp.array4d(dtype=wp.float64),
        norm_parts_out: wp.array3d(dtype=wp.float64),
    ):
        """u_out = the sweeps from u_in (+ scale x the prolonged coarse correction ``e`` where ``prolong`` is 1,
        as ``prolong_add``); inactive worlds are copied unchanged. Then, by ``residual_mode``: 1, the coarse
        right-hand side (sum of the four children's residuals) and a zero coarse correction; 2, the tile's
        ||b - A u||^2 and ||b||^2 to ``norm_parts_out[w, k * tiles + tile]`` (``reduce_norms`` adds them)."""
        w, k, t, lane = wp.tid()
        ny = phi.shape[2]
        nx = phi.shape[3]
        ty, tx = tile_of(t, nx, TILE)
        gx0 = tx * TILE - HALO
        gy0 = ty * TILE - HALO
        bd = wp.block_dim()
        act = active[w]
        d = dirichlet[w, k]
        gs = ghost_sign(d)
        zero = wp.float64(0.0)
        U = wp.tile_zeros(shape=SLOTS, dtype=wp.float64, storage="shared")
        B = wp.tile_zeros(shape=SLOTS, dtype=wp.float64, storage="shared")
        Q = wp.tile_zeros(shape=SLOTS, dtype=float, storage="shared")
        for j in range((CELLS + bd - 1) // bd):
            c = j * bd + lane
            slot = CELLS
            v = zero
            b = zero
            q = float(0.0)
            if c < CELLS:
                hy = c // SIDE
                gx = gx0 + c - hy * SIDE
                gy = gy0 + hy
                slot = c
                if gx >= 0 and gy >= 0 and gx < nx and gy < ny:
                    v = u_in[w, k, gy, gx]
                    b = rhs[w, k, gy, gx]
                    q = phi[w, k, gy, gx]
                    if prolong == 1 and act == 1:
                        cy = gy // 2
                        cx = gx // 2
                        oy = cy - 1
                        if gy % 2 == 1:
                            oy = cy + 1
                        ox = cx - 1
                        if gx % 2 == 1:
                            ox = cx + 1
                        v += scale * (wp.float64(9.0) * coarse_value(e, w, k, cy, cx, gs)
                                      + wp.float64(3.0) * coarse_value(e, w, k, oy, cx, gs)
                                      + wp.float64(3.0) * coarse_value(e, w, k, cy, ox, gs)
                                      + coarse_value(e, w, k, oy, ox, gs)) / wp.float64(16.0)
            U[slot] = v
            B[slot] = b
            Q[slot] = q
        for _s in range(SWEEPS * act):
            for color in range(2):
                for j in range((CELLS + bd - 1) // bd):
                    c = j * bd + lane
                    slot = CELLS
                    v = zero
                    if c < CELLS:
                        hy = c // SIDE
                        hx = c - hy * SIDE
                        gx = gx0 + hx
                        gy = gy0 + hy
                        slot = c
                        v = U[c]
                        # Cells of the region's outer ring have neighbours outside it: left stale.
                        if (hx > 0 and hy > 0 and hx < SIDE - 1 and hy < SIDE - 1 and gx >= 0 and gy >= 0
                                and gx < nx and gy < ny and (gx + gy) % 2 == color):
                            il = 0
                            ir = 0
                            id = 0
                            iu = 0
                            if gx > 0:
                                il = 1
                            if gx < nx - 1:
                                ir = 1
                            if gy > 0:
                                id = 1
                            if gy < ny - 1:
                                iu = 1
                            W, S, pinned = cut_cell_row(Q[c], Q[c - 1], Q[c + 1], Q[c - SIDE], Q[c + SIDE],
                                                        il, ir, id, iu, U[c - 1], U[c + 1], U[c - SIDE],
                                                        U[c + SIDE], d, s_min)
                            if pinned == 1:
                                v = zero
                            else:
                                v = sor_value(v, S, B[c], W, omega)
                    U[slot] = v
        R = wp.tile_zeros(shape=TILE_SLOTS, dtype=wp.float64, storage="shared")
        r2 = zero
        b2 = zero
        for j in range((TILE * TILE + bd - 1) // bd):
            c = j * bd + lane
            slot = TILE * TILE
            r = zero
            if c < TILE * TILE:
                iy = c // TILE
                ix = c - iy * TILE
                gx = gx0 + HALO + ix
                gy = gy0 + HALO + iy
                slot = c
                if gx < nx and gy < ny:
                    h = (iy + HALO) * SIDE + ix + HALO
                    u_out[w, k, gy, gx] = U[h]
                    if residual_mode != 0:
                        il = 0
                        ir = 0
                        id = 0
                        iu = 0
                        if gx > 0:
                            il = 1
                        if gx < nx - 1:
                            ir = 1
                        if gy > 0:
                            id = 1
                        if gy < ny - 1:
                            iu = 1
                        W, S, pinned = cut_cell_row(Q[h], Q[h - 1], Q[h + 1], Q[h - SIDE], Q[h + SIDE], il, ir, id, iu,
                                                    U[h - 1], U[h + 1], U[h - SIDE], U[h + SIDE], d, s_min)
                        r = -U[h]
                        if pinned == 0:
                            r = B[h] - (S - W * U[h])
                        r2 += r * r
                        b2 += B[h] * B[h]
            if residual_mode == 1:
                R[slot] = r
        if residual_mode == 1:
            for j in range((HALF * HALF + bd - 1) // bd):
                c = j * bd + lane
                if c < HALF * HALF:
                    cy = c // HALF
                    cx = c - cy * HALF
                    cgx = gx0 + HALO + 2 * cx
                    cgy = gy0 + HALO + 2 * cy
                    if cgx < nx and cgy < ny:
                        f = 2 * cy * TILE + 2 * cx
                        rhs_coarse_out[w, k, cgy // 2, cgx // 2] = R[f] + R[f + 1] + R[f + TILE] + R[f + TILE + 1]
                        u_coarse_out[w, k, cgy // 2, cgx // 2] = zero
        if residual_mode == 2:
            slot = k * ((nx + TILE - 1) // TILE) * ((ny + TILE - 1) // TILE) + t
            wp.tile_store(norm_parts_out[w, slot], wp.tile_sum(wp.tile(r2)), offset=0)
            wp.tile_store(norm_parts_out[w, slot], wp.tile_sum(wp.tile(b2)), offset=1)

    _TILE_KERNELS[key] = smooth_tiles
    return smooth_tiles

# ---------------------------------------------------------------------------------------------------------------
# Packed tiles: a per-cell level's smoothing step on its packed rows in one launch, with the restriction (pre-
# smoothing) or the prolongation (post-smoothing) fused in. The tile smoother's halo argument on the plain-cell mask
# and packed rows of ``sweep_packed``: each block copies a (tile + 2 halo)^2 region of u (+ the prolonged
# correction) and b into shared memory, relaxes it there (each half sweep leaves one more ring at the region's edge
# stale) and writes back its tile, whose values (and the residuals of its cells, with the extra ring) are exactly
# those of the per-cell launches. Reads ``u_in``, writes ``u_out``: blocks never see each other's results.

_PACKED_TILE_KERNELS = {}


def packed_tile_cells(sweeps: int, tile: int) -> int:
    """Cells of a ``packed_tile_kernel(sweeps, tile)`` block's region (its shared memory: 24 B a cell)."""
    return (int(tile) + 2 * (2 * int(sweeps) + 1)) ** 2


def packed_tile_fits(sweeps: int, tile: int, block_dim: int) -> bool:
    """Whether a ``packed_tile_kernel(sweeps, tile)`` block's region (24 B a cell) fits ``BLOCK_SHARED_BYTES``
    beside Warp's own for ``block_dim`` threads (tiles of 32: up to 2 sweeps)."""
    return 24 * packed_tile_cells(sweeps, tile) + warp_shared_bytes(block_dim) <= BLOCK_SHARED_BYTES


def packed_tile_kernel(sweeps: int, tile: int):
    """The kernel of one smoothing step of a per-cell level on packed rows (``sweep_packed``'s arithmetic): ``sweeps``
    red-black sweeps of ``u_in`` (+ ``scale`` x the prolonged coarse correction ``e`` where ``prolong`` is 1, as
    ``prolong_add``), the tile cells written to ``u_out``; with ``restrict`` 1 also the residual restricted to the
    coarse level (as ``restrict_residual_packed``: ``rhs_coarse_out``, ``u_coarse_out`` = 0). So a V-cycle's level
    is two launches instead of 2 sweeps x 2 colours + restriction + prolongation (V(1,1): six). The same values as
    those launches, bit for bit. An inactive world's tiles copy ``u_in`` (its restriction is still written, as
    ``restrict_residual_packed`` does). ``tile`` even (coarse cells align with the tiles). Launch with
    ``wp.launch_tiled`` over [w, k, ceil(ny / tile) ceil(nx / tile)] (tiles row-major); ``scratch``: 3
    ``packed_tile_cells`` doubles, the region on the CPU (Warp runs a block as one thread there; CUDA uses shared
    memory and never reads it). The global arrays are addressed through views of the block's (w, k) slice
    (``slice_view``, ``rows_view``). Cached per (sweeps, tile)."""
    key = (int(sweeps), int(tile))
    if key in _PACKED_TILE_KERNELS:
        return _PACKED_TILE_KERNELS[key]
    SWEEPS, TILE = key
    if TILE % 2:
        raise ValueError(f"packed_tile_kernel: the tile side must be even, got {TILE}")
    HALO = 2 * SWEEPS + 1
    SIDE = TILE + 2 * HALO
    CELLS = SIDE * SIDE
    HALF_SIDE = SIDE // 2
    HALF = TILE // 2

    snippet = (f"#if defined(__CUDA_ARCH__)\n    __shared__ double region[3 * {CELLS}];\n"
               f"    return (uint64_t)(region + which * {CELLS});\n#else\n"
               f"    return (uint64_t)(fallback.data + which * {CELLS});\n#endif\n")

    @wp.func_native(snippet)
    def region_ptr(fallback: wp.array(dtype=wp.float64), which: int) -> wp.uint64:
        """The block's region of u (``which`` 0), b (1) or the mask bytes (2, as doubles): shared memory on CUDA,
        ``fallback`` on the CPU."""
        ...

    @wp.kernel(module="unique", enable_backward=False, cuda_max_registers=CAPPED_REGISTERS)
    def packed_tiles(
        # In:
        omega: wp.float64,
        prolong: int,
        scale: wp.float64,
        restrict: int,
        regular: wp.array4d(dtype=wp.uint8),
        rows: wp.array3d(dtype=wp.vec4d),
        diag: wp.array3d(dtype=wp.float64),
        rhs: wp.array4d(dtype=wp.float64),
        dirichlet: wp.array2d(dtype=int),
        active: wp.array(dtype=int),
        e: wp.array4d(dtype=wp.float64),
        u_in: wp.array4d(dtype=wp.float64),
        scratch: wp.array(dtype=wp.float64),
        # Out:
        u_out: wp.array4d(dtype=wp.float64),
        rhs_coarse_out: wp.array4d(dtype=wp.float64),
        u_coarse_out: wp.array4d(dtype=wp.float64),
    ):
        w0, k0, t, lane = wp.tid()
        bd = wp.block_dim()
        ny = u_in.shape[2]
        nx = u_in.shape[3]
        ty, tx = tile_of(t, nx, TILE)
        gx0 = tx * TILE - HALO
        gy0 = ty * TILE - HALO
        act = active[w0]
        d = dirichlet[w0, k0]
        zero = wp.float64(0.0)
        # the global arrays through views of the block's slice: indexed at [0, 0, ...] (see slice_view)
        w = 0
        k = 0
        reg_s = slice_view(regular, w0, k0)
        rows_s = rows_view(rows, w0, k0)
        diag_s = rows_view(diag, w0, k0)
        rhs_s = slice_view(rhs, w0, k0)
        e_s = slice_view(e, w0, k0)
        uin_s = slice_view(u_in, w0, k0)
        uout_s = slice_view(u_out, w0, k0)
        U = wp.array(ptr=region_ptr(scratch, 0), shape=(CELLS,), dtype=wp.float64)
        B = wp.array(ptr=region_ptr(scratch, 1), shape=(CELLS,), dtype=wp.float64)
        M = wp.array(ptr=region_ptr(scratch, 2), shape=(CELLS,), dtype=wp.float64)
        flag = wp.tile_zeros(shape=1, dtype=int, storage="shared")
        for c in range(lane, CELLS, bd):  # the region; slots outside the grid are never read
            hy = c // SIDE
            gx = gx0 + c - hy * SIDE
            gy = gy0 + hy
            v = zero
            b = zero
            mask = zero
            if gx >= 0 and gy >= 0 and gx < nx and gy < ny:
                v = uin_s[w, k, gy, gx]
                b = rhs_s[w, k, gy, gx]
                mask = wp.float64(reg_s[w, k, gy, gx])
                if prolong == 1 and act == 1:
                    v = corrected(v, scale, e_s, d, w, k, gy, gx)
            U[c] = v
            B[c] = b
            M[c] = mask
        block_barrier(flag)
        # the relaxed cells: the region's inner cells inside the grid (hx in [x_lo, x_hi], hy in [y_lo, y_hi])
        x_lo = wp.max(1, -gx0)
        y_lo = wp.max(1, -gy0)
        x_hi = wp.min(SIDE - 2, nx - 1 - gx0)
        y_hi = wp.min(SIDE - 2, ny - 1 - gy0)
        for half in range(2 * SWEEPS * act):
            color = half % 2
            # the colour's cells of each row (the region's outer ring has neighbours outside it: left stale)
            for m in range(lane, SIDE * HALF_SIDE, bd):
                hy = m // HALF_SIDE
                hx = 2 * (m - hy * HALF_SIDE) + ((gx0 + gy0 + hy + color) & 1)
                if hx >= x_lo and hy >= y_lo and hx <= x_hi and hy <= y_hi:
                    gx = gx0 + hx
                    gy = gy0 + hy
                    c = hy * SIDE + hx
                    jl, jr, jd, ju = clamped_neighbours(gy, gx, ny, nx)
                    old = U[c]
                    ul = U[c + jl - gx]
                    ur = U[c + jr - gx]
                    ud = U[c + (jd - gy) * SIDE]
                    uu = U[c + (ju - gy) * SIDE]
                    U[c] = packed_relaxed(wp.uint8(int(M[c])), rows_s, diag_s, w, k, gy * nx + gx, B[c], old, ul, ur,
                                          ud, uu, omega)
            block_barrier(flag)
        for c in range(lane, TILE * TILE, bd):
            iy = c // TILE
            ix = c - iy * TILE
            gx = gx0 + HALO + ix
            gy = gy0 + HALO + iy
            if gx < nx and gy < ny:
                uout_s[w, k, gy, gx] = U[(iy + HALO) * SIDE + ix + HALO]
        if restrict == 1:
            ncy = rhs_coarse_out.shape[2]
            ncx = rhs_coarse_out.shape[3]
            rc_s = slice_view(rhs_coarse_out, w0, k0)
            uc_s = slice_view(u_coarse_out, w0, k0)
            for c in range(lane, HALF * HALF, bd):
                cy = c // HALF
                cx = c - cy * HALF
                fy = gy0 + HALO + 2 * cy
                fx = gx0 + HALO + 2 * cx
                if fx // 2 < ncx and fy // 2 < ncy:
                    r = zero  # the children in restrict_residual_packed's order, from 0
                    for q in range(4):
                        qy = fy + q // 2
                        qx = fx + q % 2
                        jl, jr, jd, ju = clamped_neighbours(qy, qx, ny, nx)
                        h = (qy - gy0) * SIDE + qx - gx0
                        r += packed_value_residual(wp.uint8(int(M[h])), rows_s, diag_s, w, k, qy * nx + qx,
                                                   B[h], U[h], U[h + jl - qx], U[h + jr - qx],
                                                   U[h + (jd - qy) * SIDE], U[h + (ju - qy) * SIDE])
                    rc_s[w, k, fy // 2, fx // 2] = r
                    uc_s[w, k, fy // 2, fx // 2] = zero

    _PACKED_TILE_KERNELS[key] = packed_tiles
    return packed_tiles


# ---------------------------------------------------------------------------------------------- GCR acceleration
# Restarted GCR(m) with the V-cycle as right preconditioner (``PoissonConfig.acceleration = "gcr"``). Per world w
# and iteration with slot j (0 <= j < m; the restart clears the stored directions by starting again at j = 0):
#
#     z = M r                      (one V-cycle on A z = r from z = 0)
#     q = A z,  beta_i = <AP_i, q>  (i < j; AP_i orthonormal)
#     P_j = z - sum beta_i P_i,  AP_j = q - sum beta_i AP_i
#     alpha = <AP_j, r> / <AP_j, AP_j>,   x += alpha P_j,  r -= alpha AP_j,  then P_j, AP_j scaled to |AP_j| = 1
#
# so r stays b - A x and ||r|| is minimal over x0 + span(P_0..P_j). Dot products of a world sum over all its
# slices and cells: per-row partial sums and atomics on the CPU, a block reduction (tile_sum) per world on CUDA.
# Stored directions are [slot * nworld + w, k, iy, ix]; ``dots`` is [w, m + 2]: beta_0..beta_{m-1}, <q', q'>,
# <q', r>. Worlds with ``active[w] == 0`` are not touched.


@wp.func
def cell_apply_masked(s_min: wp.float64, phi: wp.array4d(dtype=float), u: wp.array4d(dtype=wp.float64),
                      regular: wp.array4d(dtype=wp.uint8), dirichlet: int, w: int, k: int, iy: int, ix: int):
    """(A u)_i of the scaled row of the finest level (pinned rows: u_i), the operator of ``fine_residual``."""
    if regular[w, k, iy, ix] == wp.uint8(1):
        return (u[w, k, iy, ix - 1] + u[w, k, iy, ix + 1] + u[w, k, iy - 1, ix] + u[w, k, iy + 1, ix]
                - wp.float64(4.0) * u[w, k, iy, ix])
    W, S, pinned = stencil_fine(phi, u, w, k, iy, ix, dirichlet, s_min)
    if pinned == 1:
        return u[w, k, iy, ix]
    return S - W * u[w, k, iy, ix]


@wp.func
def gcr_slot(state: wp.array(dtype=int), cycles0: int, restart: int):
    """Slot of the current GCR iteration: V-cycles counted by ``check_convergence`` since the loop began, mod m."""
    return (state[3] - cycles0) % restart


@wp.func
def cell_index(i: int, ny: int, nx: int):
    k = i // (ny * nx)
    rem = i - k * ny * nx
    iy = rem // nx
    return k, iy, rem - iy * nx


@wp.kernel
def krylov_start_rows(
    # In:
    s_min: wp.float64,
    phi: wp.array4d(dtype=float),
    u: wp.array4d(dtype=wp.float64),
    rhs: wp.array4d(dtype=wp.float64),
    dirichlet: wp.array2d(dtype=int),
    regular: wp.array4d(dtype=wp.uint8),
    active: wp.array(dtype=int),
    # Out:
    r_out: wp.array4d(dtype=wp.float64),
    z_out: wp.array4d(dtype=wp.float64),
):
    """r = b - A x of the initial guess and z = 0 (the preconditioner's start). Launch over [w, k, iy]."""
    w, k, iy = wp.tid()
    if active[w] == 0:
        return
    d = dirichlet[w, k]
    for ix in range(phi.shape[3]):
        r_out[w, k, iy, ix] = fine_residual_masked(s_min, phi, u, rhs, regular, d, w, k, iy, ix)
        z_out[w, k, iy, ix] = wp.float64(0.0)


@wp.kernel
def krylov_start_cells(
    # In:
    s_min: wp.float64,
    phi: wp.array4d(dtype=float),
    u: wp.array4d(dtype=wp.float64),
    rhs: wp.array4d(dtype=wp.float64),
    dirichlet: wp.array2d(dtype=int),
    regular: wp.array4d(dtype=wp.uint8),
    active: wp.array(dtype=int),
    # Out:
    r_out: wp.array4d(dtype=wp.float64),
    z_out: wp.array4d(dtype=wp.float64),
):
    """``krylov_start_rows`` with one thread per cell (CUDA). Launch over [w, k, iy, ix]."""
    w, k, iy, ix = wp.tid()
    if active[w] == 0:
        return
    r_out[w, k, iy, ix] = fine_residual_masked(s_min, phi, u, rhs, regular, dirichlet[w, k], w, k, iy, ix)
    z_out[w, k, iy, ix] = wp.float64(0.0)


@wp.kernel
def gcr_apply_rows(
    # In:
    s_min: wp.float64,
    restart: int,
    cycles0: int,
    state: wp.array(dtype=int),
    phi: wp.array4d(dtype=float),
    z: wp.array4d(dtype=wp.float64),
    ap: wp.array4d(dtype=wp.float64),
    dirichlet: wp.array2d(dtype=int),
    regular: wp.array4d(dtype=wp.uint8),
    active: wp.array(dtype=int),
    # Out:
    q_out: wp.array4d(dtype=wp.float64),
    dots_out: wp.array2d(dtype=wp.float64),
):
    """q = A z and beta_i = <AP_i, q> for the stored slots i < j (zero ``dots_out`` first). Launch over [w, k, iy]."""
    w, k, iy = wp.tid()
    if active[w] == 0:
        return
    j = gcr_slot(state, cycles0, restart)
    n = active.shape[0]
    d = dirichlet[w, k]
    for ix in range(phi.shape[3]):
        q_out[w, k, iy, ix] = cell_apply_masked(s_min, phi, z, regular, d, w, k, iy, ix)
    for i in range(j):
        s = wp.float64(0.0)
        for ix in range(phi.shape[3]):
            s += ap[i * n + w, k, iy, ix] * q_out[w, k, iy, ix]
        wp.atomic_add(dots_out, w, i, s)


@wp.kernel
def gcr_apply_cells(
    # In:
    s_min: wp.float64,
    restart: int,
    cycles0: int,
    state: wp.array(dtype=int),
    phi: wp.array4d(dtype=float),
    z: wp.array4d(dtype=wp.float64),
    ap: wp.array4d(dtype=wp.float64),
    dirichlet: wp.array2d(dtype=int),
    regular: wp.array4d(dtype=wp.uint8),
    active: wp.array(dtype=int),
    # Out:
    q_out: wp.array4d(dtype=wp.float64),
    dots_out: wp.array(dtype=wp.float64),
):
    """``gcr_apply_rows`` with one thread per cell and a block reduction (CUDA); ``dots_out`` is the flat
    [w * (m + 2) + i] view. Launch over [w, padded cells] with a block size that divides the padding."""
    w, c = wp.tid()
    ny = phi.shape[2]
    nx = phi.shape[3]
    n = active.shape[0]
    j = gcr_slot(state, cycles0, restart)
    go = active[w] == 1 and c < phi.shape[1] * ny * nx
    k, iy, ix = cell_index(c, ny, nx)
    q = wp.float64(0.0)
    if go:
        q = cell_apply_masked(s_min, phi, z, regular, dirichlet[w, k], w, k, iy, ix)
        q_out[w, k, iy, ix] = q
    for i in range(restart):  # uniform bound: every thread of the block takes part in the reduction
        v = wp.float64(0.0)
        if go and i < j:
            v = ap[i * n + w, k, iy, ix] * q
        t = wp.tile_sum(wp.tile(v))
        if i < j:
            wp.tile_atomic_add(dots_out, t, offset=w * (restart + 2) + i)


@wp.func
def gcr_orthogonal_cell(j: int, n: int, w: int, k: int, iy: int, ix: int, dots: wp.array2d(dtype=wp.float64),
                        z: wp.array4d(dtype=wp.float64), q: wp.array4d(dtype=wp.float64),
                        p_out: wp.array4d(dtype=wp.float64), ap_out: wp.array4d(dtype=wp.float64)):
    pz = z[w, k, iy, ix]
    pq = q[w, k, iy, ix]
    for i in range(j):
        b = dots[w, i]
        pz -= b * p_out[i * n + w, k, iy, ix]
        pq -= b * ap_out[i * n + w, k, iy, ix]
    p_out[j * n + w, k, iy, ix] = pz
    ap_out[j * n + w, k, iy, ix] = pq
    return pq


@wp.kernel
def gcr_orthogonalize_rows(
    # In:
    restart: int,
    cycles0: int,
    state: wp.array(dtype=int),
    z: wp.array4d(dtype=wp.float64),
    q: wp.array4d(dtype=wp.float64),
    r: wp.array4d(dtype=wp.float64),
    active: wp.array(dtype=int),
    # Out:
    p_out: wp.array4d(dtype=wp.float64),
    ap_out: wp.array4d(dtype=wp.float64),
    dots_out: wp.array2d(dtype=wp.float64),
):
    """P_j = z - sum beta_i P_i, AP_j = q - sum beta_i AP_i (classical Gram-Schmidt against the orthonormal AP_i),
    and accumulate <AP_j, AP_j>, <AP_j, r> into ``dots_out[w, m]``, ``[w, m + 1]``. Launch over [w, k, iy]."""
    w, k, iy = wp.tid()
    if active[w] == 0:
        return
    j = gcr_slot(state, cycles0, restart)
    n = active.shape[0]
    qq = wp.float64(0.0)
    qr = wp.float64(0.0)
    for ix in range(z.shape[3]):
        pq = gcr_orthogonal_cell(j, n, w, k, iy, ix, dots_out, z, q, p_out, ap_out)
        qq += pq * pq
        qr += pq * r[w, k, iy, ix]
    wp.atomic_add(dots_out, w, restart, qq)
    wp.atomic_add(dots_out, w, restart + 1, qr)


@wp.kernel
def gcr_orthogonalize_cells(
    # In:
    restart: int,
    cycles0: int,
    state: wp.array(dtype=int),
    z: wp.array4d(dtype=wp.float64),
    q: wp.array4d(dtype=wp.float64),
    r: wp.array4d(dtype=wp.float64),
    active: wp.array(dtype=int),
    dots: wp.array2d(dtype=wp.float64),
    # Out:
    p_out: wp.array4d(dtype=wp.float64),
    ap_out: wp.array4d(dtype=wp.float64),
    dots_flat_out: wp.array(dtype=wp.float64),
):
    """``gcr_orthogonalize_rows`` with one thread per cell and a block reduction (CUDA): reads beta from ``dots``
    and adds the two new sums to its flat view ``dots_flat_out``. Launch over [w, padded cells]."""
    w, c = wp.tid()
    ny = z.shape[2]
    nx = z.shape[3]
    n = active.shape[0]
    j = gcr_slot(state, cycles0, restart)
    go = active[w] == 1 and c < z.shape[1] * ny * nx
    k, iy, ix = cell_index(c, ny, nx)
    qq = wp.float64(0.0)
    qr = wp.float64(0.0)
    if go:
        pq = gcr_orthogonal_cell(j, n, w, k, iy, ix, dots, z, q, p_out, ap_out)
        qq = pq * pq
        qr = pq * r[w, k, iy, ix]
    t = wp.tile_sum(wp.tile(qq))
    wp.tile_atomic_add(dots_flat_out, t, offset=w * (restart + 2) + restart)
    t2 = wp.tile_sum(wp.tile(qr))
    wp.tile_atomic_add(dots_flat_out, t2, offset=w * (restart + 2) + restart + 1)


@wp.func
def gcr_update_cell(j: int, n: int, w: int, k: int, iy: int, ix: int, alpha: wp.float64, scale: wp.float64,
                    x_out: wp.array4d(dtype=wp.float64), r_out: wp.array4d(dtype=wp.float64),
                    p_out: wp.array4d(dtype=wp.float64), ap_out: wp.array4d(dtype=wp.float64),
                    z_out: wp.array4d(dtype=wp.float64)):
    s = j * n + w
    x_out[w, k, iy, ix] = x_out[w, k, iy, ix] + alpha * p_out[s, k, iy, ix]
    r_out[w, k, iy, ix] = r_out[w, k, iy, ix] - alpha * ap_out[s, k, iy, ix]
    p_out[s, k, iy, ix] = scale * p_out[s, k, iy, ix]
    ap_out[s, k, iy, ix] = scale * ap_out[s, k, iy, ix]
    z_out[w, k, iy, ix] = wp.float64(0.0)


@wp.func
def gcr_step_size(dots: wp.array2d(dtype=wp.float64), w: int, restart: int):
    """(alpha, 1 / |AP_j|); both 0 when AP_j vanished (z was 0 or already in the span: nothing to add)."""
    qq = dots[w, restart]
    if qq > wp.float64(0.0):
        return dots[w, restart + 1] / qq, wp.float64(1.0) / wp.sqrt(qq)
    return wp.float64(0.0), wp.float64(0.0)


@wp.kernel
def gcr_update_rows(
    # In:
    restart: int,
    cycles0: int,
    state: wp.array(dtype=int),
    dots: wp.array2d(dtype=wp.float64),
    active: wp.array(dtype=int),
    # Out:
    x_out: wp.array4d(dtype=wp.float64),
    r_out: wp.array4d(dtype=wp.float64),
    p_out: wp.array4d(dtype=wp.float64),
    ap_out: wp.array4d(dtype=wp.float64),
    z_out: wp.array4d(dtype=wp.float64),
):
    """x += alpha P_j, r -= alpha AP_j with alpha = <AP_j, r> / <AP_j, AP_j>; P_j, AP_j scaled to |AP_j| = 1;
    z = 0 for the next preconditioner application. Launch over [w, k, iy]."""
    w, k, iy = wp.tid()
    if active[w] == 0:
        return
    j = gcr_slot(state, cycles0, restart)
    n = active.shape[0]
    alpha, scale = gcr_step_size(dots, w, restart)
    for ix in range(x_out.shape[3]):
        gcr_update_cell(j, n, w, k, iy, ix, alpha, scale, x_out, r_out, p_out, ap_out, z_out)


@wp.kernel
def gcr_update_cells(
    # In:
    restart: int,
    cycles0: int,
    state: wp.array(dtype=int),
    dots: wp.array2d(dtype=wp.float64),
    active: wp.array(dtype=int),
    # Out:
    x_out: wp.array4d(dtype=wp.float64),
    r_out: wp.array4d(dtype=wp.float64),
    p_out: wp.array4d(dtype=wp.float64),
    ap_out: wp.array4d(dtype=wp.float64),
    z_out: wp.array4d(dtype=wp.float64),
):
    """``gcr_update_rows`` with one thread per cell (CUDA). Launch over [w, k, iy, ix]."""
    w, k, iy, ix = wp.tid()
    if active[w] == 0:
        return
    j = gcr_slot(state, cycles0, restart)
    alpha, scale = gcr_step_size(dots, w, restart)
    gcr_update_cell(j, active.shape[0], w, k, iy, ix, alpha, scale, x_out, r_out, p_out, ap_out, z_out)
