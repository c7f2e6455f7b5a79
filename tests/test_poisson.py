"""Poisson safety function: the discrete system against scipy spsolve, a manufactured solution, the lifted
geometry, signs, time derivative and warm start, bad input. References are written plainly here."""

import functools
import math

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import warp as wp

import layered_safety as ls
from layered_safety.errors import ConfigError, InputShapeError, SolverError, TimestampError

from conftest import TEST_DEVICE

RES = 1.0 / 30.0


# ---------------------------------------------------------------------------------------------- references
def reference_system(phi, f_free, f_obs, dirichlet=True, s_min=1e-3):
    """The scaled Shortley-Weller system of one slice, built cell by cell (see layered_safety.poisson)."""
    phi = np.asarray(phi, dtype=np.float64)
    ny, nx = phi.shape
    idx = np.arange(nx * ny).reshape(ny, nx)
    rows, cols, vals = [], [], []
    b = np.zeros(nx * ny)
    for iy in range(ny):
        for ix in range(nx):
            i = idx[iy, ix]
            p = phi[iy, ix]
            arms = {}
            for name, (jy, jx) in {"l": (iy, ix - 1), "r": (iy, ix + 1), "d": (iy - 1, ix), "u": (iy + 1, ix)}.items():
                if 0 <= jy < ny and 0 <= jx < nx:
                    q = phi[jy, jx]
                    if (p > 0) == (q > 0):
                        arms[name] = (1.0, True, idx[jy, jx])
                    else:
                        arms[name] = (p / (p - q), True, None)
                elif dirichlet:
                    arms[name] = (0.5, True, None)
                else:
                    arms[name] = (1.0, False, None)
            row = reference_row(p, [arms[a] for a in "lrdu"], s_min)
            if row is None:
                rows.append(i), cols.append(i), vals.append(1.0)
                continue
            diag, links = row
            for j, wgt in links:
                rows.append(i), cols.append(j), vals.append(wgt)
            rows.append(i), cols.append(i), vals.append(diag)
            b[i] = RES ** 2 * (f_free if p > 0 else f_obs)
    return sp.csr_matrix((vals, (rows, cols)), shape=(nx * ny, nx * ny)), b


def reference_row(p, arms, s_min):
    """The scaled Shortley-Weller row of a cell with clearance ``p`` from its four arms (length s, active, the linked
    neighbour's index or None; -x, +x, -y, +y): None where the cell is pinned (p = 0 or an arm shorter than
    ``s_min``), else (the diagonal -W, [(neighbour, weight 2 / (s (s + s_opposite))) of the linked arms])."""
    if p == 0 or min(a[0] for a in arms) < s_min:
        return None
    diag, links = 0.0, []
    for a, (length, active, j) in enumerate(arms):
        if active:
            wgt = 2.0 / (length * (length + arms[a ^ 1][0]))
            diag -= wgt
            if j is not None:
                links.append((j, wgt))
    return diag, links


def reference_flux_forcing(phi, dirichlet=True, dh0=1.0):
    """f_free, f_obs of forcing="flux" from cell counts and the interface length (plain loops)."""
    phi = np.asarray(phi, dtype=np.float64)
    ny, nx = phi.shape
    free = phi > 0
    gx = np.zeros_like(phi)
    gy = np.zeros_like(phi)
    for iy in range(ny):
        for ix in range(nx):
            x0, x1 = max(ix - 1, 0), min(ix + 1, nx - 1)
            y0, y1 = max(iy - 1, 0), min(iy + 1, ny - 1)
            gx[iy, ix] = (phi[iy, x1] - phi[iy, x0]) / (x1 - x0)
            gy[iy, ix] = (phi[y1, ix] - phi[y0, ix]) / (y1 - y0)
    per = 0.0
    crossings = 0
    for iy in range(ny):
        for ix in range(nx):
            for jy, jx, axis in ((iy, ix + 1, 0), (iy + 1, ix, 1)):
                if jy < ny and jx < nx and free[jy, jx] != free[iy, ix]:
                    g = np.array([gx[iy, ix] + gx[jy, jx], gy[iy, ix] + gy[jy, jx]])
                    per += RES * (abs(g[axis]) / np.linalg.norm(g) if np.linalg.norm(g) > 0 else 1.0)
                    crossings += 1
    if crossings == 0:
        dirichlet = True
    border = np.zeros_like(phi)
    border[0, :] += 1
    border[-1, :] += 1
    border[:, 0] += 1
    border[:, -1] += 1
    p_free = per + (RES * border[free].sum() if dirichlet else 0.0)
    p_obs = per + (RES * border[~free].sum() if dirichlet else 0.0)
    a_free = free.sum() * RES ** 2
    a_obs = (~free).sum() * RES ** 2
    return (-dh0 * p_free / a_free if a_free else 0.0), (dh0 * p_obs / a_obs if a_obs else 0.0), dirichlet


def random_map(rng, n, blobs=6):
    occ = np.zeros((n, n), dtype=bool)
    for _ in range(blobs):
        cx, cy = rng.integers(0, n, size=2)
        wx, wy = rng.integers(1, max(2, n // 6), size=2)
        occ[max(cy - wy, 0):cy + wy, max(cx - wx, 0):cx + wx] = True
    return occ


def make(n=32, K=4, footprint=None, device=TEST_DEVICE, **cfg):
    mc = ls.MapConfig(size_cells=(n, n), resolution=RES)
    return ls.PoissonSafetyFunction(mc, footprint or ls.Footprint.circle(0.0), ls.PoissonConfig(num_theta=K, **cfg),
                                    device=device)


# ---------------------------------------------------------------------------------------------- spsolve
@pytest.mark.parametrize("solver", ["multigrid", "sor"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_spsolve_on_random_maps(device, solver, seed):
    rng = np.random.default_rng(seed)
    occ = random_map(rng, 32)
    forcing = "flux" if seed != 1 else "constant"
    border = "neumann" if seed == 2 else "dirichlet"
    psf = make(32, 4, ls.Footprint.box(0.20, 0.10), device, solver=solver, forcing=forcing, border=border,
               forcing_value=-3.0)
    field = psf.solve(occ, (0.3, -0.2), t=0.0)
    assert field.diagnostics.converged and field.diagnostics.residual <= 1e-6
    phi = field.clearance.numpy().copy()
    h = field.values.numpy().copy()
    for k in range(4):
        if forcing == "flux":
            f_free, f_obs, dirichlet = reference_flux_forcing(phi[k], border == "dirichlet")
        else:
            f_free, f_obs = -3.0, 3.0
            dirichlet = border == "dirichlet" or np.all(phi[k] > 0) or np.all(phi[k] <= 0)
        A, b = reference_system(phi[k], f_free, f_obs, dirichlet)
        ref = spla.spsolve(A.tocsc(), b).reshape(phi[k].shape)
        err = np.linalg.norm(h[k] - ref) / np.linalg.norm(ref)
        assert err <= 1e-4, (k, err)


@pytest.mark.parametrize("seed", [0, 2])
def test_gcr_matches_spsolve(device, seed):
    """acceleration="gcr" solves the same system as the plain V-cycles of test_matches_spsolve_on_random_maps."""
    rng = np.random.default_rng(seed)
    occ = random_map(rng, 32)
    border = "neumann" if seed == 2 else "dirichlet"
    psf = make(32, 4, ls.Footprint.box(0.20, 0.10), device, acceleration="gcr", border=border)
    field = psf.solve(occ, (0.3, -0.2), t=0.0)
    assert field.diagnostics.converged and field.diagnostics.residual <= 1e-6
    phi, h = field.clearance.numpy().copy(), field.values.numpy().copy()
    for k in range(4):
        f_free, f_obs, dirichlet = reference_flux_forcing(phi[k], border == "dirichlet")
        A, b = reference_system(phi[k], f_free, f_obs, dirichlet)
        ref = spla.spsolve(A.tocsc(), b).reshape(phi[k].shape)
        assert np.linalg.norm(h[k] - ref) / np.linalg.norm(ref) <= 1e-4, k


def crowded_map(n=128, seed=2):
    """A map on which plain V-cycles are slow (29 cycles at 128 x 128 with the Go2 footprint)."""
    return random_map(np.random.default_rng(seed), n)


def test_gcr_needs_fewer_vcycles_than_plain_multigrid_for_the_same_answer(device):
    """With V(2,2) V-cycles on every level (under V(1,1) everywhere both took 7 V-cycles on this map, measured on an
    H200): GCR's V-cycles are fewer, and its h the same."""
    occ = crowded_map()
    fields = {}
    for acc in ("gcr", "none"):
        fields[acc] = make(128, 2, ls.Footprint.go2(), device, acceleration=acc, pre_smooth=2,
                           post_smooth=2).solve(occ, (0.0, 0.0))
        assert fields[acc].converged and not fields[acc].diagnostics.fallback
    assert fields["gcr"].diagnostics.cycles < fields["none"].diagnostics.cycles
    h, hr = fields["gcr"].values.numpy().copy(), fields["none"].values.numpy().copy()
    assert np.linalg.norm(h - hr) / np.linalg.norm(hr) < 1e-4
    phi = fields["gcr"].clearance.numpy().copy()
    A, b = reference_system(phi[1], *reference_flux_forcing(phi[1])[:2])
    ref = spla.spsolve(A.tocsc(), b).reshape(phi[1].shape)
    assert np.linalg.norm(h[1] - ref) / np.linalg.norm(ref) <= 1e-4


@pytest.mark.parametrize("acceleration,tiles", [("gcr", False), ("gcr", True), ("none", False)])
def test_worlds_stop_separately_and_converged_worlds_are_untouched(device, acceleration, tiles, monkeypatch):
    """World 0 (crowded) and world 1 (empty) need different iteration counts: each world's answer equals its own
    single-world solve, i.e. the world that met the tolerance first was left alone from then on. In the second frame world 0 sees
    the same map again (its warm start is already converged: not one iteration may touch it) and world 1 a
    changed map. ``tiles``: through the tile smoother (opt-in on CUDA), forced on whatever the device."""
    import layered_safety.poisson as P

    if tiles:
        monkeypatch.setattr(P, "_TILE_SMOOTHER", "always")
    n = 128
    mc = ls.MapConfig(size_cells=(n, n), resolution=RES)
    cfg = ls.PoissonConfig(num_theta=2, acceleration=acceleration)
    maps = np.stack([crowded_map(n, 2), np.zeros((n, n))]).astype(np.float32)
    batch = ls.PoissonSafetyFunction(mc, ls.Footprint.go2(), cfg, device=device, nworld=2)
    f0 = batch.update_batch(maps, [[0, 0], [0, 0]], 0.0)
    singles = []
    for w in range(2):
        single = ls.PoissonSafetyFunction(mc, ls.Footprint.go2(), cfg, device=device)
        singles.append(single.solve(maps[w] > 0.5, (0.0, 0.0)))
        np.testing.assert_allclose(f0[w].values.numpy().copy(), singles[w].values.numpy().copy(), rtol=1e-12, atol=1e-15)
        assert f0[w].converged
    assert singles[0].diagnostics.cycles != singles[1].diagnostics.cycles  # one world stopped before the other
    h0 = f0[0].values.numpy().copy()
    maps2 = maps.copy()
    maps2[1, 40:44, 10:20] = 1.0
    f1 = batch.update_batch(maps2, [[0, 0], [0, 0]], 0.1)
    # Untouched: only the warm start's rescaling by f_new / f_old (= 1 up to rounding) may move it; one iteration
    # would move it by about the tolerance.
    np.testing.assert_allclose(f1[0].values.numpy(), h0, rtol=1e-13, atol=1e-16)
    assert f1[0].converged and f1[1].converged and f1[0].diagnostics.cycles >= 1
    phi = f1[1].clearance.numpy().copy()
    h1 = f1[1].values.numpy().copy()
    for k in range(2):
        A, b = reference_system(phi[k], *reference_flux_forcing(phi[k])[:2])
        ref = spla.spsolve(A.tocsc(), b).reshape(n, n)
        assert np.linalg.norm(h1[k] - ref) / np.linalg.norm(ref) <= 1e-4, k


# ---------------------------------------------------------------------------------------------- manufactured
@pytest.mark.parametrize("solver", ["multigrid", "sor"])
def test_manufactured_free_disk_is_second_order(device, solver):
    """Free disk of radius R, constant forcing f, point robot: h = -f (R^2 - r^2) / 4."""
    f, R, L = -4.0, 0.4, 1.0
    sizes = np.array([32, 64, 128, 256])
    err_max, err_rms = [], []
    for n in sizes:
        res = L / n
        mc = ls.MapConfig(size_cells=(n, n), resolution=res)
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.circle(0.0), ls.PoissonConfig(
            num_theta=1, forcing="constant", forcing_value=f, solver=solver, tolerance=1e-11), device=device)
        xs = (np.arange(n) + 0.5) * res - L / 2
        r = np.hypot(xs[None, :], xs[:, None])
        field = psf.solve_clearance(R - r, (-L / 2, -L / 2), res)
        assert field.converged
        h = field.values.numpy().copy()[0]
        free = r < R
        e = np.abs(h - (-f * (R ** 2 - r ** 2) / 4))[free]
        err_max.append(e.max())
        err_rms.append(np.sqrt(np.mean(e ** 2)))
    # Least-squares slopes of log(error) against log(1/n): 2 for second order (the boundary position
    # error of the linear zero crossing fluctuates with the grid, so single ratios scatter around 2).
    slope_max = -np.polyfit(np.log(sizes), np.log(err_max), 1)[0]
    slope_rms = -np.polyfit(np.log(sizes), np.log(err_rms), 1)[0]
    assert slope_rms > 1.8 and slope_max > 1.6, (err_max, err_rms, slope_max, slope_rms)
    assert err_max[-1] < 5e-6


# ---------------------------------------------------------------------------------------------- geometry
@pytest.mark.parametrize("fp", [ls.Footprint.box(0.16, 0.08, margin=0.01), ls.Footprint.circle(0.05),
                                ls.Footprint.polygon([(0.12, 0.0), (0.0, 0.03), (-0.08, 0.06), (-0.05, 0.0),
                                                      (-0.08, -0.06), (0.0, -0.03)]),
                                ls.Footprint.ellipse(0.2, 0.1, margin=0.06)])
def test_lifting_matches_brute_force_min_over_occupied_cells(fp):
    """phi <= 0 exactly where the rotated footprint overlaps the disc of any occupied cell; outside the
    occupied set, phi is the min over the boundary cells of the occupied set (clamped)."""
    rng = np.random.default_rng(3)
    n = 24
    occ = random_map(rng, n, blobs=4)
    psf = make(n, 6, fp, theta_period=2 * math.pi)
    field = psf.solve(occ, (0.0, 0.0))
    phi = field.clearance.numpy().copy()
    pad = np.pad(occ, 1, constant_values=False)
    boundary = occ & ~(pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:])
    boundary |= occ & np.pad(np.zeros((n - 2, n - 2), dtype=bool), 1, constant_values=True)
    p_all = (np.argwhere(occ)[:, ::-1] + 0.5) * RES
    p_bnd = (np.argwhere(boundary)[:, ::-1] + 0.5) * RES
    clamp = psf.config.clamp_cells * RES
    checked = 0
    for k, th in enumerate(field.thetas):
        c, s = math.cos(th), math.sin(th)
        rot = np.array([[c, -s], [s, c]])  # row vectors: q @ rot = R^T q
        for iy in range(n):
            for ix in range(n):
                centre = (np.array([ix, iy]) + 0.5) * RES
                full = np.min(fp.signed_distance((p_all - centre) @ rot)) - RES / math.sqrt(2)
                if abs(full) > 1e-5:
                    assert (phi[k, iy, ix] <= 0) == (full <= 0), (k, iy, ix)
                if not occ[iy, ix]:
                    ref = np.min(fp.signed_distance((p_bnd - centre) @ rot)) - RES / math.sqrt(2)
                    assert phi[k, iy, ix] == pytest.approx(np.clip(ref, -clamp, clamp), abs=1e-5), (k, iy, ix)
                    checked += 1
                else:
                    assert phi[k, iy, ix] <= -RES / math.sqrt(2) + 1e-7
    assert checked > 1000


def test_single_cell_box_footprint_zero_set_is_the_rotated_box():
    n = 48
    occ = np.zeros((n, n), dtype=bool)
    occ[24, 24] = True
    fp = ls.Footprint.box(0.40, 0.14)
    psf = make(n, 8, fp)
    assert psf.period == pytest.approx(math.pi)
    field = psf.solve(occ, (0.0, 0.0))
    h = field.values.numpy().copy()
    p = np.array([24.5, 24.5]) * RES
    xs = (np.arange(n) + 0.5) * RES
    cx, cy = np.meshgrid(xs, xs)
    q = np.stack([p[0] - cx.ravel(), p[1] - cy.ravel()], axis=1)
    for k, th in enumerate(field.thetas):
        c, s = math.cos(th), math.sin(th)
        sd = fp.signed_distance(q @ np.array([[c, -s], [s, c]])).reshape(n, n)
        assert np.all(h[k][sd < -1.0 * RES] < 0), k
        assert np.all(h[k][sd > 1.5 * RES] > 0), k
        # Exactly: the robot at c overlaps the occupied cell's circumscribed disc.
        lifted = sd < RES / math.sqrt(2)
        tie = np.abs(sd - RES / math.sqrt(2)) < 1e-5
        assert np.array_equal((h[k] <= 0)[~tie], lifted[~tie]), k


def test_circle_footprint_gives_the_same_field_in_every_slice():
    occ = random_map(np.random.default_rng(4), 32)
    field = make(32, 6, ls.Footprint.circle(0.1)).solve(occ, (0.0, 0.0))
    phi = field.clearance.numpy().copy()
    h = field.values.numpy().copy()
    for k in range(1, 6):
        np.testing.assert_allclose(phi[k], phi[0], atol=1e-6)
        np.testing.assert_allclose(h[k], h[0], atol=1e-6)


def test_signs_and_boundary_value(device):
    for seed in (5, 6):
        occ = random_map(np.random.default_rng(seed), 40)
        field = make(40, 4, ls.Footprint.go2(), device).solve(occ, (0.0, 0.0))
        phi = field.clearance.numpy().copy()
        h = field.values.numpy().copy()
        assert np.all(h[phi > 0] > 0)
        assert np.all(h[phi <= 0] <= 0)
        assert np.any(h < 0)
        # Along a sign change, the interpolated h at the zero crossing of phi is close to 0.
        ky, iy, ix = np.argwhere((phi[:, :, :-1] > 0) & (phi[:, :, 1:] <= 0))[0]
        s = phi[ky, iy, ix] / (phi[ky, iy, ix] - phi[ky, iy, ix + 1])
        xs, ys = field.cell_centers()
        val = field.value([[xs[ix] + s * RES, ys[iy], field.thetas[ky]]])[0]
        assert abs(val) < 0.25 * RES


def test_flux_forcing_gives_unit_slope_near_a_wall():
    """A long straight wall: |grad h| ~ dh0 at the wall (the mean outward flux is dh0)."""
    n = 64
    occ = np.zeros((n, n), dtype=bool)
    occ[:, 40:] = True
    field = make(n, 1, border="neumann").solve(occ, (0.0, 0.0))
    xs, ys = field.cell_centers()
    g = field.gradient([[xs[39] - 0.3 * RES, ys[32], 0.0]])[0]
    assert -1.3 < g[0] < -0.7


# ---------------------------------------------------------------------------------------------- time
def test_dhdt_of_a_translating_obstacle(device):
    n, v, dt = 48, 0.5, 0.05
    psf = make(n, 4, ls.Footprint.circle(0.05), device, forcing="constant")
    f0 = psf.solve_discs([[0.7, 0.8]], [0.12], (0.0, 0.0), t=0.0)
    h0 = f0.values.numpy().copy()
    f1 = psf.solve_discs([[0.7 + v * dt, 0.8]], [0.12], (0.0, 0.0), t=dt)
    np.testing.assert_allclose(f1.dhdt_grid.numpy().copy(), (f1.values.numpy().copy() - h0) / dt, rtol=1e-9, atol=1e-9)
    ahead = np.array([[0.7 + v * dt + 0.25, 0.8, 0.0]])
    behind = np.array([[0.7 + v * dt - 0.25, 0.8, 0.0]])
    s_ahead, s_behind = f1.evaluate(ahead), f1.evaluate(behind)
    assert s_ahead.dhdt[0] < 0 < s_behind.dhdt[0]
    # Near the obstacle the field moves with it: dh/dt ~ -v dh/dx.
    for s in (s_ahead, s_behind):
        assert s.dhdt[0] == pytest.approx(-v * s.grad[0, 0], rel=0.3)
    # First-order extrapolation in time.
    later = f1.evaluate(ahead, t=dt + 0.1)
    assert later.h[0] == pytest.approx(s_ahead.h[0] + 0.1 * s_ahead.dhdt[0], abs=1e-9)


def test_first_frame_dhdt_is_zero_and_low_pass():
    occ = random_map(np.random.default_rng(7), 32)
    psf = make(32, 2, dhdt_time_constant=0.2)
    f0 = psf.solve(occ, (0.0, 0.0), t=0.0)
    assert np.all(f0.dhdt_grid.numpy().copy() == 0)
    h0 = f0.values.numpy().copy()
    occ2 = np.roll(occ, 2, axis=1)
    f1 = psf.solve(occ2, (0.0, 0.0), t=0.1)
    raw = (f1.values.numpy().copy() - h0) / 0.1
    alpha = 1 - math.exp(-0.1 / 0.2)
    np.testing.assert_allclose(f1.dhdt_grid.numpy().copy(), alpha * raw, rtol=1e-7, atol=1e-9)


def test_rolling_window_shift_uses_the_same_world_cells():
    n = 32
    world = random_map(np.random.default_rng(8), 64)
    psf = make(n, 2)
    f0 = psf.solve(world[10:10 + n, 10:10 + n], (10 * RES, 10 * RES), t=0.0)
    h0 = f0.values.numpy().copy()
    dx, dy = 3, -2
    f1 = psf.solve(world[10 + dy:10 + dy + n, 10 + dx:10 + dx + n], ((10 + dx) * RES, (10 + dy) * RES), t=0.5)
    h1 = f1.values.numpy().copy()
    ref = np.zeros_like(h1)
    for iy in range(n):
        for ix in range(n):
            sy, sx = iy + dy, ix + dx
            if 0 <= sy < n and 0 <= sx < n:
                ref[:, iy, ix] = (h1[:, iy, ix] - h0[:, sy, sx]) / 0.5
    np.testing.assert_allclose(f1.dhdt_grid.numpy().copy(), ref, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("solver", ["multigrid", "sor"])
def test_warm_start_needs_fewer_sweeps_for_the_same_answer(device, solver):
    rng = np.random.default_rng(9)
    occ = random_map(rng, 48)
    occ2 = occ.copy()
    occ2[30:33, 10:12] = True  # a small obstacle appears: most of the field stays as it was
    # Multigrid: a tight tolerance, where the warm start's head start shows as whole V-cycles (at 1e-6 the cold
    # full-multigrid start can reach the tolerance in as many cycles as the warm frame).
    cfg = {"solver": solver, **({"tolerance": 1e-10} if solver == "multigrid" else {})}
    warm = make(48, 4, ls.Footprint.go2(), device, **cfg)
    warm.solve(occ, (0.0, 0.0), t=0.0)
    fw = warm.solve(occ2, (0.0, 0.0), t=0.1)
    cold = make(48, 4, ls.Footprint.go2(), device, **cfg)
    fc = cold.solve(occ2, (0.0, 0.0), t=0.1)
    assert fw.converged and fc.converged
    assert fw.diagnostics.sweeps < fc.diagnostics.sweeps
    hw, hc = fw.values.numpy().copy(), fc.values.numpy().copy()
    assert np.linalg.norm(hw - hc) / np.linalg.norm(hc) < 1e-4


def test_multigrid_beats_sor_in_sweeps():
    occ = random_map(np.random.default_rng(10), 64)
    mg = make(64, 2, solver="multigrid").solve(occ, (0.0, 0.0))
    sor = make(64, 2, solver="sor").solve(occ, (0.0, 0.0))
    assert mg.converged and sor.converged and not mg.diagnostics.fallback
    assert mg.diagnostics.sweeps < sor.diagnostics.sweeps / 3


def test_not_converged_is_reported():
    occ = random_map(np.random.default_rng(11), 32)
    field = make(32, 2, solver="sor", max_sweeps=20, check_every=10).solve(occ, (0.0, 0.0))
    d = field.diagnostics
    assert not d.converged and not field.converged and d.residual > 1e-6 and d.sweeps == 20


# ---------------------------------------------------------------------------------------------- batching / API
def test_batched_worlds_match_single_world_solves():
    rng = np.random.default_rng(12)
    maps = np.stack([random_map(rng, 32) for _ in range(3)]).astype(np.float32)
    mc = ls.MapConfig(size_cells=(32, 32), resolution=RES)
    cfg = ls.PoissonConfig(num_theta=2)
    batch = ls.PoissonSafetyFunction(mc, ls.Footprint.go2(), cfg, device=TEST_DEVICE, nworld=3)
    fields = batch.update_batch(maps, [[0, 0], [5, 5], [-3, 2]], 0.0)
    for w in range(3):
        single = ls.PoissonSafetyFunction(mc, ls.Footprint.go2(), cfg, device=TEST_DEVICE)
        ref = single.solve(maps[w] > 0.5, (0.0, 0.0))
        np.testing.assert_allclose(fields[w].values.numpy().copy(), ref.values.numpy().copy(), rtol=1e-4, atol=1e-6)
        assert fields[w].converged


def test_update_from_the_occupancy_mapper():
    from layered_safety.synthetic import Cylinder, Scene, scan
    mc = ls.MapConfig(size_cells=(40, 40))
    mapper = ls.OccupancyMapper(mc, device=TEST_DEVICE)
    psf = ls.PoissonSafetyFunction(mc, ls.Footprint.go2(), ls.PoissonConfig(num_theta=4), device=TEST_DEVICE)
    rng = np.random.default_rng(0)
    scene = Scene(cylinders=(Cylinder((0.4, 0.2), 0.08, 1.0),))
    for k in range(3):
        m = mapper.update(scan(scene, (0.0, 0.0, 0.3), 0.0, rng=rng), (0.0, 0.0, 0.3, 0.0), 0.1 * (k + 1))
        field = psf.update(m)
    assert field.t == pytest.approx(m.t) and field.origin == pytest.approx(m.origin)
    assert field.converged
    occ = m.occupancy.numpy() > 0.5
    if occ.any():
        assert np.all(field.values.numpy().copy()[:, occ] <= 0)


def test_stale_field_raises_and_copy_survives():
    occ = random_map(np.random.default_rng(13), 32)
    psf = make(32, 2)
    f0 = psf.solve(occ, (0.0, 0.0), t=0.0)
    keep = f0.copy()
    before = keep.value([[0.5, 0.5, 0.0]])
    psf.solve(np.zeros_like(occ), (0.0, 0.0), t=1.0)
    with pytest.raises(SolverError):
        f0.value([[0.5, 0.5, 0.0]])
    np.testing.assert_array_equal(keep.value([[0.5, 0.5, 0.0]]), before)


# ---------------------------------------------------------------------------------------------- bad input
def test_bad_input():
    psf = make(32, 2)
    good = np.zeros((32, 32), dtype=bool)
    with pytest.raises(InputShapeError):
        psf.solve(np.zeros((31, 32)), (0.0, 0.0))
    with pytest.raises(InputShapeError):
        psf.solve(good, (np.nan, 0.0))
    with pytest.raises(InputShapeError):
        psf.solve(good, (0.0, 0.0), resolution=0.05)
    with pytest.raises(InputShapeError):
        psf.solve(np.full((32, 32), np.nan), (0.0, 0.0))
    with pytest.raises(InputShapeError):
        psf.solve_clearance(np.full((32, 32), np.inf), (0.0, 0.0))
    with pytest.raises(InputShapeError):
        psf.solve_discs([[0.0, 0.0]], [-1.0], (0.0, 0.0))
    with pytest.raises(TimestampError):
        psf.solve(good, (0.0, 0.0), t=np.inf)
    f = psf.solve(good, (0.0, 0.0), t=1.0)
    with pytest.raises(TimestampError):
        psf.solve(good, (0.0, 0.0), t=1.0)
    f.value([[0.5, 0.5, 0.0]])  # the rejected frame left the state untouched
    assert psf.solve(good, (0.0, 0.0), t=1.5).converged
    with pytest.raises(InputShapeError):
        ls.PoissonSafetyFunction(ls.MapConfig(size_cells=(32, 32)), ls.Footprint.go2(), device=TEST_DEVICE,
                                 nworld=2).solve(good, (0, 0))
    with pytest.raises(ConfigError):
        ls.PoissonSafetyFunction(ls.MapConfig(), "box", device=TEST_DEVICE)


@pytest.mark.parametrize("bad", [dict(num_theta=0), dict(theta_period=1.0), dict(forcing="x"), dict(dh0=0),
                                 dict(forcing_value=1.0), dict(border="open"), dict(tolerance=0),
                                 dict(max_sweeps=0), dict(omega=2.0), dict(dhdt_time_constant=-1.0),
                                 dict(solver="cg"), dict(gradient_stencil=0), dict(acceleration="bicgstab"),
                                 dict(pre_smooth=-1), dict(post_smooth=1.5), dict(pre_smooth=0, post_smooth=0),
                                 dict(coarse_pre_smooth=-1), dict(coarse_post_smooth=0.5),
                                 dict(coarse_pre_smooth=0, coarse_post_smooth=0)])
def test_config_validation(bad):
    with pytest.raises(ConfigError):
        ls.PoissonConfig(**bad)


def test_multigrid_falls_back_to_sor_and_says_so():
    occ = random_map(np.random.default_rng(14), 32)
    psf = make(32, 2)
    psf._slow_ratio = 0.0  # every V-cycle counts as slow: the fallback path
    field = psf.solve(occ, (0.0, 0.0))
    d = field.diagnostics
    # within three V-cycles of the loop (the full-multigrid start counts as one more): every cycle counts as slow
    # here while the residual falls fast, so the first check skips one cycle's check
    assert d.fallback and d.converged and d.cycles <= 4
    ref = make(32, 2, solver="sor").solve(occ, (0.0, 0.0))
    h, hr = field.values.numpy().copy(), ref.values.numpy().copy()
    assert np.linalg.norm(h - hr) / np.linalg.norm(hr) < 1e-4


def test_neumann_border_without_obstacles_falls_back_to_dirichlet():
    field = make(32, 2, border="neumann").solve(np.zeros((32, 32), dtype=bool), (0.0, 0.0))
    assert field.converged
    h = field.values.numpy()
    assert np.all(h > 0) and h[0, 16, 16] > h[0, 16, 1]


def test_nan_occupancy_in_a_warp_array_counts_as_occupied():
    import warp as wp
    occ = np.zeros((32, 32), dtype=np.float32)
    occ[10, 12] = np.nan
    field = make(32, 2).solve(wp.array(occ, dtype=float, device=TEST_DEVICE), (0.0, 0.0))
    assert np.all(field.values.numpy()[:, 10, 12] <= 0)
    assert np.all(field.values.numpy()[:, 20, 20] > 0)


@pytest.mark.parametrize("size", [(30, 22), (21, 17)])
def test_uneven_and_odd_grids(size):
    """Non-square grids, and grids that cannot be coarsened (multigrid is then SOR on one level)."""
    nx, ny = size
    occ = random_map(np.random.default_rng(15), max(nx, ny))[:ny, :nx]
    mc = ls.MapConfig(size_cells=(nx, ny), resolution=RES)
    psf = ls.PoissonSafetyFunction(mc, ls.Footprint.circle(0.05), ls.PoissonConfig(num_theta=2), device=TEST_DEVICE)
    field = psf.solve(occ, (0.0, 0.0))
    assert field.converged and field.values.shape == (2, ny, nx)
    assert psf.num_levels == (2 if nx % 2 == 0 and ny % 2 == 0 else 1)
    if psf.num_levels == 1:
        assert field.diagnostics.sweeps >= 2 * max(nx, ny)
    phi = field.clearance.numpy().copy()
    A, b = reference_system(phi[0], *reference_flux_forcing(phi[0])[:2])
    ref = spla.spsolve(A.tocsc(), b).reshape(ny, nx)
    h = field.values.numpy()[0]
    assert np.linalg.norm(h - ref) / np.linalg.norm(ref) <= 1e-4


# ---------------------------------------------------------------------------------------------- solver paths
def _solved(device, n=(76, 52), K=3, seed=21):
    """A solver with a real clearance and right-hand side on every level (one solve of a random map)."""
    nx, ny = n
    occ = random_map(np.random.default_rng(seed), max(nx, ny))[:ny, :nx]
    mc = ls.MapConfig(size_cells=(nx, ny), resolution=RES)
    psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=K), device=device)
    psf.solve(occ, (0.0, 0.0))
    psf._active.fill_(1)
    return psf


@pytest.mark.parametrize("cfg", [{}, {"acceleration": "gcr"}, {"solver": "sor"},
                                 {"max_cycles": 2, "tolerance": 1e-13}, {"solver": "sor", "max_sweeps": 40}])
def test_several_cycles_per_check_give_the_same_solve(device, monkeypatch, cfg):
    """``_CYCLES_PER_CHECK`` > 1 (several V-cycles a loop iteration): the same h, V-cycles, sweeps and residual as
    one a check, also where the loop stops at its cycle or sweep cap before convergence (the cycles after the
    loop's end change nothing: the check is then a no-op, and it leaves every world inactive)."""
    import layered_safety.poisson as P

    runs = []
    for chunk in (1, 3):
        monkeypatch.setattr(P, "_CYCLES_PER_CHECK", chunk)
        mc = ls.MapConfig(size_cells=(64, 48), resolution=RES)
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=2, **cfg),
                                       device=device, nworld=2)
        rng = np.random.default_rng(5)
        maps = np.stack([random_map(rng, 64, blobs=3 + 5 * w)[:48, :64] for w in range(2)]).astype(np.float32)
        fields = psf.update_batch(maps, np.zeros((2, 2)), 0.0)
        runs.append([(f.values.numpy().copy(), f.diagnostics.cycles, f.diagnostics.sweeps, f.converged,
                      f.diagnostics.residual) for f in fields])
    capped = "max_cycles" in cfg or "max_sweeps" in cfg
    for a, b in zip(*runs):
        assert a[1:4] == b[1:4] and a[3] == (not capped)
        # GCR's dot products on CUDA are float sums whose order is not fixed: equal to rounding there.
        exact = "acceleration" not in cfg
        assert a[4] == b[4] if exact else abs(a[4] - b[4]) <= 1e-9 * a[4]
        if exact:
            np.testing.assert_array_equal(a[0], b[0])
        else:
            np.testing.assert_allclose(a[0], b[0], rtol=0, atol=1e-10 * np.abs(a[0]).max())


from layered_safety.bench import _assemble, timed_launches  # noqa: E402  (_assemble: the scaled system in plain Python)


def _moving_maps(n=96, frames=4, seed=3):
    """A crowded map whose obstacles move a cell a frame (warm starts that are a few percent off)."""
    occ = random_map(np.random.default_rng(seed), n)
    return [np.roll(occ, (f, -f), axis=(0, 1)) for f in range(frames)]


@pytest.mark.parametrize("nworld", [1, 2])
def test_skipped_checks_give_the_same_solves_with_fewer_checks(device, nworld):
    """``max_skipped_checks``: the V-cycles whose residual norms and check are skipped are the same V-cycles, so
    over warm frames of moving obstacles the solves give the same h (bit for bit), cycles, sweeps and residual as
    checking after every V-cycle, with fewer checks; the h returned meets the tolerance (its residual recomputed
    here with ``bench._assemble``'s matrix). Two worlds (one empty, which converges first): each world's checks follow its
    own rate, so it stops where it stops alone."""
    maps = _moving_maps()
    mc = ls.MapConfig(size_cells=(96, 96), resolution=RES)
    runs = {}
    for skip in (0, 8):
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.go2(), ls.PoissonConfig(num_theta=2, max_skipped_checks=skip),
                                       device=device, nworld=nworld)
        out = []
        for f, occ in enumerate(maps):
            batch = np.stack([occ, np.zeros_like(occ)][:nworld]).astype(np.float32)
            fields = psf.update_batch(batch, np.zeros((nworld, 2)), 0.1 * f)
            phi, u, rhs = (a.numpy() for a in (psf._phi, psf._u, psf._levels[0].rhs))  # the solver's own system
            out.append([(fl.values.numpy().copy(), fl.diagnostics, (phi[w], u[w], rhs[w]))
                        for w, fl in enumerate(fields)])
        runs[skip] = out
    checks = {0: 0, 8: 0}
    for f in range(len(maps)):
        for w in range(nworld):
            (h0, d0, _), (h8, d8, (phi, u, rhs)) = runs[0][f][w], runs[8][f][w]
            assert d0.converged and d8.converged and not d8.fallback
            assert (d0.cycles, d0.sweeps, d0.residual) == (d8.cycles, d8.sweeps, d8.residual)
            np.testing.assert_array_equal(h0, h8)
            assert d0.checks == d0.cycles - (f == 0) and d8.checks <= d0.checks  # frame 0: the cold start's cycle
            checks[0] += d0.checks
            checks[8] += d8.checks
            if w == 0:
                r2 = b2 = 0.0
                for k in range(2):
                    A = _assemble(phi[k], 1, 1e-3).tocsr()  # the solver's scaled rows, assembled in Python
                    b = rhs[k].ravel()
                    r2 += float(np.sum((b - A @ u[k].ravel()) ** 2))
                    b2 += float(np.sum(b ** 2))
                # float64 cut fractions here, float32 in the solver: equal to the tolerance's order
                assert math.sqrt(r2 / b2) <= 2e-6
    assert checks[8] <= 0.75 * checks[0], checks


def test_skipped_checks_stop_at_the_cycle_cap(device):
    """A solve that cannot reach its tolerance skips checks but still stops exactly at ``max_cycles`` (never a
    skipped V-cycle at the cap), not converged."""
    occ = _moving_maps(frames=1)[0]
    f = make(96, 2, ls.Footprint.go2(), device, max_cycles=7, tolerance=1e-14).solve(occ, (0.0, 0.0))
    d = f.diagnostics
    assert d.cycles == 7 and not d.converged and d.residual > 1e-14 and d.checks < 7


def test_a_stale_skip_count_never_skips_the_initial_residual(device):
    """The initial residual is never skipped: a skip count left over (an interrupted solve) cannot make a frame
    look converged without its V-cycles."""
    maps = _moving_maps(frames=2)
    ref = make(96, 2, ls.Footprint.go2(), device)
    psf = make(96, 2, ls.Footprint.go2(), device)
    for f, occ in enumerate(maps):
        r = ref.solve(occ, (0.0, 0.0), t=0.1 * f)
        psf._skip.fill_(5)
        g = psf.solve(occ, (0.0, 0.0), t=0.1 * f)
        assert g.converged and g.diagnostics.cycles == r.diagnostics.cycles > 0
        np.testing.assert_array_equal(g.values.numpy(), r.values.numpy())


def test_smoothing_sweeps_left_to_the_device_are_fixed_by_the_solver(device, monkeypatch):
    """Smoothing counts left None (the default) are filled in as the solver's own config (the caller's is left as it
    was): V(1,2) on the finest level (V(1,1) beyond ``POST_SMOOTH_TWO_MAX_CELLS`` cells of all worlds and slices) and
    V(2,2) below it on both devices unless the finest level's were given; a value given is kept, also beside a
    None."""
    cfg = ls.PoissonConfig(num_theta=2)
    assert cfg.pre_smooth is None and cfg.post_smooth is None and cfg.coarse_pre_smooth is None
    counts = lambda c: (c.pre_smooth, c.post_smooth, c.coarse_pre_smooth, c.coarse_post_smooth)  # noqa: E731
    for is_cuda in (True, False):
        assert counts(cfg.smoothing_for(is_cuda)) == (1, 2, 2, 2)
        # a count given for the finest level serves the levels below it too, one left None takes 2 there
        assert counts(ls.PoissonConfig(pre_smooth=0).smoothing_for(is_cuda)) == (0, 2, 0, 2)
        assert counts(ls.PoissonConfig(post_smooth=1).smoothing_for(is_cuda)) == (1, 1, 2, 1)
    assert counts(ls.PoissonConfig(pre_smooth=3, post_smooth=3).smoothing_for(False)) == (3, 3, 3, 3)
    coarse = ls.PoissonConfig(pre_smooth=1, post_smooth=0, coarse_post_smooth=3).smoothing_for(True)
    assert counts(coarse) == (1, 0, 1, 3)
    with pytest.raises(ConfigError):  # the coarse levels' sweeps as filled in must not be zero
        ls.PoissonConfig(pre_smooth=0, post_smooth=1, coarse_post_smooth=0).smoothing_for(True)
    # the finest level's second post-smoothing sweep only up to POST_SMOOTH_TWO_MAX_CELLS cells in all
    limit = ls.config.POST_SMOOTH_TWO_MAX_CELLS
    assert counts(cfg.smoothing_for(True, limit)) == (1, 2, 2, 2)
    assert counts(cfg.smoothing_for(True, limit + 1)) == (1, 1, 2, 2)
    assert counts(ls.PoissonConfig(post_smooth=3).smoothing_for(False, limit + 1)) == (1, 3, 2, 3)
    monkeypatch.setattr(ls.config, "POST_SMOOTH_TWO_MAX_CELLS", 32 * 32 * 2)  # one world of 32 x 32 x 2: 2048 cells
    assert counts(make(32, 2, device=device).config) == (1, 2, 2, 2)
    two = ls.PoissonSafetyFunction(ls.MapConfig(size_cells=(32, 32), resolution=RES), ls.Footprint.circle(0.0),
                                   ls.PoissonConfig(num_theta=2), device=device, nworld=2)
    assert counts(two.config) == (1, 1, 2, 2)
    monkeypatch.undo()
    psf = make(32, 2, device=device)
    assert counts(psf.config) == (1, 2, 2, 2)
    field = psf.solve(random_map(np.random.default_rng(3), 32), (0.0, 0.0))
    # Each V-cycle (the full-multigrid start counts as one) adds its finest level's pre + post sweeps.
    d = field.diagnostics
    assert field.converged and d.cycles > 1 and d.sweeps == d.cycles * 3


def test_max_skipped_checks_is_validated():
    with pytest.raises(ConfigError):
        ls.PoissonConfig(max_skipped_checks=-1)
    with pytest.raises(ConfigError):
        ls.PoissonConfig(max_skipped_checks=1.5)
    assert ls.PoissonConfig(max_skipped_checks=0).max_skipped_checks == 0


def test_cell_kernels_match_the_row_kernels(device):
    """The per-cell CUDA forms (``sweep``, ``restrict_residual``, ``prolong_add``) against the row forms the CPU
    runs (``sweep_slices``, ``restrict_residual_rows``, ``prolong_add_rows``, the plain-cell mask left at 0 so that
    every cell takes the general row) on every level, on whichever device the test runs: the cell forms run only on
    CUDA inside the solver, so this is where the CPU checks them."""
    import warp as wp

    from layered_safety.kernels import poisson as kpois

    psf = _solved(device)
    n, K = psf.nworld, psf.config.num_theta
    s_min = wp.float64(psf.config.min_fraction)
    rng = np.random.default_rng(3)
    for lev, coarse in zip(psf._levels[:-1], psf._levels[1:]):
        plain = wp.zeros(lev.u.shape, dtype=wp.uint8, device=device)  # no plain-cell shortcut
        u0 = rng.normal(size=lev.u.shape)
        args = [s_min, lev.phi, *psf._arms(lev)]
        out = []
        for cells in (True, False):
            u = wp.array(u0, dtype=wp.float64, device=device)
            rc = wp.zeros(coarse.u.shape, dtype=wp.float64, device=device)
            uc = wp.full(coarse.u.shape, 7.0, dtype=wp.float64, device=device)
            if cells:
                wp.launch(kpois.restrict_residual, dim=rc.shape, device=device,
                          inputs=[*args, u, lev.rhs, psf._dirichlet, plain], outputs=[rc, uc])
                for color in (0, 1):
                    wp.launch(kpois.sweep, dim=(n, K, lev.ny, (lev.nx + 1) // 2), device=device,
                              inputs=[color, wp.float64(1.2), *args, lev.rhs, psf._dirichlet, psf._active],
                              outputs=[u])
            else:
                wp.launch(kpois.restrict_residual_rows, dim=rc.shape[:3], device=device,
                          inputs=[*args, u, lev.rhs, psf._dirichlet, plain], outputs=[rc, uc])
                wp.launch(kpois.sweep_slices, dim=(n, K), device=device,
                          inputs=[1, wp.float64(1.2), *args, lev.rhs, psf._dirichlet, psf._active, plain],
                          outputs=[u])
            e = wp.array(rc.numpy() * 0.5, dtype=wp.float64, device=device)  # a coarse correction to prolong
            wp.launch(kpois.prolong_add if cells else kpois.prolong_add_rows,
                      dim=(n, K, lev.ny, lev.nx) if cells else (n, K, lev.ny), device=device,
                      inputs=[wp.float64(0.9), e, psf._dirichlet, psf._active], outputs=[u])
            out.append((rc.numpy(), uc.numpy(), u.numpy()))
        (rc_a, uc_a, u_a), (rc_b, uc_b, u_b) = out
        assert np.abs(rc_b).max() > 0 and not np.allclose(u_b, u0)  # a real residual and a real sweep
        assert np.allclose(rc_a, rc_b, rtol=0, atol=1e-12 * np.abs(rc_b).max())
        assert np.all(uc_a == 0) and np.all(uc_b == 0)
        assert np.allclose(u_a, u_b, rtol=0, atol=1e-12 * np.abs(u_b).max())


@pytest.mark.parametrize("dirichlet", [0, 1])
def test_prolongation_rows_are_the_cell_kernel(device, dirichlet):
    """The CPU's prolongation rows in C++ (``prolong_add_rows``: inner cells by even and odd columns, the border by the
    mirrored form) give the bits of the per-cell kernel (``prolong_add``, CUDA's) on the CPU, both borders (the
    mirror's sign), coarse grids of one to many cells a side, on a view of some slices (the rest untouched)."""
    import warp as wp

    from layered_safety.kernels import poisson as kp

    rng = np.random.default_rng(6)
    cpu = not wp.get_device(device).is_cuda
    for ncy, ncx in ((1, 1), (1, 3), (2, 1), (5, 7), (30, 30)):
        shape = (2, 3, 2 * ncy, 2 * ncx)
        e = wp.array(rng.normal(size=(2, 3, ncy, ncx)), dtype=wp.float64, device=device)
        d = wp.full((2, 3), dirichlet, dtype=int, device=device)
        active = wp.array([1, 1], dtype=int, device=device)
        u0 = rng.normal(size=shape)
        out = []
        for rows in (False, True):
            u = wp.array(u0, dtype=wp.float64, device=device)
            view = (e[:, 1:], d[:, 1:], u[:, 1:])
            wp.launch(kp.prolong_add_rows if rows else kp.prolong_add, dim=(2, 2, shape[2]) if rows else (2, 2, *shape[2:]),
                      device=device, inputs=[wp.float64(0.7), view[0], view[1], active], outputs=[view[2]])
            out.append(u.numpy())
        if cpu:  # (CUDA may contract the sums to FMAs in either form)
            np.testing.assert_array_equal(out[1], out[0])
        else:
            np.testing.assert_allclose(out[1], out[0], rtol=1e-14, atol=1e-14)
        np.testing.assert_array_equal(out[1][:, 0], u0[:, 0])
        assert not np.array_equal(out[1][:, 1:], u0[:, 1:])


def test_element_wise_kernels_with_several_cells_a_thread(device, monkeypatch):
    """The element-wise kernels (the lifting's initial clearance, the plain-cell masks, the right-hand side, the
    warm start, dh/dt, the derivative record) striding several cells a thread (``_CUDA_CELLS_PER_THREAD``; on the
    CPU, whose default is a thread a row, through CUDA's per-cell kernels with the same lanes) give the bits of a
    thread a cell: two worlds, a cold frame and a warm one whose windows moved by whole cells."""
    import warp as wp

    import layered_safety.poisson as P

    is_cuda = wp.get_device(device).is_cuda
    if not is_cuda:
        monkeypatch.setattr(P, "_CPU_ROW_KERNELS", False)
    runs = []
    for cells in (1, 3):
        monkeypatch.setattr(P, "_CUDA_CELLS_PER_THREAD", cells)
        if not is_cuda:
            monkeypatch.setattr(P.PoissonSafetyFunction, "_lanes", lambda self, nx, c=cells: -(-nx // c))
        mc = ls.MapConfig(size_cells=(50, 40), resolution=RES)
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=3), device=device,
                                       nworld=2)
        assert psf._lanes(50) == -(-50 // cells)
        rng = np.random.default_rng(4)
        maps = np.stack([random_map(rng, 50, blobs=3 + 3 * w)[:40, :50] for w in range(2)]).astype(np.float32)
        frames = []
        for t, origin in enumerate(([[0, 0], [0, 0]], [[2, 1], [-1, 3]])):
            for f in psf.update_batch(maps, origin, 0.1 * t):
                frames.append([a.numpy().copy() for a in (f.values, f.dhdt_grid, f._packed, f.clearance)])
            maps = np.roll(maps, 1, axis=2)
        runs.append(frames)
    assert np.any(runs[0][-1][1] != 0.0)  # dh/dt of the warm frame
    for fa, fb in zip(*runs):
        for a, b in zip(fa, fb):
            np.testing.assert_array_equal(a, b)


def two_frames_72x56(psf):
    """A cold and a warm frame of two worlds' random 72 x 56 maps (one world's map changed in between) solved by
    ``psf``: per frame and world (h, V-cycles, sweeps, converged)."""
    rng = np.random.default_rng(9)
    maps = np.stack([random_map(rng, 72, blobs=3 + 4 * w)[:56, :72] for w in range(2)]).astype(np.float32)
    frames = []
    for t in range(2):
        if t:
            maps[0, 5:9, 5:12] = 1.0
        fields = psf.update_batch(maps, np.zeros((2, 2)), 0.1 * t)
        frames.append([(f.values.numpy().copy(), f.diagnostics.cycles, f.diagnostics.sweeps, f.converged)
                       for f in fields])
    return frames


@pytest.mark.parametrize("cfg", [{}, {"border": "neumann"}, {"acceleration": "gcr"}, {"pre_smooth": 1, "post_smooth": 0},
                                 {"pre_smooth": 1, "post_smooth": 1, "coarse_pre_smooth": 2,
                                  "coarse_post_smooth": 3}])
def test_packed_rows_solve_is_the_default_solve(device, monkeypatch, cfg):
    """Whole solves (two worlds, a cold and a warm frame, the full-multigrid start, GCR's copy of the finest level)
    with every per-cell level on packed rows (``_PACKED_ROWS``, the default), through the CPU's row kernels and
    through CUDA's per-cell ones (``_CPU_ROW_KERNELS`` off): the same V-cycles and sweeps, the same h to
    rounding, as the rows built from phi and arms in every pass; and spsolve's h."""
    import layered_safety.poisson as P

    runs = []
    for packed, cpu_rows, fused in ((False, True, True), (True, True, True), (True, False, True),
                                    (True, False, False)):
        monkeypatch.setattr(P, "_PACKED_ROWS", {"cuda": packed, "cpu": packed})
        monkeypatch.setattr(P, "_CPU_ROW_KERNELS", cpu_rows)
        monkeypatch.setattr(P, "_FUSED_PROLONG", fused)
        monkeypatch.setattr(P, "_BLOCK_CELLS", {"cuda": 64, "cpu": 64})  # two per-cell levels above the block one
        mc = ls.MapConfig(size_cells=(72, 56), resolution=RES)
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=2, **cfg),
                                       device=device, nworld=2)
        assert psf._block_level >= 2
        assert sum(lev.packed is not None for lev in psf._levels) == (psf._block_level if packed else 0)
        frames = two_frames_72x56(psf)
        runs.append((frames, psf._phi.numpy()))
    for run in runs[1:]:
        for fa, fb in zip(runs[0][0], run[0]):
            for a, b in zip(fa, fb):
                assert a[1:] == b[1:] and a[3]
                assert np.max(np.abs(a[0] - b[0])) <= 1e-10 * np.max(np.abs(a[0]))
    # CUDA's per-cell kernels with the prolongation inside the first post-smoothing sweep: the same bits (but where
    # GCR's dot products add their blocks' partials by atomics on CUDA, in an order that varies from run to run).
    for fa, fb in zip(runs[2][0], runs[3][0]):
        for a, b in zip(fa, fb):
            if cfg.get("acceleration") == "gcr" and psf.device.is_cuda:
                np.testing.assert_allclose(a[0], b[0], rtol=1e-13, atol=1e-15)
            else:
                np.testing.assert_array_equal(a[0], b[0])
    phi, h = runs[1][1], runs[1][0][-1][1][0]
    dirichlet = cfg.get("border", "dirichlet") == "dirichlet"
    A, b = reference_system(phi[1, 0], *reference_flux_forcing(phi[1, 0], dirichlet)[:2], dirichlet)
    ref = spla.spsolve(A.tocsc(), b).reshape(phi[1, 0].shape)
    assert np.linalg.norm(h[0] - ref) / np.linalg.norm(ref) <= 1e-4


@pytest.mark.cpu_only("the CPU's row kernels")
@pytest.mark.parametrize("cfg", [{}, {"border": "neumann", "pre_smooth": 1, "post_smooth": 3}, {"solver": "sor"},
                                 {"pre_smooth": 1, "post_smooth": 1, "coarse_pre_smooth": 2,
                                  "coarse_post_smooth": 3}])
def test_cpu_slice_norms_are_the_norms_launch(device, monkeypatch, cfg):
    """The residual norms added by the CPU's V-cycle a slice at a time (``_CPU_SLICE_NORMS``) are those of the
    launch of their own after it, bit for bit: whole solves of two worlds, cold and warm (the full-multigrid start
    ends with them too), on one thread and on two ``cpu_threads`` shards (each its own accumulators; compared at the
    same count of threads, whose sums add in their own order), give the same h, V-cycles, sweeps, checks and
    residual (skipped checks included), and the SOR solver (whose sweeps add no norms) is unchanged."""
    import layered_safety.poisson as P

    runs = {}
    for fused in (False, True):
        monkeypatch.setattr(P, "_CPU_SLICE_NORMS", fused)
        for threads in (1, 2):
            mc = ls.MapConfig(size_cells=(96, 96), resolution=RES)
            psf = ls.PoissonSafetyFunction(mc, ls.Footprint.go2(), ls.PoissonConfig(num_theta=3, **cfg),
                                           device=device, nworld=2, cpu_threads=threads)
            assert psf._fused_norms == fused and psf._slice_vcycles
            frames = []
            for t, occ in enumerate(_moving_maps()):  # warm frames of moving obstacles, and an empty world
                batch = np.stack([occ, np.zeros_like(occ)]).astype(np.float32)
                for f in psf.update_batch(batch, np.zeros((2, 2)), 0.1 * t):
                    d = f.diagnostics
                    frames.append((f.values.numpy().copy(), d.cycles, d.sweeps, d.checks, d.residual, f.converged))
            runs[fused, threads] = frames
    for threads in (1, 2):
        for a, b in zip(runs[False, threads], runs[True, threads]):
            assert a[1:] == b[1:] and a[5]
            np.testing.assert_array_equal(a[0], b[0])
    if cfg.get("solver") != "sor":  # the V-cycles ran, and some of the warm frames' checks were skipped (a cold
        # frame's count of V-cycles includes its full-multigrid start, which is never checked)
        assert max(a[1] for a in runs[True, 1]) > 2 and any(a[3] < a[1] for a in runs[True, 1][2:])


@pytest.mark.cpu_only("the CPU's row kernels")
@pytest.mark.parametrize("cfg", [{}, {"border": "neumann"}, {"acceleration": "gcr"}, {"pre_smooth": 1, "post_smooth": 0},
                                 {"pre_smooth": 1, "post_smooth": 1, "coarse_pre_smooth": 2,
                                  "coarse_post_smooth": 3}])
def test_cpu_fused_steps_are_the_three_launches(device, monkeypatch, cfg):
    """The CPU's smoothing step and restriction (prolongation and smoothing step) of a packed level as one launch a
    thread a slice (``_CPU_FUSED_STEPS``), and a whole V-cycle as one launch a thread a slice
    (``_CPU_SLICE_VCYCLE``), give the bits of the separate sweep, restriction and prolongation launches: whole
    solves of two worlds, cold and warm, three packed levels above the block level (which the CPU's V-cycle a slice
    at a time leaves to the per-level launches) and none, and with ``cpu_threads`` shards."""
    import layered_safety.poisson as P

    runs = []
    for fused, whole, threads, block in ((False, False, 1, 64), (True, False, 1, 64), (True, True, 1, 64),
                                         (False, False, 1, 0), (True, True, 1, 0), (True, True, 2, 0)):
        monkeypatch.setattr(P, "_BLOCK_CELLS", {"cuda": block, "cpu": block})
        monkeypatch.setattr(P, "_CPU_FUSED_STEPS", fused)
        monkeypatch.setattr(P, "_CPU_SLICE_VCYCLE", whole)
        mc = ls.MapConfig(size_cells=(72, 56), resolution=RES)
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=2, **cfg),
                                       device=device, nworld=2, cpu_threads=threads)
        assert psf._cpu_rows and sum(lev.packed is not None for lev in psf._levels) == (3 if block else 4)
        runs.append(two_frames_72x56(psf))
        if threads == 1:  # (with shards each shard builds its own)
            assert (psf._row_levels is not None) == (whole and not block)
    for run in runs[1:]:
        for fa, fb in zip(runs[0], run):
            for a, b in zip(fa, fb):
                assert a[1:] == b[1:] and a[3]
                np.testing.assert_array_equal(a[0], b[0])


@pytest.mark.parametrize("tile,small", [(6, None), (32, None), (32, 6)])
@pytest.mark.parametrize("cfg", [{}, {"border": "neumann"}, {"acceleration": "gcr"}, {"pre_smooth": 1, "post_smooth": 0},
                                 {"pre_smooth": 2, "post_smooth": 2},
                                 {"pre_smooth": 1, "post_smooth": 1, "coarse_pre_smooth": 2, "coarse_post_smooth": 0}])
def test_packed_tiles_solve_is_the_per_cell_solve(device, monkeypatch, cfg, tile, small):
    """Whole solves (two worlds, a cold frame with the full-multigrid start and a warm one, GCR's copy of the finest
    level) with the per-cell levels smoothed by packed tiles
    (``_PACKED_TILES``: each smoothing step one launch, the restriction or the prolongation fused in) give the bits
    of CUDA's per-cell launches: h, every world's V-cycles, and the coarse levels' last right-hand sides. Tiles
    that do not divide the levels (6 on 72 x 56), levels smaller than a tile (32 on 36 x 28 and 18 x 14), and
    levels below the finest in small tiles (``_PACKED_TILE_SMALL`` 6, every level below the finest: 4, which
    divides 36 x 28, and 6 on 18 x 14, which no even side from 6 down to 3 divides)."""
    import layered_safety.poisson as P

    monkeypatch.setattr(P, "_CPU_ROW_KERNELS", False)  # the CPU runs CUDA's per-cell kernels
    monkeypatch.setattr(P, "_PACKED_TILE_SMALL", {"cuda": small, "cpu": small})
    monkeypatch.setattr(P, "_PACKED_TILE_SMALL_BLOCKS", 1e9)  # (where small tiles are given: on every coarse level)
    monkeypatch.setattr(P, "_BLOCK_CELLS", {"cuda": 64, "cpu": 64})  # three per-cell levels above the block one
    monkeypatch.setattr(P, "_PACKED_TILE_MIN_CELLS", 0)
    monkeypatch.setattr(P, "_PACKED_TILE_MIN_COARSE_CELLS", 0)
    runs = []
    for side in (0, tile):
        monkeypatch.setattr(P, "_PACKED_TILES", {"cuda": side, "cpu": side})
        mc = ls.MapConfig(size_cells=(72, 56), resolution=RES)
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=2, **cfg),
                                       device=device, nworld=2)
        assert psf._block_level == 3 and psf._packed_tile == side
        assert psf._tile_sides == ({0: side, 1: 4, 2: 6} if small and side else dict.fromkeys((0, 1, 2), side)
                                   if side else {})
        frames = two_frames_72x56(psf)
        runs.append((frames, [lev.rhs.numpy().copy() for lev in psf._levels[1:4]]))
    (fa, ra), (fb, rb) = runs
    for wa, wb in zip(fa, fb):
        for a, b in zip(wa, wb):
            assert a[1:] == b[1:] and a[3]
            if cfg.get("acceleration") == "gcr" and psf.device.is_cuda:  # GCR's dot products add by atomics there
                np.testing.assert_allclose(a[0], b[0], rtol=1e-13, atol=1e-15)
            else:
                np.testing.assert_array_equal(a[0], b[0])
    if not (cfg.get("acceleration") == "gcr" and psf.device.is_cuda):
        for a, b in zip(ra, rb):
            np.testing.assert_array_equal(a, b)


def test_packed_tiles_need_their_region_to_fit_shared_memory(device, monkeypatch):
    """A tile's region (24 B a cell, halo 2 sweeps + 1) must fit CUDA's 48 KB of static shared memory beside Warp's
    own: tiles of 32 take up to 2 sweeps a smoothing step; with 3 the levels keep their per-cell launches (and no
    second buffers)."""
    import layered_safety.poisson as P
    from layered_safety.kernels import poisson as kp

    assert kp.packed_tile_fits(2, 32, 256) and not kp.packed_tile_fits(3, 32, 256) and kp.packed_tile_fits(3, 16, 256)
    monkeypatch.setattr(P, "_CPU_ROW_KERNELS", False)
    monkeypatch.setattr(P, "_PACKED_TILES", {"cuda": 32, "cpu": 32})
    monkeypatch.setattr(P, "_PACKED_TILE_SMALL", {"cuda": None, "cpu": None})  # tiles of 32 on every level
    for pre, post, tiled in ((2, 2, True), (3, 1, False), (1, 3, False)):
        psf = ls.PoissonSafetyFunction(ls.MapConfig(size_cells=(256, 256), resolution=RES), ls.Footprint.circle(0.0),
                                       ls.PoissonConfig(num_theta=1, pre_smooth=pre, post_smooth=post), device=device)
        assert (psf._packed_tile == 32) == bool(psf._tiled_levels) == tiled
        assert all(lev.u2 is None for lev in psf._levels) != tiled
    # each level by its own counts: 3 sweeps below the finest level leave only the finest one tiled
    psf = ls.PoissonSafetyFunction(ls.MapConfig(size_cells=(256, 256), resolution=RES), ls.Footprint.circle(0.0),
                                   ls.PoissonConfig(num_theta=1, pre_smooth=1, post_smooth=1, coarse_pre_smooth=3,
                                                    coarse_post_smooth=1), device=device)
    assert psf._packed_tile == 32 and psf._tiled_levels == {0}
    # where the levels below the finest take smaller tiles, 3 sweeps fit them there
    monkeypatch.setattr(P, "_PACKED_TILE_SMALL", {"cuda": 16, "cpu": 16})
    monkeypatch.setattr(P, "_PACKED_TILE_SMALL_BLOCKS", 1e9)
    psf = ls.PoissonSafetyFunction(ls.MapConfig(size_cells=(256, 256), resolution=RES), ls.Footprint.circle(0.0),
                                   ls.PoissonConfig(num_theta=1, pre_smooth=3, post_smooth=1), device=device)
    assert psf._tile_sides == {1: 16, 2: 16}


def test_small_packed_tiles_where_large_ones_leave_sms_idle(device, monkeypatch):
    """A level below the finest takes ``_PACKED_TILE_SMALL``'s side where ``_PACKED_TILES``'s would launch fewer than
    ``_PACKED_TILE_SMALL_BLOCKS`` blocks an SM (the CPU counts one SM), the finest level only its own rule's (see
    ``test_finest_packed_tiles_shrink_to_give_every_sm_blocks``); more worlds, more
    blocks (a launch of as many blocks as the threshold keeps its tiles); the small side is the largest even one
    down to half of it that divides the level; the SMs scale the threshold (``tile_side``; None: no small tiles). 256 x 256 x 2,
    tiles of 32: the 128^2 level 32 blocks a world, the 64^2 one 8; 240 x 240: tiles of 12 on its 120^2 and 60^2
    levels; 200 x 136: tiles of 16 on its 100 x 68 level, which no even side from 16 down to 8 divides."""
    import layered_safety.poisson as P

    monkeypatch.setattr(P, "_CPU_ROW_KERNELS", False)
    monkeypatch.setattr(P, "_PACKED_TILES", {"cuda": 32, "cpu": 32})
    monkeypatch.setattr(P, "_PACKED_TILE_SMALL", {"cuda": 16, "cpu": 16})
    sms = wp.get_device(device).sm_count if wp.get_device(device).is_cuda else 1
    mc = ls.MapConfig(size_cells=(256, 256), resolution=RES)
    for blocks, nworld, want in ((20, 1, {0: 32, 1: 32, 2: 16}), (20, 3, {0: 32, 1: 32, 2: 32}),
                                 (8, 1, {0: 32, 1: 32, 2: 32}), (9, 1, {0: 32, 1: 32, 2: 16}),
                                 (1e9, 1, {0: 32, 1: 16, 2: 16})):
        monkeypatch.setattr(P, "_PACKED_TILE_SMALL_BLOCKS", blocks / sms)
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.circle(0.0), ls.PoissonConfig(num_theta=2), device=device,
                                       nworld=nworld)
        assert psf._tile_sides == want
    psf = ls.PoissonSafetyFunction(ls.MapConfig(size_cells=(240, 240), resolution=RES), ls.Footprint.circle(0.0),
                                   ls.PoissonConfig(num_theta=2), device=device)
    assert psf._tile_sides == {0: 32, 1: 12, 2: 12}
    psf = ls.PoissonSafetyFunction(ls.MapConfig(size_cells=(200, 136), resolution=RES), ls.Footprint.circle(0.0),
                                   ls.PoissonConfig(num_theta=2), device=device)
    assert psf._tile_sides == {0: 32, 1: 16}  # (its 50 x 34 level is below the tiles' 50^2 cells)
    psf = ls.PoissonSafetyFunction(ls.MapConfig(size_cells=(144, 112), resolution=RES), ls.Footprint.circle(0.0),
                                   ls.PoissonConfig(num_theta=2), device=device)
    assert psf._tile_sides == {0: 32, 1: 8}  # 72 x 56: only half the small side divides it
    # the SMs count: 64^2 cells in tiles of 32, 8 slices = 32 blocks, against one block an SM
    monkeypatch.setattr(P, "_PACKED_TILE_SMALL_BLOCKS", 1.0)
    assert P.tile_side(2, 64, 64, 8, 32, 16, sms=32) == 32 and P.tile_side(2, 64, 64, 8, 32, 16, sms=33) == 16
    assert P.tile_side(0, 64, 64, 8, 32, 16, sms=10 ** 6) == 32 and P.tile_side(2, 64, 64, 8, 32, 0, sms=33) == 32
    monkeypatch.setattr(P, "_PACKED_TILE_SMALL", {"cuda": 15, "cpu": 15})  # odd: no tile aligns with coarse cells
    with pytest.raises(ValueError, match="even"):
        ls.PoissonSafetyFunction(mc, ls.Footprint.circle(0.0), ls.PoissonConfig(num_theta=2), device=device)
    monkeypatch.setattr(P, "_PACKED_TILE_SMALL", {"cuda": 16, "cpu": 16})
    monkeypatch.setattr(P, "_PACKED_TILES", {"cuda": 31, "cpu": 31})  # the tiles' own side too
    with pytest.raises(ValueError, match="_PACKED_TILES.*even"):
        ls.PoissonSafetyFunction(mc, ls.Footprint.circle(0.0), ls.PoissonConfig(num_theta=2), device=device)


def test_finest_packed_tiles_shrink_to_give_every_sm_blocks(monkeypatch):
    """The finest level's tiles (``tile_side`` at level 0): ``_PACKED_TILES``' side while its launch has at least
    ``_PACKED_TILE_FINEST_BLOCKS`` blocks an SM, else the largest even side from it down to three quarters of it
    that divides the level and reaches that many blocks, else the side itself (no smaller side, and no side that
    leaves a partial tile). 120 x 120 x 18 on 132 SMs: 32 gives 288 blocks (< 396), 30 divides 120 but gives 288 too,
    24 gives 450."""
    import layered_safety.poisson as P

    monkeypatch.setattr(P, "_PACKED_TILE_FINEST_BLOCKS", 3.0)
    assert P.tile_side(0, 120, 120, 18, 32, 16, sms=132) == 24
    assert P.tile_side(0, 120, 120, 18, 32, 16, sms=96) == 32  # 288 blocks = 3 an SM: enough
    assert P.tile_side(0, 120, 120, 18, 32, 16, sms=97) == 24
    assert P.tile_side(0, 120, 120, 36, 32, 16, sms=132) == 32  # two worlds: 576 blocks
    assert P.tile_side(0, 120, 120, 18, 32, 16, sms=151) == 32  # 24's 450 blocks too few, 20 is below 3/4 of 32
    assert P.tile_side(0, 100, 100, 18, 32, 16, sms=132) == 32  # nothing from 32 down to 24 divides 100
    assert P.tile_side(0, 96, 96, 18, 32, 16, sms=60) == 24  # 162 blocks of 32 < 180, 288 of 24
    assert P.tile_side(0, 256, 256, 32, 32, 16, sms=132) == 32  # 2048 blocks
    assert P.tile_side(0, 120, 120, 18, 32, None, sms=132) == 24  # (the small tiles' knob is the coarse levels')
    assert P.tile_side(0, 120, 120, 18, 0, 16, sms=132) == 0  # no tiles
    assert P.tile_side(0, 132, 132, 1, 30, 16, sms=10) == 30  # 22 would give the blocks, but is below 3/4 of 30
    assert P.tile_side(0, 132, 132, 1, 30, 16, sms=8) == 30  # (25 blocks of 30 >= 24)
    monkeypatch.setattr(P, "_PACKED_TILE_FINEST_BLOCKS", 0.0)
    assert P.tile_side(0, 120, 120, 18, 32, 16, sms=132) == 32


def test_packed_tiles_serve_the_large_per_cell_levels_on_cuda(device):
    """By default packed tiles smooth CUDA's per-cell levels of at least ``_PACKED_TILE_MIN_CELLS`` cells a slice,
    below the finest from ``_PACKED_TILE_MIN_COARSE_CELLS`` (256 x 256: the 256^2, 128^2 and 64^2 levels, the block
    V-cycle from 32 x 32), each with its second buffer; the CPU keeps its row kernels (no tiles, no second
    buffers)."""
    import layered_safety.poisson as P

    psf = ls.PoissonSafetyFunction(ls.MapConfig(size_cells=(256, 256), resolution=RES), ls.Footprint.circle(0.0),
                                   ls.PoissonConfig(num_theta=1), device=device)
    if psf.device.is_cuda:
        assert [(lev.nx, lev.ny) for lev in psf._levels][psf._block_level] == (32, 32)
        least = lambda li: P._PACKED_TILE_MIN_COARSE_CELLS if li else P._PACKED_TILE_MIN_CELLS  # noqa: E731
        assert psf._tiled_levels == {li for li, lev in enumerate(psf._levels[:psf._block_level])
                                     if lev.nx * lev.ny >= least(li)} == {0, 1, 2}
    else:
        assert psf._tiled_levels == set()
    assert all((lev.u2 is not None) == (li in psf._tiled_levels) for li, lev in enumerate(psf._levels))


@pytest.mark.parametrize("sweeps,coarse_side", [(0, None), (1, None), (2, None), (2, 6)])
def test_packed_tiles_are_the_per_cell_launches(device, monkeypatch, sweeps, coarse_side):
    """One packed-tile launch (``_packed_tiles``) against the launches it replaces, on every per-cell level of a
    frame's packed rows, from a rough random u and a random coarse correction, one world active and one not:
    pre-smoothing + restriction against ``_relax`` then ``_restrict``, prolongation + post-smoothing against
    ``_prolong`` then ``_relax``; the inactive world's u comes back unchanged. ``coarse_side``: the levels below
    the finest with tiles of their own sides (``_PACKED_TILE_SMALL``)."""
    import layered_safety.poisson as P

    monkeypatch.setattr(P, "_CPU_ROW_KERNELS", False)
    monkeypatch.setattr(P, "_BLOCK_CELLS", {"cuda": 64, "cpu": 64})
    monkeypatch.setattr(P, "_PACKED_TILES", {"cuda": 8, "cpu": 8})
    monkeypatch.setattr(P, "_PACKED_TILE_SMALL", {"cuda": coarse_side, "cpu": coarse_side})
    monkeypatch.setattr(P, "_PACKED_TILE_SMALL_BLOCKS", 1e9 if coarse_side else 0)  # every level below the finest
    monkeypatch.setattr(P, "_PACKED_TILE_MIN_CELLS", 0)
    monkeypatch.setattr(P, "_PACKED_TILE_MIN_COARSE_CELLS", 0)
    mc = ls.MapConfig(size_cells=(72, 56), resolution=RES)
    # (the CPU's scratch holds the largest region of the configured steps: with tiles of two sides, the finest
    # level's region for ``sweeps`` may exceed it unless its own counts are ``sweeps``)
    smoothing = {"pre_smooth": sweeps, "post_smooth": sweeps} if coarse_side else {}
    psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1),
                                   ls.PoissonConfig(num_theta=2, border="neumann", **smoothing),
                                   device=device, nworld=2)
    rng = np.random.default_rng(3)
    maps = np.stack([random_map(rng, 72, blobs=6)[:56, :72] for _ in range(2)]).astype(np.float32)
    psf.update_batch(maps, np.zeros((2, 2)), 0.0)
    psf._active.assign(np.array([1, 0], dtype=np.int32))
    assert psf._tiled_levels == {0, 1, 2}
    # (the small side: 4 divides 36 x 28, nothing from 6 down to 3 divides 18 x 14)
    assert psf._tile_sides == ({0: 8, 1: 4, 2: 6} if coarse_side else {0: 8, 1: 8, 2: 8})
    for li in range(psf._block_level):
        lev, coarse = psf._levels[li], psf._levels[li + 1]
        u0 = rng.standard_normal(lev.u.shape)
        e0 = rng.standard_normal(coarse.u.shape)
        # pre-smoothing and restriction
        lev.u.assign(u0)
        coarse.u.assign(e0)
        psf._relax(lev, sweeps, psf._smooth_omega)
        psf._restrict(lev, coarse)
        want = (lev.u.numpy().copy(), coarse.rhs.numpy().copy(), coarse.u.numpy().copy())
        lev.u.assign(u0)
        coarse.u.assign(e0)
        coarse.rhs.zero_()
        lev.u2.zero_()
        with timed_launches(device, lambda kernel, kwargs: tuple(kwargs["dim"])) as (_ms, launched):
            psf._packed_tiles(li, sweeps, lev.u, lev.u2, restrict=True)
        side = psf._tile_sides[li]  # (the values are the same at any side: the launch's tiles are its own)
        assert list(launched) == [(2, 2, -(-lev.ny // side) * -(-lev.nx // side))]
        got = (lev.u2.numpy(), coarse.rhs.numpy(), coarse.u.numpy())
        for a, b in zip(want, got):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(got[0][1], u0[1])
        if sweeps:
            assert np.any(got[0][0] != u0[0])
        # prolongation and post-smoothing
        lev.u.assign(u0)
        coarse.u.assign(e0)
        psf._prolong(li)
        psf._relax(lev, sweeps, psf._smooth_omega)
        want = lev.u.numpy().copy()
        lev.u.zero_()
        lev.u2.assign(u0)
        psf._packed_tiles(li, sweeps, lev.u2, lev.u, restrict=False)
        np.testing.assert_array_equal(lev.u.numpy(), want)
        np.testing.assert_array_equal(want[1], u0[1])


@pytest.mark.parametrize("li", [0, 1])
def test_packed_kernels_are_the_row_kernels(device, li):
    """``sweep_packed`` and ``restrict_residual_packed`` (CUDA's per-cell levels: the plain-cell mask and the rows
    ``pack_block_level`` packs once a frame) give the values of ``sweep`` and ``restrict_residual``, which rebuild
    the rows from phi (the finest level, li = 0) or the stored arms (li = 1), on a map with cut cells, pinned
    cells and both borders; and so do the CPU's row forms in C++ (``sweep_slices_packed``,
    ``restrict_residual_packed_rows``, on rows from ``pack_level_rows``), also launched on slice views (as the
    ``cpu_threads`` shards launch them)."""
    import warp as wp

    from layered_safety.kernels import poisson as kpois

    for border in ("dirichlet", "neumann"):
        nx, ny = 76, 52
        rng = np.random.default_rng(8)
        maps = np.stack([random_map(rng, nx, blobs=b)[:ny, :nx] for b in (6, 11)]).astype(np.float32)
        mc = ls.MapConfig(size_cells=(nx, ny), resolution=RES)
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=3, border=border),
                                       device=device, nworld=2)  # two worlds: the views' world stride counts
        psf.update_batch(maps, np.zeros((2, 2)), 0.0)
        psf._active.fill_(1)
        top, n, K = psf._levels[li], psf.nworld, psf.config.num_theta
        nx, ny = top.nx, top.ny
        phi = top.phi.numpy()
        phi[0, 1, 10, 15] = 0.0  # a pinned cell (phi = 0)
        top.phi.assign(phi)
        s_min = wp.float64(psf.config.min_fraction)
        rows = wp.zeros((n, K, nx * ny), dtype=wp.vec4d, device=device)
        diag = wp.zeros((n, K, nx * ny), dtype=wp.float64, device=device)
        plain = wp.zeros(top.u.shape, dtype=wp.uint8, device=device)
        wp.launch(kpois.mark_regular, dim=(n, K, ny, nx), device=device, inputs=[nx, top.phi, *psf._arms(top)],
                  outputs=[plain])
        wp.launch(kpois.pack_block_level, dim=(n, K, ny, nx), device=device,
                  inputs=[0, s_min, top.phi, *psf._arms(top), psf._dirichlet, 0, plain], outputs=[rows, diag])
        d = diag.numpy()
        assert (d == 0).any() and ((d > 0) & (d != 4)).any() and plain.numpy().any()  # pinned, cut and plain rows
        off = plain.numpy().reshape(n, K, -1) != 1
        # A per-cell level's pack (masked) and the CPU's: the same rows off the plain-cell mask, nothing on it (the
        # packed kernels below run on the masked pack, whose plain cells hold NaN: they never read those rows).
        rows_m = wp.zeros_like(rows)
        diag_m = wp.zeros_like(diag)
        wp.launch(kpois.pack_level_rows, dim=(n, K, ny), device=device,
                  inputs=[s_min, top.phi, *psf._arms(top), psf._dirichlet, plain], outputs=[rows_m, diag_m])
        np.testing.assert_array_equal(diag_m.numpy()[off], d[off])
        np.testing.assert_array_equal(rows_m.numpy()[off], rows.numpy()[off])
        assert np.all(diag_m.numpy()[~off] == 0)
        # ... and the CPU's finest level's pack from the list of those cells (list_off_mask, pack_listed_rows), on
        # two slice views: the same rows, nothing else written
        cells = wp.full((n, K, nx * ny), -1, dtype=int, device=device)
        count = wp.zeros((n, K), dtype=int, device=device)
        rows_l, diag_l = wp.zeros_like(rows), wp.zeros_like(diag)
        arms, use_arms = psf._arms(top)
        for k0, k1 in ((0, 1), (1, K)):
            wp.launch(kpois.list_off_mask, dim=(n, k1 - k0), device=device, inputs=[plain[:, k0:k1]],
                      outputs=[cells[:, k0:k1], count[:, k0:k1]])
            wp.launch(kpois.pack_listed_rows, dim=(n, k1 - k0), device=device,
                      inputs=[s_min, top.phi[:, k0:k1], arms[:, k0:k1] if use_arms else arms, use_arms,
                              psf._dirichlet[:, k0:k1], cells[:, k0:k1], count[:, k0:k1]],
                      outputs=[rows_l[:, k0:k1], diag_l[:, k0:k1]])
        np.testing.assert_array_equal(count.numpy(), off.sum(axis=2))
        listed = cells.numpy()
        for w in range(n):
            for k in range(K):
                np.testing.assert_array_equal(listed[w, k, :count.numpy()[w, k]], np.flatnonzero(off[w, k]))
        np.testing.assert_array_equal(diag_l.numpy(), diag_m.numpy())
        np.testing.assert_array_equal(rows_l.numpy(), rows_m.numpy())
        full_rows, full_diag = rows.numpy(), d
        rows = wp.full(rows.shape, wp.vec4d(*([np.nan] * 4)), dtype=wp.vec4d, device=device)
        diag = wp.full(diag.shape, np.nan, dtype=wp.float64, device=device)
        wp.launch(kpois.pack_block_level, dim=(n, K, ny, nx), device=device,
                  inputs=[0, s_min, top.phi, *psf._arms(top), psf._dirichlet, 1, plain], outputs=[rows, diag])
        np.testing.assert_array_equal(diag.numpy()[off], full_diag[off])
        np.testing.assert_array_equal(rows.numpy()[off], full_rows[off])
        assert np.all(np.isnan(diag.numpy()[~off])) and np.all(np.isnan(rows.numpy()[~off]))
        slices = ((0, 1), (1, K))  # two slice views, as two shards launch them

        def views(*arrays, k0, k1):
            return [a[:, k0:k1] for a in arrays]

        u0 = np.random.default_rng(1).normal(size=top.u.shape)
        out = []
        for packed in (False, True, "rows"):
            u = wp.array(u0, dtype=wp.float64, device=device)
            if packed == "rows":
                for k0, k1 in slices:
                    wp.launch(kpois.sweep_slices_packed, dim=(n, k1 - k0), device=device,
                              inputs=[2, wp.float64(1.3), *views(plain, rows_m, diag_m, top.rhs, k0=k0, k1=k1),
                                      psf._active], outputs=views(u, k0=k0, k1=k1))
                out.append(u.numpy())
                continue
            for color in (0, 1, 0, 1):
                if packed:
                    wp.launch(kpois.sweep_packed, dim=(n, K, ny, (nx + 1) // 2), device=device,
                              inputs=[color, wp.float64(1.3), plain, rows, diag, top.rhs, psf._active], outputs=[u])
                else:
                    wp.launch(kpois.sweep, dim=(n, K, ny, (nx + 1) // 2), device=device,
                              inputs=[color, wp.float64(1.3), s_min, top.phi, *psf._arms(top), top.rhs,
                                      psf._dirichlet, psf._active], outputs=[u])
            out.append(u.numpy())
        assert not np.allclose(out[0], u0)
        np.testing.assert_allclose(out[1], out[0], rtol=0, atol=1e-13 * np.abs(out[0]).max())
        np.testing.assert_array_equal(out[2], out[1])  # the C++ rows: the same operations in the same order
        # The restriction from the packed rows.
        u = wp.array(u0, dtype=wp.float64, device=device)
        coarse = psf._levels[li + 1]
        res = []
        for packed in (False, True, "rows"):
            rc = wp.zeros(coarse.u.shape, dtype=wp.float64, device=device)
            uc = wp.full(coarse.u.shape, 3.0, dtype=wp.float64, device=device)
            if packed == "rows":
                for k0, k1 in slices:
                    wp.launch(kpois.restrict_residual_packed_rows, dim=(n, k1 - k0, coarse.ny), device=device,
                              inputs=views(plain, rows_m, diag_m, u, top.rhs, k0=k0, k1=k1),
                              outputs=views(rc, uc, k0=k0, k1=k1))
            elif packed:
                wp.launch(kpois.restrict_residual_packed, dim=rc.shape, device=device,
                          inputs=[plain, rows, diag, u, top.rhs], outputs=[rc, uc])
            else:
                wp.launch(kpois.restrict_residual, dim=rc.shape, device=device,
                          inputs=[s_min, top.phi, *psf._arms(top), u, top.rhs, psf._dirichlet, plain],
                          outputs=[rc, uc])
            res.append((rc.numpy(), uc.numpy()))
        (ra, ua), (rb, ub), (rr, ur) = res
        assert np.abs(ra).max() > 0 and np.all(ua == 0) and np.all(ub == 0) and np.all(ur == 0)
        np.testing.assert_allclose(rb, ra, rtol=0, atol=1e-12 * np.abs(ra).max())
        np.testing.assert_array_equal(rr, rb)


@pytest.mark.parametrize("border", ["dirichlet", "neumann"])
def test_prolongation_inside_the_first_sweep_is_prolong_then_sweep(device, border):
    """``sweep_packed_corrected`` (colour 0 then 1) = ``prolong_add`` then one ``sweep_packed`` sweep, bit for bit,
    on a level with cut, pinned and plain cells and coarse cells at both borders (mirror signs), on rows packed off
    the plain-cell mask only (the plain cells' rows NaN: never read), with a world that is inactive (left as it was
    by both)."""
    import warp as wp

    from layered_safety.kernels import poisson as kpois

    nx, ny = 76, 52
    rng = np.random.default_rng(4)
    maps = np.stack([random_map(rng, nx, blobs=b)[:ny, :nx] for b in (6, 11)]).astype(np.float32)
    mc = ls.MapConfig(size_cells=(nx, ny), resolution=RES)
    psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=3, border=border),
                                   device=device, nworld=2)
    psf.update_batch(maps, np.zeros((2, 2)), 0.0)
    top, coarse, n, K = psf._levels[0], psf._levels[1], 2, 3
    phi = top.phi.numpy()
    phi[0, 1, 10, 15] = 0.0  # a pinned cell (phi = 0)
    top.phi.assign(phi)
    s_min = wp.float64(psf.config.min_fraction)
    plain = wp.zeros(top.u.shape, dtype=wp.uint8, device=device)
    wp.launch(kpois.mark_regular, dim=top.u.shape, device=device, inputs=[nx, top.phi, *psf._arms(top)],
              outputs=[plain])
    rows = wp.full((n, K, nx * ny), wp.vec4d(*([np.nan] * 4)), dtype=wp.vec4d, device=device)
    diag = wp.full((n, K, nx * ny), np.nan, dtype=wp.float64, device=device)
    wp.launch(kpois.pack_block_level, dim=top.u.shape, device=device,
              inputs=[0, s_min, top.phi, *psf._arms(top), psf._dirichlet, 1, plain], outputs=[rows, diag])
    d = diag.numpy().reshape(top.u.shape)
    off = plain.numpy() != 1
    assert (d[off] == 0).any() and (d[off] != 4).any() and (~off).any() and np.isnan(d[~off]).all()
    active = wp.array([1, 0], dtype=int, device=device)
    e = wp.array(rng.normal(size=coarse.u.shape), dtype=wp.float64, device=device)
    u0 = rng.normal(size=top.u.shape)
    scale, om = wp.float64(1.1), wp.float64(1.3)
    dim = (n, K, ny, (nx + 1) // 2)
    ua = wp.array(u0, dtype=wp.float64, device=device)
    wp.launch(kpois.prolong_add, dim=top.u.shape, device=device, inputs=[scale, e, psf._dirichlet, active],
              outputs=[ua])
    for color in (0, 1):
        wp.launch(kpois.sweep_packed, dim=dim, device=device,
                  inputs=[color, om, plain, rows, diag, top.rhs, active], outputs=[ua])
    ub = wp.array(u0, dtype=wp.float64, device=device)
    for color in (0, 1):
        wp.launch(kpois.sweep_packed_corrected, dim=dim, device=device,
                  inputs=[color, om, scale, e, psf._dirichlet, plain, rows, diag, top.rhs, active], outputs=[ub])
    a, b = ua.numpy(), ub.numpy()
    assert not np.allclose(a[0], u0[0]) and np.all(a[0][(d[0] == 0) & off[0]] == 0)
    np.testing.assert_array_equal(a[1], u0[1])
    np.testing.assert_array_equal(b, a)


@pytest.mark.parametrize("sweeps,tile", [(1, 16), (2, 16), (3, 16), (2, 8), (4, 32)])
@pytest.mark.parametrize("with_correction", [False, True])
def test_tile_smoother_gives_the_global_red_black_sweeps(device, sweeps, tile, with_correction, monkeypatch):
    """One launch of the tile smoother (halo of 2 x sweeps cells) = the per-level sweeps (after the prolongation
    of a coarse correction), on a grid that is no multiple of the tile (the finest level: the only one it serves,
    coarse levels have stored arms)."""
    import warp as wp

    import layered_safety.poisson as P

    monkeypatch.setattr(P, "_TILE", tile)
    psf = _solved(device)
    rng = np.random.default_rng(sweeps)
    for li in (0,):
        lev, coarse = psf._levels[li], psf._levels[li + 1]
        u0 = rng.normal(size=lev.u.shape)
        e = rng.normal(size=coarse.u.shape)
        coarse.u.assign(e)
        lev.u.assign(u0)
        if with_correction:
            psf._prolong(li)
        psf._relax(lev, sweeps, 1.0)
        expected = lev.u.numpy().copy()
        u_in = wp.array(u0, dtype=wp.float64, device=device)
        u_out = wp.zeros_like(u_in)
        psf._smooth_tiles(lev, sweeps, u_in, u_out, coarse.u if with_correction else None)
        assert np.max(np.abs(u_out.numpy() - expected)) <= 1e-12 * np.max(np.abs(expected))
        assert np.array_equal(u_in.numpy(), u0)  # the input is only read
        # The same launch restricting the residual: coarse.rhs as _restrict gives it, coarse.u = 0.
        coarse_u = wp.clone(coarse.u)  # the correction (_restrict zeroes coarse.u)
        psf._restrict(lev, coarse, wp.array(expected, dtype=wp.float64, device=device))
        rhs_ref = coarse.rhs.numpy().copy()
        coarse.rhs.zero_()
        coarse.u.fill_(7.0)
        psf._smooth_tiles(lev, sweeps, u_in, u_out, coarse_u if with_correction else None, coarse=coarse)
        assert np.max(np.abs(coarse.rhs.numpy() - rhs_ref)) <= 1e-10 * np.max(np.abs(rhs_ref))
        assert not np.any(coarse.u.numpy())
        if li == 0:  # ... or accumulating the residual norms, as _norms does
            lev.u.assign(expected)
            psf._r2.zero_()
            psf._b2.zero_()
            psf._norms()
            ref = psf._r2.numpy()[0], psf._b2.numpy()[0]
            psf._r2.zero_()
            psf._b2.zero_()
            psf._smooth_tiles(lev, sweeps, u_in, u_out, coarse_u if with_correction else None, norms=True)
            assert np.allclose([psf._r2.numpy()[0], psf._b2.numpy()[0]], ref, rtol=1e-9)


def test_tile_smoother_leaves_inactive_worlds_unchanged(device):
    import warp as wp

    psf = _solved(device)
    lev, coarse = psf._levels[0], psf._levels[1]
    psf._active.fill_(0)
    u0 = np.random.default_rng(3).normal(size=lev.u.shape)
    u_in = wp.array(u0, dtype=wp.float64, device=device)
    u_out = wp.zeros_like(u_in)
    psf._smooth_tiles(lev, 2, u_in, u_out, coarse.u)
    assert np.array_equal(u_out.numpy(), u0)


def _batch(device, n, K=2, nworld=1, seed=4, **cfg):
    """A solver for ``nworld`` random maps of n = (nx, ny) cells, after one solve (a real phi on every level)."""
    nx, ny = n
    mc = ls.MapConfig(size_cells=(nx, ny), resolution=RES)
    psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=K, **cfg),
                                   device=device, nworld=nworld)
    rng = np.random.default_rng(seed)
    maps = np.stack([random_map(rng, max(nx, ny))[:ny, :nx] for _ in range(nworld)]).astype(np.float32)
    psf.update_batch(maps, np.zeros((nworld, 2)), 0.0)
    return psf


@pytest.mark.parametrize("border,pre,post,scale,coarse", [
    ("dirichlet", 2, 2, 1.0, None), ("neumann", 2, 2, 1.0, None), ("dirichlet", 0, 3, 1.0, None),
    ("neumann", 3, 0, 1.0, None), ("dirichlet", 2, 2, 0.5, None), ("dirichlet", 1, 1, 1.0, (3, 0)),
    ("neumann", 1, 0, 1.0, (1, 2))])
def test_block_vcycle_matches_the_per_level_vcycle(device, monkeypatch, border, pre, post, scale, coarse):
    """The block V-cycle (every level from 32 x 32 down to 1 x 1 in one launch, their phi and stored arms packed
    into its scratch) = the V-cycle of the per-level kernels, from a nonzero guess, with an inactive world left alone;
    also with the levels below the finest smoothed otherwise (``coarse``: all of the block V-cycle's levels here)."""
    import layered_safety.poisson as P

    monkeypatch.setattr(P, "_BLOCK_CELLS", {"cuda": 1024, "cpu": 1024})  # the CPU's default has no block level
    cs = {} if coarse is None else {"coarse_pre_smooth": coarse[0], "coarse_post_smooth": coarse[1]}
    psf = _batch(device, (64, 64), nworld=2, border=border, pre_smooth=pre, post_smooth=post, min_coarse_cells=1, **cs)
    assert psf._block_level == 1 and psf.num_levels == 7
    psf._correction_scale = scale
    psf._active.assign(np.array([1, 0], dtype=np.int32))
    lev = psf._levels[1]
    rng = np.random.default_rng(5)
    rhs, u0 = rng.normal(size=lev.rhs.shape), rng.normal(size=lev.u.shape)
    results = []
    for block in (1, None):  # the reference: per-level sweeps, restriction and prolongation launches
        psf._block_level, psf._tile_smoother = block, False
        lev.rhs.assign(rhs)
        lev.u.assign(u0)
        psf._vcycle(1)
        results.append(lev.u.numpy().copy())
    psf._block_level = 1
    assert np.max(np.abs(results[0][0] - u0[0])) > 1e-3  # world 0 changed ...
    assert np.array_equal(results[0][1], u0[1])  # ... world 1 (inactive) did not
    assert np.max(np.abs(results[0] - results[1])) <= 1e-12 * np.max(np.abs(results[1]))


def _global_blocks(monkeypatch, cells=1 << 30):
    """The block V-cycle from the first level of at most ``cells`` cells a slice (default: the finest)."""
    import layered_safety.poisson as P

    monkeypatch.setattr(P, "_BLOCK_CELLS", {"cuda": cells, "cpu": cells})


@pytest.mark.parametrize("n,border,pre,post,scale,coarse", [((64, 48), "dirichlet", 2, 2, 1.0, None),
                                                            ((64, 48), "neumann", 2, 2, 1.0, None),
                                                            ((64, 48), "dirichlet", 0, 3, 0.5, None),
                                                            ((66, 66), "neumann", 3, 1, 1.0, None),
                                                            ((64, 48), "dirichlet", 1, 1, 1.0, (2, 2)),
                                                            ((68, 68), "neumann", 2, 0, 1.0, (0, 3))])
def test_slice_vcycle_matches_the_per_level_vcycle(device, monkeypatch, n, border, pre, post, scale, coarse):
    """The slice V-cycle (``slice_vcycle_kernel``: every level from the finest down in global scratch, one launch,
    its residual norms fused) = the per-level kernels' V-cycle followed by ``_norms``, from a nonzero guess, with
    an inactive world left alone. 66 x 66 coarsens to an odd 33 x 33. ``coarse``: the levels below the finest
    smoothed otherwise than it (``coarse_pre_smooth`` / ``coarse_post_smooth``)."""
    _global_blocks(monkeypatch)
    cs = {} if coarse is None else {"coarse_pre_smooth": coarse[0], "coarse_post_smooth": coarse[1]}
    psf = _batch(device, n, nworld=2, border=border, pre_smooth=pre, post_smooth=post, **cs)
    assert psf._block_level == 0 and psf._fused_norms and psf.num_levels >= (3 if cs else 2)
    psf._correction_scale = scale
    psf._active.assign(np.array([1, 0], dtype=np.int32))
    lev = psf._levels[0]
    rng = np.random.default_rng(8)
    rhs, u0 = rng.normal(size=lev.rhs.shape), rng.normal(size=lev.u.shape)
    results = []
    for block in (0, None):
        psf._block_level = block
        lev.rhs.assign(rhs)
        lev.u.assign(u0)
        psf._r2.zero_()
        psf._b2.zero_()
        psf._vcycle(0, norms=block == 0)
        if block is None:
            psf._norms()
        results.append((lev.u.numpy().copy(), psf._r2.numpy().copy(), psf._b2.numpy().copy()))
    psf._block_level = 0
    (u_b, r2_b, b2_b), (u_l, r2_l, b2_l) = results
    assert np.max(np.abs(u_b[0] - u0[0])) > 1e-3 and np.array_equal(u_b[1], u0[1])
    assert np.max(np.abs(u_b - u_l)) <= 1e-12 * np.max(np.abs(u_l))
    assert r2_b[1] == 0.0 and b2_b[1] == 0.0  # an inactive world accumulates nothing
    np.testing.assert_allclose(r2_b[0], r2_l[0], rtol=1e-9)
    np.testing.assert_allclose(b2_b[0], b2_l[0], rtol=1e-12)


@pytest.mark.parametrize("n,border,scale,coarse", [((64, 48), "dirichlet", 1.0, None), ((66, 66), "neumann", 1.0, None),
                                                   ((64, 48), "dirichlet", 0.5, None), ((64, 48), "dirichlet", 1.0, (3, 1))])
def test_slice_vcycle_full_multigrid_start_is_the_per_level_one(device, monkeypatch, n, border, scale, coarse):
    """The slice kernel's full-multigrid mode (one launch) = ``_full_multigrid`` through the per-level kernels, also
    with a correction scale other than 1 (both prolong the coarser solution with it) and with the levels below the
    finest smoothed otherwise (``coarse``)."""
    _global_blocks(monkeypatch)
    cs = {} if coarse is None else {"pre_smooth": 1, "post_smooth": 1, "coarse_pre_smooth": coarse[0],
                                    "coarse_post_smooth": coarse[1]}
    psf = _batch(device, n, nworld=2, border=border, **cs)
    assert psf._block_level == 0
    psf._correction_scale = scale
    psf._active.fill_(1)
    lev = psf._levels[0]
    rhs = np.random.default_rng(9).normal(size=lev.rhs.shape)
    results = []
    for block in (0, None):
        psf._block_level = block
        lev.rhs.assign(rhs)
        lev.u.assign(np.full(lev.u.shape, 7.0))  # overwritten: the start is from 0
        psf._full_multigrid()
        results.append(lev.u.numpy().copy())
    psf._block_level = 0
    assert np.max(np.abs(results[0] - results[1])) <= 1e-12 * np.max(np.abs(results[1]))
    assert np.max(np.abs(results[0])) > 1e-3


@pytest.mark.parametrize("cfg", [{}, {"border": "neumann"}, {"acceleration": "gcr"}])
def test_solve_with_every_level_in_the_slice_vcycle(device, monkeypatch, cfg):
    """Whole solves with one launch per V-cycle: converged, and h = spsolve's on the same system."""
    _global_blocks(monkeypatch)
    psf = _batch(device, (66, 66), nworld=2, **cfg)
    assert psf._block_level == 0
    rng = np.random.default_rng(11)
    maps = np.stack([random_map(rng, 66, blobs=3 + 3 * w) for w in range(2)]).astype(np.float32)
    fields = psf.update_batch(maps, np.zeros((2, 2)), 0.1)
    phi = psf._phi.numpy()
    for w, f in enumerate(fields):
        assert f.converged and f.diagnostics.cycles >= 1
        h = f.values.numpy()
        for k in range(2):
            dirichlet = cfg.get("border", "dirichlet") == "dirichlet"
            A, b = reference_system(phi[w, k], *reference_flux_forcing(phi[w, k], dirichlet)[:2], dirichlet)
            ref = spla.spsolve(A.tocsc(), b).reshape(phi[w, k].shape)
            assert np.linalg.norm(h[k] - ref) / np.linalg.norm(ref) <= 1e-4


def _solve_both(device, monkeypatch, n, nworld=1, **cfg):
    """The same two frames through the per-level launches and through the tile smoother: same cycles and sweeps,
    the same h."""
    import layered_safety.poisson as P

    monkeypatch.setattr(P, "_BLOCK_CELLS", {"cuda": 1024, "cpu": 1024})  # the CPU's default has no block level
    runs = []
    for mode in ("never", "always"):
        monkeypatch.setattr(P, "_TILE_SMOOTHER", mode)
        nx, ny = n
        mc = ls.MapConfig(size_cells=(nx, ny), resolution=RES)
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=2, **cfg),
                                       device=device, nworld=nworld)
        # The tile smoother serves the finest level, unless that is the block level.
        assert psf._tile_smoother == (mode == "always" and psf._block_level != 0)
        rng = np.random.default_rng(7)
        maps = np.stack([random_map(rng, max(nx, ny), blobs=4 + 4 * w)[:ny, :nx]
                         for w in range(nworld)]).astype(np.float32)
        frames = []
        for t in range(2):
            if t:
                maps[0, 5:9, 5:12] = 1.0
            fields = psf.update_batch(maps, np.zeros((nworld, 2)), 0.1 * t)
            frames.append([(f.values.numpy().copy(), f.diagnostics.cycles, f.diagnostics.sweeps, f.converged)
                           for f in fields])
        runs.append((psf, frames))
    for fa, fb in zip(runs[0][1], runs[1][1]):
        for a, b in zip(fa, fb):
            assert a[1:] == b[1:] and a[3]
            assert np.max(np.abs(a[0] - b[0])) <= 1e-10 * np.max(np.abs(a[0]))
    return runs


@pytest.mark.parametrize("cfg", [{}, {"border": "neumann"}, {"pre_smooth": 0, "post_smooth": 2},
                                 {"pre_smooth": 3, "post_smooth": 0}, {"solver": "sor"}, {"acceleration": "gcr"}])
def test_tile_smoother_solve_is_the_per_level_solve(device, monkeypatch, cfg):
    _solve_both(device, monkeypatch, (64, 48), nworld=2, **cfg)


def test_grid_without_a_block_level(device, monkeypatch):
    """132 x 132: levels 132, 66, 33 (33^2 > 1024 cells and odd): no block V-cycle; both smoothers, vs spsolve."""
    runs = _solve_both(device, monkeypatch, (132, 132))
    psf, h = runs[1][0], runs[1][1][1][0][0]
    assert psf._block_level is None and psf.num_levels == 3
    phi = psf._phi.numpy()[0]
    A, b = reference_system(phi[0], *reference_flux_forcing(phi[0])[:2])
    ref = spla.spsolve(A.tocsc(), b).reshape(phi[0].shape)
    assert np.linalg.norm(h[0] - ref) / np.linalg.norm(ref) <= 1e-4


def test_whole_grid_in_the_block_v_cycle_with_gcr(device, monkeypatch):
    """32 x 32: the block V-cycle is the whole V-cycle (GCR's preconditioner); h = spsolve's."""
    runs = _solve_both(device, monkeypatch, (32, 32), nworld=2, acceleration="gcr")
    psf, fields = runs[1][0], runs[1][1][1]
    assert psf._block_level == 0
    phi = psf._phi.numpy()
    for w, (h, *_rest) in enumerate(fields):
        for k in range(phi.shape[1]):
            A, b = reference_system(phi[w, k], *reference_flux_forcing(phi[w, k])[:2])
            ref = spla.spsolve(A.tocsc(), b).reshape(phi[w, k].shape)
            assert np.linalg.norm(h[k] - ref) / np.linalg.norm(ref) <= 1e-4


def test_too_many_sweeps_for_the_tile_smoother_fall_back_to_per_cell_sweeps(monkeypatch):
    import layered_safety.poisson as P

    monkeypatch.setattr(P, "_TILE_SMOOTHER", "always")
    assert make(64, 2, pre_smooth=2, post_smooth=2)._tile_smoother
    assert not make(64, 2, pre_smooth=2, post_smooth=8)._tile_smoother  # ~(16 + 34)^2 x 20 B > 48 KB


def test_reductions_launch_one_cell_a_thread_up_to_a_budget_of_blocks_an_sm():
    """``_reduce_blocks``: ceil(cells / block) blocks a group while they fit in ``_REDUCE_BLOCKS_PER_SM`` an SM in
    all, else the budget shared by the groups, never fewer than one a group (a CPU device has no SMs)."""
    from types import SimpleNamespace

    import layered_safety.poisson as P

    gpu = SimpleNamespace(sm_count=132)
    budget = P._REDUCE_BLOCKS_PER_SM * 132
    assert P._reduce_blocks(gpu, 100 * P._BLOCK_DIM - 7, 1) == 100 <= budget
    assert P._reduce_blocks(gpu, 512 * 512 * 64, 1) == budget
    assert P._reduce_blocks(gpu, 512 * 512, 64) == budget // 64
    assert P._reduce_blocks(gpu, 512 * 512, 10 * budget) == 1
    assert P._reduce_blocks(SimpleNamespace(sm_count=0), 10 ** 6, 1) == P._REDUCE_BLOCKS_PER_SM


@pytest.mark.parametrize("few_blocks", [False, True])
def test_cuda_forms_of_the_norms_and_region_statistics_match_the_row_forms(device, few_blocks):
    """residual_norms_cells / measure_regions_cells (threads over cells, block reductions) = the CPU's slice and
    row kernels (residual_norms_slices on the cells list_off_mask lists, measure_regions), with one cell a thread
    and with a few blocks whose threads stride over many cells (a large grid on CUDA); the row kernel's off-mask
    cells in C++ (``off_mask_residual_squares``) give the bits of its Warp loop."""
    import warp as wp
    from layered_safety.kernels import poisson as kp

    psf = _batch(device, (78, 52), K=3, nworld=2)  # (78: rows of the norms' four partial sums and a remainder)
    top, n, K = psf._levels[0], 2, 3
    top.u.assign(np.random.default_rng(2).normal(size=top.u.shape))
    s_min = wp.float64(psf.config.min_fraction)
    bd = 256 if wp.get_device(device).is_cuda else 1  # Warp runs blocks of one thread on the CPU
    out = {}
    for form in ("rows", "cells"):
        r2, b2 = wp.zeros(n, dtype=wp.float64, device=device), wp.zeros(n, dtype=wp.float64, device=device)
        stats = wp.zeros((n, K, 6), dtype=float, device=device)
        if form == "rows":
            wp.launch(kp.mark_regular, dim=top.phi.shape, device=device, inputs=[top.phi.shape[3], top.phi,
                                                                                psf._no_arms, 0], outputs=[top.regular])
            cells = wp.full((n, K, top.ny * top.nx), -1, dtype=int, device=device)
            count = wp.zeros((n, K), dtype=int, device=device)
            wp.launch(kp.list_off_mask, dim=(n, K), device=device, inputs=[top.regular], outputs=[cells, count])
            off = top.regular.numpy() != 1
            assert off.any() and (~off).any() and np.array_equal(count.numpy(), off.sum(axis=(2, 3)))
            for native in (0, 1):  # the off-mask cells by Warp code / in C++
                r2n, b2n = (wp.zeros(n, dtype=wp.float64, device=device) for _ in range(2))
                for k0, k1 in ((0, 1), (1, K)):  # two slice views, as two cpu_threads shards launch them
                    wp.launch(kp.residual_norms_slices, dim=(n, k1 - k0), device=device,
                              inputs=[s_min, *(a[:, k0:k1] for a in (top.phi, top.u, top.rhs, psf._dirichlet,
                                                                      top.regular, cells, count)), psf._no_skip,
                                      native], outputs=[r2n, b2n] if native else [r2, b2])
            if wp.get_device(device).is_cpu:  # the same bits (CUDA may contract to FMAs in either form)
                np.testing.assert_array_equal(r2n.numpy(), r2.numpy())
            else:
                np.testing.assert_allclose(r2n.numpy(), r2.numpy(), rtol=1e-12)
            # ... and with every slice's border flipped (Dirichlet <-> Neumann): the same between the two forms
            flipped = wp.array(1 - psf._dirichlet.numpy(), dtype=int, device=device)
            got = []
            for native in (0, 1):
                r2f, b2f = (wp.zeros(n, dtype=wp.float64, device=device) for _ in range(2))
                wp.launch(kp.residual_norms_slices, dim=(n, K), device=device,
                          inputs=[s_min, top.phi, top.u, top.rhs, flipped, top.regular, cells, count, psf._no_skip,
                                  native], outputs=[r2f, b2f])
                got.append(r2f.numpy())
            assert not np.array_equal(got[0], r2.numpy())  # the border arms differ
            np.testing.assert_allclose(got[1], got[0], rtol=0 if wp.get_device(device).is_cpu else 1e-12)
            wp.launch(kp.measure_regions, dim=(n, K, top.ny), device=device, inputs=[RES, top.phi], outputs=[stats])
        else:
            full = -(-K * top.ny * top.nx // bd)
            parts = wp.full((n, 3 if few_blocks else full, 2), 7.0, dtype=wp.float64, device=device)
            wp.launch_tiled(kp.residual_norms_cells, dim=(n, parts.shape[1]), block_dim=bd,
                            device=device, inputs=[s_min, top.phi, top.u, top.rhs, psf._dirichlet, psf._no_skip],
                            outputs=[parts])
            wp.launch_tiled(kp.reduce_norms, dim=(n,), block_dim=bd, device=device, inputs=[parts, psf._no_skip],
                            outputs=[r2, b2])
            blocks = 2 if few_blocks else -(-top.ny * top.nx // bd)
            parts = wp.full(n * K * blocks * 6, 7.0, dtype=float, device=device)  # every slot is written
            wp.launch_tiled(kp.measure_regions_cells, dim=(n, K, blocks), block_dim=bd,
                            device=device, inputs=[RES, blocks, top.phi], outputs=[parts])
            wp.launch_tiled(kp.reduce_region_stats, dim=(n, K), block_dim=bd, device=device,
                            inputs=[K, blocks, parts], outputs=[stats.flatten()])
        out[form] = (r2.numpy(), b2.numpy(), stats.numpy())
    assert np.allclose(out["rows"][0], out["cells"][0], rtol=1e-10) and np.all(out["rows"][0] > 0)
    assert np.allclose(out["rows"][1], out["cells"][1], rtol=1e-10) and np.all(out["rows"][1] > 0)
    assert np.allclose(out["rows"][2], out["cells"][2], rtol=1e-4, atol=1e-6) and np.all(out["rows"][2][..., 5] > 0)


@pytest.mark.parametrize("cfg", [{}, {"pre_smooth": 2, "post_smooth": 2}, {"border": "neumann"}])
def test_grid_vcycle_is_the_per_level_launches(device, monkeypatch, cfg):
    """Every V-cycle of the loop as one launch of ``grid_vcycle_kernel`` (``_GRID_VCYCLE``; on CUDA one block an SM
    with grid barriers, on the CPU one thread): the same h bit for bit, V-cycles and sweeps as the per-level
    launches (CUDA's per-cell kernels, ``_CPU_ROW_KERNELS`` off), over two worlds, a cold and two warm frames, three
    per-cell levels above the block level."""
    import layered_safety.poisson as P

    monkeypatch.setattr(P, "_CPU_ROW_KERNELS", False)
    monkeypatch.setattr(P, "_BLOCK_CELLS", {"cuda": 64, "cpu": 64})
    runs = []
    for grid in (False, True):
        monkeypatch.setattr(P, "_GRID_VCYCLE", {"cuda": (1 << 40) * grid, "cpu": (1 << 40) * grid})
        mc = ls.MapConfig(size_cells=(72, 56), resolution=RES)
        # (the grid V-cycle smooths every level as the finest: the default below it is otherwise)
        pc = ls.PoissonConfig(num_theta=2, **cfg).smoothing_for(wp.get_device(device).is_cuda)
        pc = pc.replace(coarse_pre_smooth=pc.pre_smooth, coarse_post_smooth=pc.post_smooth)
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), pc, device=device, nworld=2)
        assert (psf._grid is not None) == grid and psf._block_level == 3
        rng = np.random.default_rng(9)
        maps = np.stack([random_map(rng, 72, blobs=3 + 4 * w)[:56, :72] for w in range(2)]).astype(np.float32)
        frames = []
        for t in range(3):
            if t:
                maps[0, 5:9, 5 + t:12 + t] = 1.0
            fields = psf.update_batch(maps, np.zeros((2, 2)), 0.1 * t)
            frames.append([(f.values.numpy().copy(), f.diagnostics.cycles, f.diagnostics.sweeps, f.converged,
                            f.diagnostics.fallback) for f in fields])
        runs.append(frames)
    for fa, fb in zip(*runs):
        for a, b in zip(fa, fb):
            assert a[1:] == b[1:] and a[3] and not a[4] and a[1] >= 3
            np.testing.assert_array_equal(a[0], b[0])


def test_grid_vcycle_is_left_out_when_the_coarse_levels_smooth_otherwise(monkeypatch):
    """The grid V-cycle runs every level with the finest level's sweeps, so a solver whose coarse levels smooth
    otherwise (``coarse_pre_smooth`` / ``coarse_post_smooth``, or the default V(2,2) below V(1,1)) keeps to the
    per-level launches."""
    import layered_safety.poisson as P

    monkeypatch.setattr(P, "_CPU_ROW_KERNELS", False)
    monkeypatch.setattr(P, "_BLOCK_CELLS", {"cuda": 64, "cpu": 64})
    monkeypatch.setattr(P, "_GRID_VCYCLE", {"cuda": 1 << 40, "cpu": 1 << 40})
    mc = ls.MapConfig(size_cells=(72, 56), resolution=RES)
    ones = {"pre_smooth": 1, "post_smooth": 1}
    for counts, grid in (({}, False), (ones, True),
                         ({**ones, "coarse_pre_smooth": 1, "coarse_post_smooth": 1}, True),
                         ({**ones, "coarse_pre_smooth": 2, "coarse_post_smooth": 2}, False)):
        cfg = ls.PoissonConfig(num_theta=2, **counts)
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), cfg, device=TEST_DEVICE)
        assert (psf._grid is not None) == grid


def test_more_smoothing_below_the_finest_level_shrinks_the_residual_faster(device):
    """V(1,1) on the finest level with V(2,2) on the levels below it (``coarse_pre_smooth`` /
    ``coarse_post_smooth``: a more accurate coarse-grid correction) leaves a smaller residual after the same V-cycles
    than V(1,1) everywhere on the crowded map, and converges to spsolve's h."""
    residuals = []
    for finest, coarse in ((1, 1), (1, 2), (2, 2)):
        f = make(128, 2, ls.Footprint.go2(), device, pre_smooth=finest, post_smooth=finest, coarse_pre_smooth=coarse,
                 coarse_post_smooth=coarse, tolerance=1e-13, max_cycles=6).solve(crowded_map(), (0.0, 0.0))
        assert f.diagnostics.cycles == 6 and not f.converged and not f.diagnostics.fallback
        residuals.append(f.diagnostics.residual)
    assert residuals[1] < 0.8 * residuals[0], residuals
    assert residuals[2] != residuals[1]  # (the finest level's counts stay its own)
    f = make(128, 2, ls.Footprint.go2(), device, pre_smooth=1, post_smooth=1, coarse_pre_smooth=2,
             coarse_post_smooth=2).solve(crowded_map(), (0.0, 0.0))
    assert f.converged and not f.diagnostics.fallback
    phi, h = f.clearance.numpy().copy(), f.values.numpy().copy()
    for k in range(2):
        A, b = reference_system(phi[k], *reference_flux_forcing(phi[k])[:2])
        ref = spla.spsolve(A.tocsc(), b).reshape(phi[k].shape)
        assert np.linalg.norm(h[k] - ref) / np.linalg.norm(ref) <= 1e-5


def test_block_vcycle_in_shared_memory_is_the_global_scratch_one(device, monkeypatch):
    """CUDA: the block V-cycle with its levels' u and b in shared memory (``_BLOCK_SHARED``) gives the bits of the
    one in global scratch: whole solves, cold and warm, two worlds, V(1,1) and V(2,2)."""
    import warp as wp

    import layered_safety.poisson as P

    if not wp.get_device(device).is_cuda:
        pytest.skip("the CPU's block V-cycle always works in global scratch")
    runs = []
    for shared in (False, True):
        monkeypatch.setattr(P, "_BLOCK_SHARED", shared)
        frames = []
        for smooth in (1, 2):
            mc = ls.MapConfig(size_cells=(120, 120), resolution=RES)
            psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1),
                                           ls.PoissonConfig(num_theta=3, pre_smooth=smooth, post_smooth=smooth),
                                           device=device, nworld=2)
            assert psf._block_level is not None and psf._block_level > 0
            rng = np.random.default_rng(5)
            maps = np.stack([random_map(rng, 120, blobs=4 + 3 * w) for w in range(2)]).astype(np.float32)
            for t in range(2):
                maps[0, 10:14, 10 + t:20 + t] = 1.0
                for f in psf.update_batch(maps, np.zeros((2, 2)), 0.1 * t):
                    frames.append((f.values.numpy().copy(), f.diagnostics.cycles, f.converged))
        runs.append(frames)
    for a, b in zip(*runs):
        assert a[1:] == b[1:] and a[2]
        np.testing.assert_array_equal(a[0], b[0])


@pytest.mark.cpu_only("cpu_threads shards")
def test_grid_vcycle_leaves_cpu_threads_to_the_per_level_path(monkeypatch):
    """``cpu_threads`` shards (copies of the solver, each on its slices) run the per-level V-cycles: with the grid
    V-cycle selected, a sharded solver has none, and its frames (cold and warm) are those of the same solver without
    it, bit for bit (a grid V-cycle there would read norms no launch wrote, or launch over every slice from each
    shard)."""
    import layered_safety.poisson as P

    monkeypatch.setattr(P, "_CPU_ROW_KERNELS", False)
    monkeypatch.setattr(P, "_BLOCK_CELLS", {"cuda": 64, "cpu": 64})
    runs = []
    for grid in (False, True):
        monkeypatch.setattr(P, "_GRID_VCYCLE", {"cuda": 0, "cpu": (1 << 40) * grid})
        mc = ls.MapConfig(size_cells=(72, 56), resolution=RES)
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=4),
                                       device="cpu", cpu_threads=2)
        assert psf._shards and psf._grid is None and all(sh._grid is None for sh in psf._shards)
        occ = random_map(np.random.default_rng(3), 72, blobs=4)[:56, :72].astype(np.float32)
        frames = []
        for t in range(2):
            occ[5:9, 5 + t:12 + t] = 1.0
            f = psf.solve(occ, (0.0, 0.0), t=0.1 * t)
            frames.append((f.values.numpy().copy(), f.diagnostics.cycles, f.converged))
        runs.append(frames)
    for a, b in zip(*runs):
        assert a[1:] == b[1:] and a[2]
        np.testing.assert_array_equal(a[0], b[0])


def test_grid_vcycle_whose_blocks_cannot_all_be_resident_falls_back_to_sor(device, monkeypatch):
    """CUDA: a grid V-cycle launched with 16 times the blocks an SM holds (so its grid barriers can never complete)
    ends anyway: each barrier gives up after its timeout and switches the solve to SOR, which converges from what
    the launch left; the diagnostics say ``fallback``, and h is the per-level launches' solution to the tolerance."""
    import warp as wp

    import layered_safety.kernels.poisson as kp
    import layered_safety.poisson as P

    if not wp.get_device(device).is_cuda:
        pytest.skip("the CPU runs the grid V-cycle as one thread: no barrier waits")
    monkeypatch.setattr(P, "_BLOCK_CELLS", {"cuda": 64, "cpu": 64})
    monkeypatch.setattr(kp, "GRID_BARRIER_TIMEOUT_NS", 1_000_000)
    rng = np.random.default_rng(9)
    occ = random_map(rng, 72, blobs=4)[:56, :72].astype(np.float32)
    h = {}
    for grid, per_sm in ((False, 1), (True, 16)):
        monkeypatch.setattr(P, "_GRID_VCYCLE", {"cuda": (1 << 40) * grid, "cpu": 0})
        monkeypatch.setattr(P, "_GRID_BLOCKS_PER_SM", per_sm)
        mc = ls.MapConfig(size_cells=(72, 56), resolution=RES)
        cfg = ls.PoissonConfig(num_theta=2, pre_smooth=1, post_smooth=1)  # every level alike: the grid V-cycle's
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), cfg, device=device)
        assert (psf._grid is not None) == grid
        f = psf.solve(occ, (0.0, 0.0))
        assert f.converged and f.diagnostics.fallback == grid
        h[grid] = f.values.numpy()
    np.testing.assert_allclose(h[True], h[False], atol=2e-3 * np.abs(h[False]).max())


def test_multigrid_with_the_tile_smoother_on_every_device(device, monkeypatch):
    """The whole solve through the tile smoother (also on the CPU) matches spsolve."""
    import layered_safety.poisson as P

    monkeypatch.setattr(P, "_TILE_SMOOTHER", "always")
    occ = random_map(np.random.default_rng(8), 64)
    psf = make(64, 2, ls.Footprint.box(0.2, 0.1), device)
    assert psf._tile_smoother
    field = psf.solve(occ, (0.0, 0.0))
    assert field.diagnostics.converged
    phi = field.clearance.numpy().copy()
    h = field.values.numpy().copy()
    for k in range(2):
        A, b = reference_system(phi[k], *reference_flux_forcing(phi[k])[:2])
        ref = spla.spsolve(A.tocsc(), b).reshape(phi[k].shape)
        assert np.linalg.norm(h[k] - ref) / np.linalg.norm(ref) <= 1e-4


@pytest.mark.parametrize("fp", [ls.Footprint.box(0.20, 0.10), ls.Footprint.circle(0.07),
                                ls.Footprint.polygon([(0.1, 0.0), (-0.1, 0.08), (-0.05, 0.0), (-0.1, -0.08)])])
def test_boundary_sweep_split_by_rows_gives_the_same_clearance(device, fp):
    """The GPU form of the boundary sweep (one thread per row of each box, a few lanes striding over the boundary
    cells) = one thread per boundary cell = the CPU's C++ row minima (``min_into_row``, plain stores: the CPU
    only, where no two threads run at once)."""
    import warp as wp

    occ = random_map(np.random.default_rng(9), 40, blobs=5)
    phis = []
    forms = [(False, None, False), (True, None, False), (True, 7, False), (False, 3, False)]  # lanes < cells: strided
    if not wp.get_device(device).is_cuda:
        forms += [(False, None, True), (False, 3, True)]
    for split, lanes, plain in forms:
        psf = make(40, 5, fp, device, theta_period=2 * math.pi)
        psf._split_rows, psf._scatter_lanes, psf._plain_min = split, lanes, plain
        phis.append(psf.solve(occ, (0.0, 0.0)).clearance.numpy().copy())
    assert psf._boundary_count.numpy()[0] > 7
    for phi in phis[1:]:
        assert np.array_equal(phis[0], phi)


def test_boundary_sweep_lanes_with_worlds_of_different_boundary_counts(device):
    import warp as wp

    mc = ls.MapConfig(size_cells=(40, 40), resolution=RES)
    rng = np.random.default_rng(3)
    maps = np.stack([random_map(rng, 40, blobs=2), random_map(rng, 40, blobs=8)]).astype(np.float32)
    phis = []
    for split, lanes in ((False, None), (True, 5), (True, 2048)):
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=3), device=device,
                                       nworld=2)
        psf._split_rows, psf._scatter_lanes, psf._plain_min = split, lanes, False
        psf.update_batch(maps, np.zeros((2, 2)), 0.0)
        phis.append(psf._phi.numpy().copy())
    if not wp.get_device(device).is_cuda:  # the CPU's C++ row minima, two worlds
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=3), device=device,
                                       nworld=2)
        assert psf._plain_min and not psf._split_rows
        psf.update_batch(maps, np.zeros((2, 2)), 0.0)
        phis.append(psf._phi.numpy().copy())
    counts = psf._boundary_count.numpy()
    assert counts[0] != counts[1] and min(counts) > 5
    for phi in phis[1:]:
        assert np.array_equal(phi, phis[0])


@pytest.mark.cpu_only("cpu_threads is a CPU feature (one thread per group of slices); CUDA ignores it")
@pytest.mark.parametrize("cfg", [{}, {"solver": "sor"}, {"border": "neumann", "pre_smooth": 1, "post_smooth": 3},
                                 {"pre_smooth": 1, "post_smooth": 1, "coarse_pre_smooth": 2,
                                  "coarse_post_smooth": 3}])
def test_cpu_threads_give_the_same_solves(cfg, monkeypatch):
    """cpu_threads > 1 (each thread on its own slices) = one thread: the same cycles, h, dh/dt, clearance and packed
    derivatives, for two worlds over cold and warm frames, also through the tile smoother (serialised on the CPU)
    and with uneven shards. The shards add their norms in their V-cycles a slice at a time (2 threads) or by a
    launch of their own (the tile smoother's 3)."""
    import layered_safety.poisson as P

    results = []
    for threads, tiles in ((1, "never"), (2, "never"), (3, "always")):
        monkeypatch.setattr(P, "_TILE_SMOOTHER", tiles)
        mc = ls.MapConfig(size_cells=(64, 48), resolution=RES)
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=5, **cfg),
                                       device="cpu", nworld=2, cpu_threads=threads)
        assert (psf._shards is None) == (threads == 1)
        assert psf._fused_norms == (tiles == "never")
        # The shards run the packed kernels on views of the parent's rows (not phi's rows, the slower fallback).
        assert all((a.packed is None) == (b.packed is None) for sh in psf._shards or [] for a, b in
                   zip(psf._levels, sh._levels))
        rng = np.random.default_rng(11)
        maps = np.stack([random_map(rng, 64, blobs=b)[:48] for b in (4, 9)]).astype(np.float32)
        frames = []
        for t in range(3):
            maps[0, 10 + t:14 + t, 20:26] = 1.0
            fields = psf.update_batch(maps, np.zeros((2, 2)), 0.1 * t)
            frames.append([(f.values.numpy().copy(), None, f.diagnostics.cycles, f.diagnostics.sweeps, f.converged)
                           for f in fields])
            frames.append([(psf._dhdt.numpy().copy(), None, 0, 0, True), (psf._phi.numpy().copy(), None, 0, 0, True),
                           (psf._field.numpy().copy(), None, 0, 0, True)])
        results.append(frames)
    assert np.any(results[0][-1][0][0])  # dh/dt of the last frame is not all zero: the comparison has teeth
    for other in results[1:]:
        for fa, fb in zip(results[0], other):
            for a, b in zip(fa, fb):
                assert a[2:] == b[2:] and a[4]
                assert np.max(np.abs(a[0] - b[0])) <= 1e-12 * np.max(np.abs(a[0]))


@pytest.mark.cpu_only("cpu_threads is a CPU feature: on CUDA no shards are made, whatever the count")
def test_cpu_threads_validation_and_gcr():
    def build(threads, **cfg):
        mc = ls.MapConfig(size_cells=(32, 32), resolution=RES)
        return ls.PoissonSafetyFunction(mc, ls.Footprint.circle(0.0), ls.PoissonConfig(num_theta=4, **cfg),
                                        device="cpu", cpu_threads=threads)

    for bad in (0, -1, "many", 1.5, True):
        with pytest.raises(ConfigError):
            build(bad)
    assert len(build(8)._shards) == 4  # at most one thread per slice
    assert build("auto") is not None
    assert build(2, acceleration="gcr")._shards is None  # GCR's dot products span slices: one thread


# ---------------------------------------------------------------------------------------------- coarse rows
def reference_coarse_arms(phi0, block, dirichlet=True):
    """Plain-Python reference of ``coarse_arms`` for one slice: (coarse phi, arms [cy, cx, 4]) at ``block``."""
    ny, nx = phi0.shape
    cy, cx = ny // block, nx // block
    phic = phi0.astype(np.float64)
    for _ in range(block.bit_length() - 1):  # the mean of the four children, 0 (pinned) where one of them is
        q = phic.reshape(phic.shape[0] // 2, 2, phic.shape[1] // 2, 2)
        phic = np.where((q == 0).any(axis=(1, 3)), 0.0, q.mean(axis=(1, 3)))
    arms = np.empty((cy, cx, 4))
    for iy in range(cy):
        for ix in range(cx):
            p = phic[iy, ix]
            if p == 0.0:
                arms[iy, ix] = 2.0
                continue
            for a, (axis, step) in enumerate(((1, -1), (1, 1), (0, -1), (0, 1))):  # -x, +x, -y, +y
                n_along = nx if axis == 1 else ny
                start = (ix if axis == 1 else iy) * block
                across = (iy if axis == 1 else ix) * block
                c = start + (block - 1) / 2.0
                dists = []
                crossed = False
                for j in range(block):
                    line = phi0[across + j, :] if axis == 1 else phi0[:, across + j]
                    f = lambda t: np.interp(np.clip(t, 0, n_along - 1), np.arange(n_along), line)  # noqa: E731
                    # breakpoints of the piecewise-linear line between the two centres
                    ts = [c] + [float(t) for t in np.arange(np.floor(c) + 1, np.ceil(c + block))] if step > 0 else \
                         [c] + [float(t) for t in np.arange(np.ceil(c) - 1, np.floor(c - block), -1)]
                    ts.append(c + step * block)
                    v = [f(t) for t in ts]
                    if (v[0] > 0) != (p > 0):
                        continue
                    d = 1.0
                    for t0, t1, v0, v1 in zip(ts[:-1], ts[1:], v[:-1], v[1:]):
                        if (v1 > 0) != (p > 0):
                            d = min(abs(t0 - c + (t1 - t0) * v0 / (v0 - v1)) / block, 1.0)
                            crossed = True
                            break
                    dists.append(d)
                s = float(np.mean(dists)) if dists else 1.0
                jy, jx = iy + (step if axis == 0 else 0), ix + (step if axis == 1 else 0)
                if not (0 <= jy < cy and 0 <= jx < cx):
                    arms[iy, ix, a] = s if crossed and s < 0.5 else -1.0
                elif crossed:
                    arms[iy, ix, a] = s
                elif (phic[jy, jx] > 0) == (p > 0):
                    arms[iy, ix, a] = 2.0
                else:
                    arms[iy, ix, a] = p / (p - phic[jy, jx])
    return phic, arms


def reference_level_matrix(phic, arms, dirichlet=True, s_min=1e-3):
    """The rows of a coarse level from its phi (the sign; 0: pinned) and stored arm codes [cy, cx, 4] (-x, +x, -y,
    +y: 2 a plain link to the neighbour, a length in [0, 1] a cut, negative the window border), each row by
    ``reference_row`` as ``reference_system`` builds the finest level's (see ``kernels.poisson.ARM_LINK``): a sparse
    matrix in coarse cells (a row sum_a w_a (v_a - h) = b; pinned rows h = 0)."""
    ny, nx = phic.shape
    idx = np.arange(nx * ny).reshape(ny, nx)
    rows, cols, vals = [], [], []
    for iy in range(ny):
        for ix in range(nx):
            i = idx[iy, ix]
            arm = []
            for a, (jy, jx) in enumerate(((iy, ix - 1), (iy, ix + 1), (iy - 1, ix), (iy + 1, ix))):
                code = float(arms[iy, ix, a])
                if code > 1.5:
                    arm.append((1.0, True, idx[jy, jx]))
                elif code >= 0.0:
                    arm.append((code, True, None))
                else:
                    arm.append((0.5, True, None) if dirichlet else (1.0, False, None))
            row = reference_row(phic[iy, ix], arm, s_min)
            if row is None or not any(x[1] for x in arm):  # (no active arm: no equation either)
                rows.append(i), cols.append(i), vals.append(1.0)
                continue
            diag, links = row
            for j, wgt in links:
                rows.append(i), cols.append(j), vals.append(wgt)
            rows.append(i), cols.append(i), vals.append(diag)
    return sp.csr_matrix((vals, (rows, cols)), shape=(nx * ny, nx * ny))


def reference_vcycle(mats, shapes, h, b, level, counts, coarsest, ghost):
    """One V-cycle of the documented multigrid (``layered_safety.poisson``) from ``level`` down, in plain NumPy on
    the levels' sparse rows ``mats`` ([ny, nx] ``shapes``, row-major vectors): red-black Gauss-Seidel smoothing
    (red, (iy + ix) even, first) with ``counts[level]`` = (pre, post) sweeps, the residual restricted by summing
    each coarse cell's four children, the coarse solution prolonged bilinearly (cell-centred 9/16, 3/16, 3/16,
    1/16, mirrored across the window border with sign ``ghost``), and on the coarsest level ``coarsest`` = (sweeps,
    omega) SOR sweeps (or ``coarsest(b)``, a callable: its solution, e.g. exact, ``benchmarks/mg_replica.py``)."""
    A = mats[level]
    ny, nx = shapes[level]
    diag = A.diagonal()
    colour = (np.add.outer(np.arange(ny), np.arange(nx)) % 2).ravel()

    pinned = diag > 0  # (an unpinned row's diagonal is -W < 0)

    def relax(h, sweeps, omega):
        for _ in range(sweeps):
            for c in (0, 1):
                new = np.where(pinned, 0.0, h + omega * ((b - (A @ h - diag * h)) / diag - h))
                h = np.where(colour == c, new, h)
        return h

    if level == len(mats) - 1:
        return coarsest(b) if callable(coarsest) else relax(h, *coarsest)
    pre, post = counts[level]
    h = relax(h, pre, 1.0)
    r = (b - A @ h).reshape(ny, nx)
    bc = (r[0::2, 0::2] + r[1::2, 0::2] + r[0::2, 1::2] + r[1::2, 1::2]).ravel()
    e = reference_vcycle(mats, shapes, np.zeros_like(bc), bc, level + 1, counts, coarsest, ghost)
    cy, cx = shapes[level + 1]
    ep = np.pad(e.reshape(cy, cx), 1, mode="edge")
    ep[0, :] *= ghost
    ep[-1, :] *= ghost
    ep[:, 0] *= ghost
    ep[:, -1] *= ghost
    fine = np.zeros((ny, nx))
    for dy in (0, 1):
        for dx in (0, 1):
            oy, ox = 2 * dy - 1, 2 * dx - 1  # towards the fine cell's side of its coarse cell
            c = ep[1:-1, 1:-1]
            fine[dy::2, dx::2] = (9 * c + 3 * ep[1 + oy:1 + oy + cy, 1:-1] + 3 * ep[1:-1, 1 + ox:1 + ox + cx]
                                  + ep[1 + oy:1 + oy + cy, 1 + ox:1 + ox + cx]) / 16
    return relax(h + fine.ravel(), post, 1.0)


def sign_bits_of(fine, device):
    """``kernels.poisson.sign_bits`` of a finest phi [w, k, ny, nx] (the coarse arms' input)."""
    import warp as wp

    from layered_safety.kernels import poisson as kp

    n, K, ny, nx = fine.shape
    bits = wp.zeros((n, K, -(-max(nx, ny) // kp.SIGN_WORD_BITS), ny + nx), dtype=wp.uint32, device=device)
    wp.launch(kp.sign_bits, dim=bits.shape, inputs=[fine], outputs=[bits], device=device)
    return bits


def test_sign_bits_are_the_sides_of_rows_and_columns(device):
    """``sign_bits``: bit j of word q of line L ([w, k, q, L]) is phi > 0 at 32 q + j along row L (L < ny) or column
    L - ny, 0 past the window's edge, on a window whose sides are not multiples of 32 (zeros are not > 0)."""
    import warp as wp

    rng = np.random.default_rng(11)
    phi = rng.normal(size=(2, 3, 45, 70)).astype(np.float32)
    phi[0, 1, 7, :] = 0.0
    fine = wp.array(phi, dtype=float, device=device)
    bits = sign_bits_of(fine, device).numpy()
    assert bits.shape == (2, 3, 3, 45 + 70)
    if not wp.get_device(device).is_cuda:  # the CPU's C++ form, a slice a thread: the same words
        from layered_safety.kernels import poisson as kp

        native = wp.full(bits.shape, 7, dtype=wp.uint32, device=device)
        wp.launch(kp.sign_bits_slices, dim=(2, 3), inputs=[fine], outputs=[native], device=device)
        np.testing.assert_array_equal(native.numpy(), bits)
    for lines, n in ((phi > 0, 70), (np.swapaxes(phi > 0, 2, 3), 45)):
        padded = np.zeros((*lines.shape[:3], 96), dtype=np.uint64)
        padded[..., :n] = lines
        want = (padded.reshape(*lines.shape[:3], 3, 32) << np.arange(32, dtype=np.uint64)).sum(axis=-1)
        got = np.swapaxes(bits[..., :45] if n == 70 else bits[..., 45:], 2, 3)
        np.testing.assert_array_equal(got, want.astype(np.uint32))


def crossing_field(ny, nx, clamp, seed):
    """A clamped phi with many crossings, thin walls and gaps, deep free and obstacle blocks and a pinned cell."""
    rng = np.random.default_rng(seed)
    phi0 = np.clip(rng.normal(size=(ny, nx)) * 2.0 + 0.3, -clamp, clamp).astype(np.float32)
    phi0[16:, 20:] = clamp  # deep free blocks ...
    phi0[:8, 24:] = -clamp  # ... and deep obstacle blocks
    phi0[5, 3] = 0.0  # a pinned fine cell pins its coarse cells
    phi0[:, 13] = -0.2  # a one-cell wall ...
    phi0[10:12, 13] = 0.4  # ... with a gap
    return phi0


def sparse_field(ny, nx, clamp, seed):
    """A clamped distance-like phi (cells) around a few discs and a wall with a gap: long runs on one side, so the
    walks' first changes of side fall anywhere along lines of several sign words."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:ny, 0:nx] + 0.5
    d = np.full((ny, nx), np.inf)
    for cy, cx, r in zip(rng.uniform(0, ny, 7), rng.uniform(0, nx, 7), rng.uniform(0.4, 3.0, 7)):
        d = np.minimum(d, np.hypot(yy - cy, xx - cx) - r)
    d = np.minimum(d, np.where((yy < 0.6 * ny) | (yy > 0.6 * ny + 5), np.abs(xx - 0.7 * nx) - 0.3, np.inf))
    return np.clip(0.3 * d, -clamp, clamp).astype(np.float32)


@pytest.mark.parametrize("tiles", [False, True])
@pytest.mark.parametrize("border,counts", [("dirichlet", None), ("neumann", None), ("dirichlet", (2, 1, 1, 3))])
def test_vcycles_match_an_independent_numpy_multigrid(device, monkeypatch, border, counts, tiles):
    """The solver's V-cycles (from h = 0, no full-multigrid start) are those of a plain NumPy multigrid written from
    the documentation (``reference_vcycle``) on the same right-hand side: the finest level's rows from phi
    (``reference_system``), the coarse levels' from the solver's stored arms and coarse phi (``reference_level_matrix``;
    the arms themselves are tested against a reference walk), red-black smoothing with the solver's counts (the
    defaults: V(1,2) on the finest level, V(2,2) below; and given ones), restriction, bilinear prolongation and the
    coarsest level's SOR sweeps. After 1, 2 and 3 V-cycles h agrees to 1e-9 of its size, on two slices of a 64 x 48
    window with discs cut through by both borders (so that prolongation mirrors across them), on whatever device
    runs: by default CUDA's per-cell launches on the finest level (below 100^2 cells) and its block V-cycle from
    level 1, the CPU's C++ rows a slice at a time; with ``tiles`` CUDA's wiring on both devices with every level
    above a block V-cycle of the coarsest one by packed tiles of 8."""
    import layered_safety.poisson as P

    if tiles:
        monkeypatch.setattr(P, "_CPU_ROW_KERNELS", False)  # the CPU runs CUDA's per-cell and tile kernels
        monkeypatch.setattr(P, "_BLOCK_CELLS", {"cuda": 64, "cpu": 64})
        monkeypatch.setattr(P, "_PACKED_TILES", {"cuda": 8, "cpu": 8})
        monkeypatch.setattr(P, "_PACKED_TILE_MIN_CELLS", 0)
        monkeypatch.setattr(P, "_PACKED_TILE_MIN_COARSE_CELLS", 0)

    ny, nx, K = 48, 64, 2
    xs = (np.arange(nx) + 0.5) * RES
    ys = (np.arange(ny) + 0.5) * RES
    X, Y = np.meshgrid(xs, ys)
    discs = [[(0.3, 0.6, 0.28), (1.55, 0.35, 0.4), (2.0, 1.45, 0.3), (0.9, 1.2, 0.12)],
             [(0.05, 0.2, 0.3), (1.1, 0.8, 0.35), (2.1, 0.6, 0.22), (1.3, 1.55, 0.2)]]
    phi = np.stack([np.min([np.hypot(X - x, Y - y) - r for x, y, r in d], axis=0) for d in discs]).astype(np.float32)
    smoothing = {} if counts is None else dict(zip(("pre_smooth", "post_smooth", "coarse_pre_smooth",
                                                    "coarse_post_smooth"), counts))
    for cycles in (1, 2, 3):
        psf = ls.PoissonSafetyFunction(ls.MapConfig(size_cells=(nx, ny), resolution=RES), ls.Footprint.circle(0.0),
                                       ls.PoissonConfig(num_theta=K, border=border, tolerance=1e-15, max_cycles=cycles,
                                                        max_skipped_checks=0, **smoothing), device=device)
        psf._use_fmg = False
        d = psf.solve_clearance(phi, (0.0, 0.0)).diagnostics
        assert d.cycles == cycles and not d.converged and not d.fallback
        cfg = psf.config
        assert (cfg.pre_smooth, cfg.post_smooth, cfg.coarse_pre_smooth, cfg.coarse_post_smooth) == (counts or (1, 2, 2, 2))
        levels = psf._levels
        assert [(lev.ny, lev.nx) for lev in levels] == [(48, 64), (24, 32), (12, 16), (6, 8)]
        if tiles:
            assert psf._tiled_levels == {0, 1, 2} and psf._block_level == 3
        last = levels[-1]
        coarsest = (psf._coarsest_sweeps, 2.0 / (1.0 + math.sin(math.pi / max(last.nx, last.ny))))
        level_counts = [(cfg.pre_smooth, cfg.post_smooth)] + [(cfg.coarse_pre_smooth, cfg.coarse_post_smooth)] * 3
        u = psf._u.numpy()[0]
        rhs = levels[0].rhs.numpy()[0]
        dirichlet = psf._dirichlet.numpy()[0]
        for k in range(K):
            finest, _ = reference_system(levels[0].phi.numpy()[0, k], 0.0, 0.0, dirichlet=bool(dirichlet[k]),
                                         s_min=cfg.min_fraction)
            mats = [finest] + [reference_level_matrix(lev.phi.numpy()[0, k], lev.arms.numpy()[0, k],
                                                      bool(dirichlet[k]), cfg.min_fraction) for lev in levels[1:]]
            h = np.zeros(nx * ny)
            for _ in range(cycles):
                h = reference_vcycle(mats, [(lev.ny, lev.nx) for lev in levels], h, rhs[k].ravel(), 0, level_counts,
                                     coarsest, -1.0 if dirichlet[k] else 1.0)
            np.testing.assert_allclose(u[k].ravel(), h, rtol=0, atol=1e-9 * np.abs(h).max())
            assert np.abs(h).max() > 0


@pytest.mark.parametrize("field", ["crossings", "sparse"])
def test_coarse_arms_match_the_reference_walk(device, field):
    """``coarsen_clearance`` + ``coarse_arms`` = a plain-Python walk along every fine line (np.interp), in the four
    kernel forms: on a field with many crossings, thin walls and gaps (24 x 32, blocks 2, 4, 8), and on a sparse one
    whose lines span several sign words with their first change of side anywhere (64 x 96, blocks 2 to 32); two
    worlds of two slices, each slice a different field (flipped, shifted), each against its own reference."""
    import warp as wp

    from layered_safety.kernels import poisson as kp

    clamp = 0.8  # as the lifting clamps phi: whole blocks at +-clamp take coarse_arms' no-walk path (bound = clamp)
    if field == "crossings":
        ny, nx, blocks = 24, 32, (2, 4, 8)
        phi0 = crossing_field(ny, nx, clamp, 3)
    else:
        ny, nx, blocks = 64, 96, (2, 4, 8, 16, 32)
        phi0 = sparse_field(ny, nx, clamp, 5)
    # two worlds of two slices, each its own field (the kernels address each thread's (w, k) slice)
    slices = np.stack([phi0, phi0[::-1], phi0[:, ::-1], np.roll(phi0, 5, axis=1)]).reshape(2, 2, ny, nx)
    fine = wp.array(np.ascontiguousarray(slices), dtype=float, device=device)
    bits = sign_bits_of(fine, device)
    for block in blocks:
        shape = (2, 2, ny // block, nx // block)
        level = fine
        for b in range(1, block.bit_length()):
            coarse = wp.zeros((2, 2, ny >> b, nx >> b), dtype=float, device=device)
            wp.launch(kp.coarsen_clearance, dim=coarse.shape, inputs=[level], outputs=[coarse], device=device)
            level = coarse
        refs = [reference_coarse_arms(slices[w, k], block) for w in range(2) for k in range(2)]
        np.testing.assert_allclose(level.numpy().reshape(4, *shape[2:]), np.stack([r[0] for r in refs]), rtol=1e-5,
                                   atol=1e-6)
        arms_ref = np.stack([r[1] for r in refs]).reshape(*shape, 4)
        forms = [(form, bound, bits_from) for form in ("cells", "rows", "split", "cells_capped", "split_capped", "tiled")
                 for bound in (1e30, clamp) for bits_from in (2, 1 << 30)]
        for form, bound, bits_from in forms:
            # a thread a coarse cell / a coarse row / an arm (into the float view of the same memory) / a block a
            # coarse cell (its lines shared); without and with the bound on |phi|; the first changes of side found
            # in the sign bits / by walking every sample
            arms = wp.zeros(shape, dtype=wp.vec4, device=device)
            inputs = [block, bound, fine, bits, bits_from, level]
            if form in ("cells", "cells_capped"):  # the uncapped kernel and its twin under the register cap
                kernel = kp.coarse_arms if form == "cells" else kp.coarse_arms_capped
                wp.launch(kernel, dim=shape, inputs=inputs, outputs=[arms], device=device)
            elif form == "rows":
                wp.launch(kp.coarse_arms_rows, dim=shape[:3], inputs=inputs, outputs=[arms], device=device)
            elif form in ("split", "split_capped"):
                flat = wp.array(ptr=arms.ptr, dtype=float, shape=(*shape[:3], 4 * shape[3]), device=device)
                kernel = kp.coarse_arms_split if form == "split" else kp.coarse_arms_split_capped
                wp.launch(kernel, dim=flat.shape, inputs=inputs, outputs=[flat], device=device)
            else:
                bd = 32 if wp.get_device(device).is_cuda else 3 * block  # the CPU: several lines a thread
                wp.launch_tiled(kp.coarse_arms_tiled, dim=(2, 2, shape[2] * shape[3]), block_dim=bd,
                                inputs=inputs, outputs=[arms], device=device)
            got = arms.numpy()
            np.testing.assert_allclose(got, arms_ref, rtol=1e-4, atol=1e-5)
            assert np.any((got >= 0) & (got < 1.5)) and np.any(got == -1.0) and np.any(got == 2.0)  # cut, border, link
            if (form, bound, bits_from) == forms[0]:
                cells = got
            elif form != "tiled":  # each arm's lines in order (cells, rows, split, capped): the same bits in each
                np.testing.assert_array_equal(got, cells)
            if form == "tiled":  # its block reduction's own order, the same with the bits as with the samples
                if bits_from == 2:
                    tiled = got
                else:
                    np.testing.assert_array_equal(got, tiled)


@pytest.mark.parametrize("levels", [1, 2, 3])
def test_coarse_tiles_give_the_per_level_kernels_bits(device, levels):
    """``coarse_tiles_kernel``: levels 1..``levels`` of coarse phi and arms and the finest phi's sign bits from one
    launch of 32 x 32 tiles in shared memory = ``coarsen_clearance``, ``coarse_arms`` and ``sign_bits``, bit for
    bit: windows whose sides are not multiples of 32 (partial tiles at the edge), taller than wide and wider than
    tall, the crowded and the sparse field, with and without the bound on |phi|, two worlds of two slices (each its
    own field), blocks of 64 threads (several passes a thread) and of 256 (more threads than the 2-cell level's
    arms of a partial tile); tiles whose region is all at +bound or all at -bound (no arm walks: their links and
    border arms without the per-arm tests) beside tiles that walk. With ``regions`` (``_REGIONS_IN_TILES``) the
    same bits, and the tiles' region statistics summed by ``reduce_region_stats`` = the row kernel
    ``measure_regions``' (the crossings exactly, areas and lengths to float32 rounding: other orders of addition)."""
    import warp as wp

    from layered_safety.kernels import poisson as kp

    clamp = 0.8
    for ny, nx, field in ((64, 96, sparse_field), (40, 24, crossing_field), (120, 72, sparse_field)):
        phi0 = field(ny, nx, clamp, 5)
        if ny == 120:  # the first tile's region all free (on the window's corner), the 3rd row's 2nd all obstacle
            phi0[:40, :40] = clamp
            phi0[56:104, 24:72] = -clamp
        slices = np.stack([phi0, phi0[::-1], phi0[:, ::-1], np.roll(phi0, 5, axis=1)]).reshape(2, 2, ny, nx)
        fine = wp.array(np.ascontiguousarray(slices), dtype=float, device=device)
        want_bits = sign_bits_of(fine, device)
        for bound, block_dim, regions in ((clamp, 64, False), (1e30, 256, False), (clamp, 256, True),
                                          (clamp, 64, True)):
            kernel = kp.coarse_tiles_kernel(levels, None, regions)
            want, level = [], fine
            for lev in range(1, levels + 1):
                coarse = wp.zeros((2, 2, ny >> lev, nx >> lev), dtype=float, device=device)
                wp.launch(kp.coarsen_clearance, dim=coarse.shape, inputs=[level], outputs=[coarse], device=device)
                arms = wp.zeros(coarse.shape, dtype=wp.vec4, device=device)
                wp.launch(kp.coarse_arms, dim=coarse.shape, inputs=[1 << lev, bound, fine, want_bits, 2, coarse],
                          outputs=[arms], device=device)
                want.append((coarse.numpy(), arms.numpy()))
                level = coarse
            outs = []  # levels past ``levels`` get the last level's shapes (not read)
            for lev in (min(j, levels) for j in (1, 2, 3)):
                outs += [wp.full((2, 2, ny >> lev, nx >> lev), 7.0, dtype=float, device=device),
                         wp.full((2, 2, ny >> lev, nx >> lev), wp.vec4(7.0), dtype=wp.vec4, device=device)]
            bits = wp.zeros(want_bits.shape, dtype=wp.uint32, device=device)
            scratch = wp.zeros(kp.coarse_tiles_cells(levels), dtype=float, device=device)
            tiles = -(-ny // 32) * -(-nx // 32)
            parts = wp.full(2 * 2 * tiles * 6, 7.0, dtype=float, device=device)  # every slot written (regions)
            wp.launch_tiled(kernel, dim=(2, 2, tiles), block_dim=block_dim,
                            inputs=[bound, fine, 1, scratch, RES], outputs=[parts, bits, *outs], device=device)
            np.testing.assert_array_equal(bits.numpy(), want_bits.numpy())
            if regions:
                stats = wp.zeros((2, 2, 6), dtype=float, device=device)
                wp.launch_tiled(kp.reduce_region_stats, dim=(2, 2), block_dim=block_dim, device=device,
                                inputs=[2, tiles, parts], outputs=[stats.flatten()])
                rows = wp.zeros((2, 2, 6), dtype=float, device=device)
                wp.launch(kp.measure_regions, dim=(2, 2, ny), device=device, inputs=[RES, fine], outputs=[rows])
                got_s, want_s = stats.numpy(), rows.numpy()
                assert np.all(want_s[..., 2] > 0) and np.all(want_s[..., 5] > 0) and np.all(want_s[..., 3] > 0)
                np.testing.assert_array_equal(got_s[..., 5], want_s[..., 5])  # (counts: exact in float32)
                np.testing.assert_allclose(got_s, want_s, rtol=2e-6)
            else:
                assert np.all(parts.numpy() == 7.0)  # not read or written
            for lev, (phi_c, arms) in enumerate(want):
                np.testing.assert_array_equal(outs[2 * lev].numpy(), phi_c)
                np.testing.assert_array_equal(outs[2 * lev + 1].numpy(), arms)
            got = outs[2 * levels - 1].numpy()
            assert np.any((got >= 0) & (got < 1.5)) and np.any(got == -1.0) and np.any(got == 2.0)


def two_random_frames(psf, size):
    """Two frames of random occupancy (8 %) in both worlds of ``psf``: per frame, each world's h, then every coarse
    level's arms."""
    out = []
    rng = np.random.default_rng(8)
    for t in (0.0, 0.1):
        occ = (rng.random((2, size[1], size[0])) < 0.08).astype(np.float32)
        fields = psf.update_batch(occ, [(0, 0)] * 2, t)
        out.append([f.values.numpy().copy() for f in fields] + [lev.arms.numpy().copy() for lev in psf._levels[1:]])
    return out


def test_coarse_tiles_of_a_whole_solve(device, monkeypatch):
    """Whole solves with the first 0 to 3 coarse levels (and the sign bits) from the coarse tiles
    (``_COARSE_TILE_LEVELS``): the same arms on every level and the same h, bit for bit, two worlds, two frames, a
    grid of 4 coarse levels (the levels past the tiles walk the tiles' bits) and one of 2 (the tiles capped at
    the levels there are); on the CPU also with two ``cpu_threads`` shards, which leave them to the per-level
    launches (Warp's CPU tile kernels are not for concurrent threads)."""
    import layered_safety.poisson as P

    cpu = not wp.get_device(device).is_cuda
    # (the region statistics from the tiles, ``_REGIONS_IN_TILES``, differ from the row kernels' in the order of their
    # float32 sums, so h only to rounding: their own test below)
    monkeypatch.setattr(P, "_REGIONS_IN_TILES", False)
    for size in ((128, 96), (24, 40)):
        mc = ls.MapConfig(size_cells=size, resolution=RES)
        runs = []
        for tiles, threads in ((0, 1), (1, 1), (2, 1), (3, 1)) + (((3, 2),) if cpu else ()):
            monkeypatch.setattr(P, "_COARSE_TILE_LEVELS", {"cuda": tiles, "cpu": tiles})
            psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=3),
                                           device=device, nworld=2, cpu_threads=threads)
            assert psf._coarse_tiles == (min(tiles, len(psf._levels) - 1) if threads == 1 else 0)
            runs.append(two_random_frames(psf, size))
        assert len(psf._levels) == (5 if size == (128, 96) else 3)
        for run in runs[1:]:
            for fa, fb in zip(runs[0], run):
                for a, b in zip(fa, fb):
                    np.testing.assert_array_equal(a, b)


def test_region_statistics_from_the_coarse_tiles_give_the_same_solve(device, monkeypatch):
    """``_REGIONS_IN_TILES``: the region statistics from the coarse tiles' blocks (no ``measure_regions`` /
    ``measure_regions_cells`` launch; ``reduce_region_stats`` over the tiles) = the frame's own statistics to float32
    rounding, and h to the solver's tolerance, two worlds, two frames, a window of partial tiles (100 x 72)."""
    import layered_safety.poisson as P

    mc = ls.MapConfig(size_cells=(100, 72), resolution=RES)
    runs = []
    for regions in (False, True):
        monkeypatch.setattr(P, "_COARSE_TILE_LEVELS", {"cuda": 2, "cpu": 2})
        monkeypatch.setattr(P, "_REGIONS_IN_TILES", regions)
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=3),
                                       device=device, nworld=2)
        assert psf._coarse_tiles == 2 and psf._regions_in_tiles == regions
        with timed_launches(device, lambda kernel, kwargs: kernel.key) as (_, count):
            frames = two_random_frames(psf, (100, 72))
        assert any(k.startswith("measure_regions") for k in count) != regions
        assert count.get("reduce_region_stats", 0) == (2 if regions or psf.device.is_cuda else 0)
        runs.append((frames, psf._stats.numpy().copy()))
    (fa, sa), (fb, sb) = runs
    assert np.all(sa[..., 5] > 0)
    np.testing.assert_array_equal(sb[..., 5], sa[..., 5])
    np.testing.assert_allclose(sb, sa, rtol=2e-6)
    for wa, wb in zip(fa, fb):
        for a, b in zip(wa[:2], wb[:2]):  # each world's h
            np.testing.assert_allclose(b, a, rtol=0, atol=2e-5 * np.abs(a).max())


@pytest.mark.parametrize("size", [(24, 24), (40, 24), (64, 128)])
def test_sign_bits_give_the_sample_walks_solve(device, monkeypatch, size):
    """Whole solves with the coarse arms from the sign bits on every level they serve (``_ARMS_BITS_FROM`` 2 and 4;
    on the 3-level grids only the coarsest level is from 4 finest cells a side) and from every sample (never), and
    on CUDA with every arms launch by the twins under the register cap (``_ARMS_CAPPED_FROM`` 0): the same arms on
    every level and the same h, bit for bit, two worlds, two frames."""
    import layered_safety.poisson as P

    mc = ls.MapConfig(size_cells=size, resolution=RES)
    runs = []
    for bits_from, capped_from in ((1 << 30, 1 << 62), (4, 1 << 62), (2, 1 << 62), (4, 0)):
        monkeypatch.setattr(P, "_ARMS_BITS_FROM", {"cuda": bits_from, "cpu": bits_from})
        monkeypatch.setattr(P, "_ARMS_CAPPED_FROM", capped_from)
        monkeypatch.setattr(P, "_ARMS_SPLIT_BLOCK", 2)  # CUDA: the 2-cell level by a kernel that reads the bits
        psf = ls.PoissonSafetyFunction(mc, ls.Footprint.box(0.2, 0.1), ls.PoissonConfig(num_theta=3),
                                       device=device, nworld=2)
        runs.append(two_random_frames(psf, size))
    assert len(psf._levels) >= 3
    for run in runs[1:]:
        for fa, fb in zip(runs[0], run):
            for a, b in zip(fa, fb):
                np.testing.assert_array_equal(a, b)


def test_crowded_map_converges_in_few_v_cycles(device):
    """The coarse rows keep the fine domains (``coarse_arms``): the crowded map, which took 29 V-cycles when coarse
    cells crossed by the boundary were pinned, converges from cold in at most 8 (5 when written), to spsolve's h."""
    f = make(128, 2, ls.Footprint.go2(), device).solve(crowded_map(), (0.0, 0.0))
    assert f.converged and not f.diagnostics.fallback and f.diagnostics.cycles <= 8
    phi, h = f.clearance.numpy().copy(), f.values.numpy().copy()
    for k in range(2):
        A, b = reference_system(phi[k], *reference_flux_forcing(phi[k])[:2])
        ref = spla.spsolve(A.tocsc(), b).reshape(phi[k].shape)
        assert np.linalg.norm(h[k] - ref) / np.linalg.norm(ref) <= 1e-5


def structured_maps(n, seed=0):
    """Occupancy maps of an n x n window (cells): a corridor, a closed room with a door, a maze of staggered walls,
    1 % and 5 % of the cells occupied at random (sensor clutter), the left half occupied, and a free 20 x 20 pocket
    in an occupied window."""
    rng = np.random.default_rng(seed)
    maps = {}
    o = np.zeros((n, n), np.float32)
    o[n // 3:n // 3 + 3, 5:n - 5] = 1
    o[2 * n // 3:2 * n // 3 + 3, 5:n - 5] = 1
    maps["corridor"] = o
    o = np.zeros((n, n), np.float32)
    o[10:13, 10:n - 10] = o[n - 13:n - 10, 10:n - 10] = 1
    o[10:n - 10, 10:13] = o[10:n - 10, n - 13:n - 10] = 1
    o[n // 2 - 4:n // 2 + 4, n - 13:n - 10] = 0
    maps["room"] = o
    o = np.zeros((n, n), np.float32)
    for i in range(8, n - 8, 12):
        o[i:i + 2, i % 24:n - i % 24 - 6] = 1
    maps["maze"] = o
    maps["clutter 1 %"] = (rng.random((n, n)) < 0.01).astype(np.float32)
    maps["clutter 5 %"] = (rng.random((n, n)) < 0.05).astype(np.float32)
    o = np.zeros((n, n), np.float32)
    o[:, :n // 2] = 1
    maps["half"] = o
    o = np.ones((n, n), np.float32)
    o[n // 2 - 10:n // 2 + 10, n // 2 - 10:n // 2 + 10] = 0
    maps["pocket"] = o
    return maps


@pytest.mark.parametrize("n", [100, 120])
def test_structured_maps_converge_without_the_sor_fallback(device, n):
    """Corridors, rooms, a maze, clutter, half a window and a pocket, with the Go2 footprint and a point robot, at
    sides whose coarsening stops at 25 and 15 cells: every cold solve converges by V-cycles alone in at most 16
    (6-14 on the CPU and an H100 when written). With the former 4 coarsest sweeps (``poisson.coarsest_sweeps``) the
    100 x 100 maze took 28, the room 19 and the clutter and the pocket fell back to SOR; with V(1,1) on the levels
    below the finest (CUDA's default until 2026-12-22) the 120 x 120 room took 22 and the 5 % clutter 23-28."""
    mc = ls.MapConfig(size_cells=(n, n), resolution=0.05)
    for foot in (ls.Footprint.go2(), ls.Footprint.circle(0.0)):
        psf = ls.PoissonSafetyFunction(mc, foot, ls.PoissonConfig(num_theta=4), device=device)
        for name, occ in structured_maps(n).items():
            d = psf.solve(occ, (0.0, 0.0)).diagnostics
            psf.reset()
            assert d.converged and not d.fallback and d.cycles <= 16, (name, foot.radius, d)


@pytest.mark.parametrize("n", [100, 128])
def test_a_neumann_window_with_one_small_disc_converges_in_few_v_cycles(device, n):
    """A Neumann border around one small off-centre disc: a nearly singular system, which took the SOR fallback at
    100 x 100 (coarsest level 25 x 25) and 24 V-cycles at 128 x 128 (4 x 4) with the Dirichlet border's coarsest
    sweeps; with the Neumann rule (``poisson._COARSEST_SWEEPS_NEUMANN_PER_CELL``) at most 16 (9 and 12 on the CPU
    when written), to spsolve's h."""
    xs = (np.arange(n) + 0.5) * RES
    X, Y = np.meshgrid(xs, xs)
    phi = (np.hypot(X - 0.25 * n * RES, Y - n * RES / 3) - 0.2).astype(np.float32)
    psf = make(n, 2, ls.Footprint.circle(0.0), device, forcing="constant", border="neumann")
    f = psf.solve_clearance(phi, (0.0, 0.0))
    assert f.converged and not f.diagnostics.fallback and f.diagnostics.cycles <= 16, f.diagnostics
    fv = ls.PoissonConfig().forcing_value
    A, b = reference_system(phi.astype(np.float64), fv, -fv, dirichlet=False)
    ref = spla.spsolve(A.tocsc(), b).reshape(phi.shape)
    h = f.values.numpy()[0]
    assert np.linalg.norm(h - ref) / np.linalg.norm(ref) <= 1e-5


@pytest.mark.parametrize("n", [100, 120])
def test_held_coarsest_sweeps_give_the_same_bits(device, monkeypatch, n):
    """The block V-cycle's sweeps with each thread's rows held in registers (``_BLOCK_HELD_SWEEPS``,
    ``kernels.poisson.slice_smooth_held``: CUDA, where a colour's cells fit the block; Warp's CPU runs a block as one
    thread, so there it serves only levels of one cell a colour) = the sweeps that read the rows every pass: the
    same h bit for bit, cold and warm, on an open map (whose solve the coarsest level decides: 13 sweeps of 25 x 25
    at 100, 8 of 15 x 15 at 120, where the 30 x 30 block level's 2 + 2 sweeps are held too) and a crowded one."""
    import layered_safety.poisson as P

    if not wp.get_device(device).is_cuda:
        pytest.skip("the CPU has no block level (its V-cycles run the row loops), and Warp runs a block as one thread")
    occ = np.zeros((n, n), np.float32)
    occ[40:46, 30:36] = 1.0
    runs = []
    for held in (False, True):
        monkeypatch.setattr(P, "_BLOCK_HELD_SWEEPS", held)
        psf = make(n, 2, ls.Footprint.circle(0.0), device)
        last, block = psf._levels[-1], psf._levels[psf._block_level]
        assert psf._block_level is not None and psf._coarsest_sweeps > 1
        assert (last.nx + 1) // 2 * last.ny <= psf._slice_block_dim  # the held form's condition: it is taken
        if n == 120:  # ... and on the block level above the coarsest (30 x 30) with its default 2 + 2 sweeps
            assert block is not last and psf.config.coarse_pre_smooth >= 2 and psf.config.coarse_post_smooth >= 2
            assert (block.nx + 1) // 2 * block.ny <= psf._slice_block_dim
        run = []
        for i, m in enumerate((occ, crowded_map(n), np.roll(occ, 3, axis=1))):
            f = psf.solve(m, (0.0, 0.0), t=0.1 * i)  # read before the next solve, which supersedes it
            run.append((f.values.numpy().copy(), f.diagnostics.cycles))
        runs.append(run)
    for (h0, c0), (h1, c1) in zip(*runs):
        assert c0 == c1
        np.testing.assert_array_equal(h0, h1)


@pytest.mark.parametrize("n,boxes", [(100, False), (120, False), (100, True), (200, True)])
def test_open_maps_converge_in_few_v_cycles(device, n, boxes):
    """Open maps, whose smooth error only the coarsest level removes: with coarsening stopped at an odd side
    (100 -> 25, 120 -> 15, 200 -> 25 cells) a fixed 4 coarsest sweeps left the SOR fallback on the empty 100 x 100
    window, 17 V-cycles on the empty 120 x 120 one and 18 / 13 with three small boxes at 100 / 200
    (``poisson.coarsest_sweeps``); now at most 10 from cold (5-7 on the CPU and an H100 when written; 11 on CUDA
    with V(1,1) below the finest level, its default until 2026-12-22), to spsolve's h."""
    occ = np.zeros((n, n), np.float32)
    if boxes:
        for cy, cx, half in ((40, 30, 3), (60, 70, 4), (85, 50, 2)):
            occ[cy - half:cy + half, cx - half:cx + half] = 1.0
    f = make(n, 2, ls.Footprint.circle(0.0), device, forcing="constant").solve(occ, (0.0, 0.0))
    assert f.converged and not f.diagnostics.fallback and f.diagnostics.cycles <= 10, f.diagnostics
    phi, h = f.clearance.numpy().copy(), f.values.numpy().copy()
    fv = ls.PoissonConfig().forcing_value
    A, b = reference_system(phi[0], fv, -fv)
    ref = spla.spsolve(A.tocsc(), b).reshape(phi[0].shape)
    assert np.linalg.norm(h[0] - ref) / np.linalg.norm(ref) <= 1e-5
    np.testing.assert_array_equal(h[1], h[0])  # a round footprint: every slice the same


def test_a_zero_length_coarse_cut_pins_the_cell_not_a_border_arm(device):
    """A coarse cell whose lines all start on the boundary itself (mean of two opposite fine cells = 0, then the
    other side at once) gets a cut of length 0, which pins it (below s_min), distinct from the border code."""
    import warp as wp

    from layered_safety.kernels import poisson as kp

    phi0 = np.full((8, 8), 0.5, dtype=np.float32)
    phi0[0:4, 0:4] = [-1.0, -0.025, 0.025, 0.075]
    fine = wp.array(phi0[None, None], dtype=float, device=device)
    mid = wp.zeros((1, 1, 4, 4), dtype=float, device=device)
    coarse = wp.zeros((1, 1, 2, 2), dtype=float, device=device)
    wp.launch(kp.coarsen_clearance, dim=mid.shape, inputs=[fine], outputs=[mid], device=device)
    wp.launch(kp.coarsen_clearance, dim=coarse.shape, inputs=[mid], outputs=[coarse], device=device)
    arms = wp.zeros(coarse.shape, dtype=wp.vec4, device=device)
    wp.launch(kp.coarse_arms, dim=coarse.shape, inputs=[4, 1e30, fine, sign_bits_of(fine, device), 2, coarse],
              outputs=[arms], device=device)
    a = arms.numpy()[0, 0, 0, 0]
    assert coarse.numpy()[0, 0, 0, 0] < 0 and a[1] == 0.0 and a[0] == -1.0  # +x: a zero cut; -x: the border
    assert reference_coarse_arms(phi0, 4)[1][0, 0, 1] == 0.0


@pytest.mark.parametrize("shift", [(0, 0), (2, -1), (-3, 4), (200, 0)])
def test_cpp_frame_rows_match_the_warp_kernels(device, shift):
    """The CPU's C++ rows of the warm start and dh/dt (``shift_initial_guess_rows``, ``time_derivative_rows``) give
    the bits of the Warp kernels (``shift_initial_guess``, ``time_derivative``; CUDA's) for window shifts in both
    directions and off the grid, warm and cold worlds, a region without previous forcing (no rescaling), on two
    slice views as ``cpu_threads`` shards launch them."""
    import warp as wp

    from layered_safety.kernels import poisson as kp

    rng = np.random.default_rng(4)
    n, K, ny, nx = 2, 3, 9, 13
    arr = lambda a, dt=wp.float64: wp.array(a, dtype=dt, device=device)  # noqa: E731
    u_prev, u, dprev = (arr(rng.normal(size=(n, K, ny, nx))) for _ in range(3))
    phi = arr(rng.normal(size=(n, K, ny, nx)).astype(np.float32), float)
    forcing = arr(rng.uniform(0.5, 2.0, size=(n, K, 2)))
    fprev = rng.uniform(0.5, 2.0, size=(n, K, 2))
    fprev[1, 2, 1] = 0.0  # no previous forcing in a region: the value is kept as it is
    fprev = arr(fprev)
    frame = np.zeros((n, kp.FRAME_COLUMNS))
    frame[:, kp.FRAME_SHIFT_X], frame[:, kp.FRAME_SHIFT_Y] = shift
    frame[:, kp.FRAME_WARM] = frame[:, kp.FRAME_HAS_PREV] = (1.0, 0.0)  # world 1: cold
    frame[:, kp.FRAME_DT], frame[:, kp.FRAME_ALPHA] = 0.1, (1.0, 0.3)
    frame[1, kp.FRAME_WARM] = frame[1, kp.FRAME_HAS_PREV] = 1.0 if shift == (2, -1) else 0.0
    frame = arr(frame)
    out = {}
    for form in ("warp", "cpp"):
        guess, dhdt = (wp.full((n, K, ny, nx), 7.0, dtype=wp.float64, device=device) for _ in range(2))
        if form == "warp":
            wp.launch(kp.shift_initial_guess, dim=(n, K, ny, nx), device=device,
                      inputs=[nx, u_prev, phi, forcing, fprev, frame], outputs=[guess])
            wp.launch(kp.time_derivative, dim=(n, K, ny, nx), device=device,
                      inputs=[nx, u, u_prev, dprev, frame], outputs=[dhdt])
        else:
            for k0, k1 in ((0, 1), (1, K)):
                sl = lambda a: a[:, k0:k1]  # noqa: E731
                wp.launch(kp.shift_initial_guess_rows, dim=(n, k1 - k0, ny), device=device,
                          inputs=[sl(u_prev), sl(phi), sl(forcing), sl(fprev), frame], outputs=[sl(guess)])
                wp.launch(kp.time_derivative_rows, dim=(n, k1 - k0, ny), device=device,
                          inputs=[sl(u), sl(u_prev), sl(dprev), frame], outputs=[sl(dhdt)])
        out[form] = guess.numpy(), dhdt.numpy()
    for a, b in zip(out["warp"], out["cpp"]):
        np.testing.assert_array_equal(a, b)
    guess, dhdt = out["cpp"]
    assert np.all(guess[1] == 0.0) == (shift != (2, -1)) and np.any(guess[0] != 0.0) == (shift != (200, 0))
    assert np.any(dhdt[0] != 0.0) == (shift != (200, 0))


@pytest.mark.parametrize("K,stencil", [(1, 1), (5, 1), (5, 2)])
def test_cpp_derivative_rows_match_the_warp_kernel(device, K, stencil):
    """The CPU's C++ rows of the packed derivatives (``derivatives_rows``) give the bits of ``derivatives`` (CUDA's):
    one-sided at the window edges, the theta seam, one slice (no theta difference), wider stencils, launched for two
    shards' slices (``k0``) as ``cpu_threads`` does."""
    import warp as wp

    from layered_safety.kernels import field as kf

    rng = np.random.default_rng(8)
    n, ny, nx = 2, 7, 11
    u, dhdt = (wp.array(rng.normal(size=(n, K, ny, nx)), dtype=wp.float64, device=device) for _ in range(2))
    out = {}
    for form in ("warp", "cpp"):
        field = wp.full((n, K, ny, nx), kf.vec8(*([7.0] * 8)), dtype=kf.vec8, device=device)
        for k0, k1 in ((0, 1), (1, K)) if K > 1 else ((0, 1),):
            if form == "warp":
                wp.launch(kf.derivatives, dim=(n, k1 - k0, ny, nx), device=device,
                          inputs=[k0, nx, RES, 0.3, stencil, u, dhdt], outputs=[field])
            else:
                wp.launch(kf.derivatives_rows, dim=(n, k1 - k0, ny), device=device,
                          inputs=[k0, RES, 0.3, stencil, u, dhdt], outputs=[field])
        out[form] = field.numpy()
    np.testing.assert_array_equal(out["warp"], out["cpp"])
    f = out["cpp"]
    assert not np.any(f == 7.0) and np.all((f[..., 3] == 0.0) == (K == 1))


def test_cpp_mark_regular_rows_match_the_warp_kernel(device):
    """The CPU's C++ plain-cell mask (``mark_regular_rows``) = ``mark_regular``: from phi (edges, sign changes, phi = 0)
    and from stored arms (links, cuts, the border code), on two slice views as ``cpu_threads`` shards launch it."""
    import warp as wp

    from layered_safety.kernels import poisson as kp

    rng = np.random.default_rng(11)
    n, K, ny, nx = 2, 3, 9, 12
    phi_np = rng.normal(size=(n, K, ny, nx)).astype(np.float32)
    phi_np[phi_np > 1.2] = 0.0  # pinned cells
    phi_np[:, :, 3:7, 3:9] = np.abs(phi_np[:, :, 3:7, 3:9]) + 0.1  # a patch of plain cells
    phi_np[0, 1, 4:7, 9:12] = -0.3  # a pinned cell inside an obstacle: never plain
    phi_np[0, 1, 5, 10] = 0.0
    phi = wp.array(phi_np, dtype=float, device=device)
    arms_np = rng.choice([2.0, 0.7, -1.0, 1.6], size=(n, K, ny, nx, 4)).astype(np.float32)
    arms_np[:, :, 2:5, 2:6] = 2.0
    arms = wp.array(arms_np, dtype=wp.vec4, device=device)
    for use_arms in (0, 1):
        out = {}
        for form in ("warp", "cpp"):
            reg = wp.full((n, K, ny, nx), 7, dtype=wp.uint8, device=device)
            for k0, k1 in ((0, 1), (1, K)):
                sl = lambda a: a[:, k0:k1]  # noqa: E731
                if form == "warp":
                    wp.launch(kp.mark_regular, dim=(n, k1 - k0, ny, nx), device=device,
                              inputs=[nx, sl(phi), sl(arms), use_arms], outputs=[sl(reg)])
                else:
                    wp.launch(kp.mark_regular_rows, dim=(n, k1 - k0, ny), device=device,
                              inputs=[sl(phi), sl(arms), use_arms], outputs=[sl(reg)])
            out[form] = reg.numpy()
        np.testing.assert_array_equal(out["warp"], out["cpp"])
        assert set(np.unique(out["cpp"])) == {0, 1}


def test_assemble_rhs_on_the_plain_cell_mask_equals_the_full_rows(device):
    """``assemble_rhs`` builds a row only for cells off the plain-cell mask (a plain cell is never pinned): the same
    right-hand side as building every row (the mask all 0), pinned cells included."""
    import warp as wp

    from layered_safety.kernels import poisson as kp

    psf = _solved(device)
    top = psf._levels[0]
    n, K = psf.nworld, psf.config.num_theta
    out = []
    cells = (n, K, top.ny * top.nx)
    for mask, pack in ((top.regular, 0), (wp.zeros_like(top.regular), 0), (top.regular, 1)):
        rhs = wp.full(top.rhs.shape, 7.0, dtype=wp.float64, device=device)
        rows = (wp.full(cells, wp.vec4d(7.0, 7.0, 7.0, 7.0), dtype=wp.vec4d, device=device),
                wp.full(cells, 7.0, dtype=wp.float64, device=device))
        wp.launch(kp.assemble_rhs, dim=(n, K, top.ny, top.nx), device=device,
                  inputs=[top.nx, RES, wp.float64(0.3), top.phi, psf._forcing, psf._dirichlet, mask, pack],
                  outputs=[rhs, *rows])  # s_min 0.3: many pinned cells
        out.append(rhs.numpy())
    np.testing.assert_array_equal(out[0], out[1])
    np.testing.assert_array_equal(out[0], out[2])
    # with pack = 1 the rows off the mask are pack_block_level's (masked), the others untouched
    want = (wp.full(cells, wp.vec4d(7.0, 7.0, 7.0, 7.0), dtype=wp.vec4d, device=device),
            wp.full(cells, 7.0, dtype=wp.float64, device=device))
    wp.launch(kp.pack_block_level, dim=top.u.shape, device=device,
              inputs=[0, wp.float64(0.3), top.phi, psf._no_arms, 0, psf._dirichlet, 1, top.regular], outputs=list(want))
    for got, ref in zip(rows, want):
        np.testing.assert_array_equal(got.numpy(), ref.numpy())
    off = top.regular.numpy().reshape(cells) == 0
    assert np.all(rows[1].numpy()[off] != 7.0) and np.all(rows[1].numpy()[~off] == 7.0)
    assert np.any(rows[1].numpy()[off] == 0.0)  # pinned rows among them
    assert top.regular.numpy().any() and np.any(out[0] == 0.0) and np.all(out[0] != 7.0)
    # ... and the reference system's right-hand side, pinned rows (0) included
    phi, forcing, dirichlet = top.phi.numpy(), psf._forcing.numpy(), psf._dirichlet.numpy()
    for w in range(n):
        for k in (0, K // 2):
            _, b = reference_system(phi[w, k], forcing[w, k, 0], forcing[w, k, 1], bool(dirichlet[w, k]), s_min=0.3)
            np.testing.assert_array_equal(out[0][w, k].ravel() == 0.0, b == 0.0)
            np.testing.assert_allclose(out[0][w, k].ravel(), b, rtol=1e-6, atol=0)  # res: a float32 argument


def _check_once(device, rel_prev, rel, cycles_done, interval, checks, skip=0, sweeps=None, max_sweeps=20000,
           max_cycles=200, max_skip=8, fused=False):
    """One ``check_convergence`` of a one-world multigrid loop: the previous check's residual ``rel_prev`` after
    ``cycles_done - interval`` V-cycles, this one's ``rel`` after ``cycles_done`` (4 sweeps each). ``fused``: the
    CUDA form, ``reduce_check_convergence``, whose norms come as 300 per-block partials (||r||^2 in the last one,
    ||b||^2 = 1 spread over the first three; exact sums). Returns (state, rel, active, skip) after it."""
    import warp as wp

    from layered_safety.kernels import poisson as kp

    done = cycles_done - 1  # the check counts the V-cycle it follows
    sweeps = 4 * done if sweeps is None else sweeps
    state = wp.array([1, 1, sweeps, done, 0, 0, cycles_done - interval, checks], dtype=int, device=device)
    arrays = [wp.array([rel * rel], dtype=wp.float64, device=device), wp.array([1.0], dtype=wp.float64, device=device)]
    out = [state, wp.array([rel_prev], dtype=wp.float64, device=device), wp.array([1], dtype=int, device=device),
           wp.array([1], dtype=int, device=device),
           wp.array([skip], dtype=int, device=device)]
    inputs = [wp.float64(1e-6), 4, 20, max_sweeps, max_cycles, wp.float64(0.7), 2, max_skip, wp.float64(2.0)]
    if fused:
        parts = np.zeros((1, 300, 2))
        parts[0, -1, 0] = rel * rel
        parts[0, :3, 1] = (0.5, 0.25, 0.25)
        arrays = [wp.zeros(1, dtype=wp.float64, device=device) for _ in range(2)]
        bd = 256 if wp.get_device(device).is_cuda else 1  # Warp runs blocks of one thread on the CPU
        wp.launch_tiled(kp.reduce_check_convergence, dim=(1,), block_dim=bd, device=device,
                        inputs=[wp.array(parts, dtype=wp.float64, device=device), *inputs, *arrays], outputs=out)
    else:
        wp.launch(kp.check_convergence, dim=1, device=device, inputs=[*inputs, *arrays], outputs=out)
    if fused or not skip:  # read and zeroed, or (fused, skipped) never added
        assert arrays[0].numpy()[0] == 0.0 and arrays[1].numpy()[0] == 0.0
    # the multigrid loop's condition: it goes on while the solve does, as multigrid
    assert out[3].numpy()[0] == out[0].numpy()[0] * out[0].numpy()[1]
    return out[0].numpy(), out[1].numpy()[0], out[2].numpy()[0], out[4].numpy()[0]


@pytest.mark.parametrize("fused", [False, True])
def test_check_convergence_skips_what_the_rate_predicts_within_its_caps(device, fused):
    """The skip count of ``check_convergence``: n - 1 for the n V-cycles the last interval's rate says the tolerance
    still needs, at most twice that interval (once at the loop's first check, whose interval is from the initial
    residual), ``max_skip``, short of the sweep and cycle caps; none below the minimum rate or while the residual
    grows; a skipped cycle is only counted; a stall over a
    skipped interval counts each of its cycles as slow (the SOR fallback). The same with the norms' reduction in the
    check's launch (``fused``, CUDA's form)."""
    _check = functools.partial(_check_once, fused=fused)
    # rate 10 after one cycle, 2e-3 -> 1e-6 needs 4 more (log 2000 / log 10 = 3.3): 3, capped at 2 x 1
    state, rel, active, skip = _check(device, 2e-2, 2e-3, cycles_done=2, interval=1, checks=1)
    assert skip == 2 and rel == 2e-3 and active == 1 and state[0] == 1 and tuple(state[6:]) == (2, 2)
    assert _check(device, 1e-2, 2e-3, cycles_done=4, interval=3, checks=2)[3] == 0  # rate 5^(1/3) < 2
    # rate 3 over 3 cycles, 3^3.5 x the tolerance: 4 more, so 3 skipped (within 2 x 3)
    assert _check(device, 27 * 3 ** 3.5 * 1e-6, 3 ** 3.5 * 1e-6, cycles_done=4, interval=3, checks=2)[3] == 3
    assert _check(device, 27 * 3 ** 3.5 * 1e-6, 3 ** 3.5 * 1e-6, cycles_done=4, interval=3, checks=2,
                  max_skip=1)[3] == 1
    assert _check(device, 2e-1, 2e-4, cycles_done=4, interval=3, checks=2)[3] == 2  # rate 10: 3 more
    # the loop's first check: its interval from the initial residual (start_solve's), capped at that one interval
    assert _check(device, 2e-2, 2e-3, cycles_done=1, interval=1, checks=0)[3] == 1
    assert _check(device, 2e-2, 1.2e-2, cycles_done=2, interval=1, checks=1)[3] == 0  # rate 1.67 < 2
    assert _check(device, 2e-3, 3e-3, cycles_done=2, interval=1, checks=1)[3] == 0  # growing
    # caps: sweeps 4 x 4 = 16 of 20 after this check -> no skipped cycle may reach 20; cycle 3 of at most 4
    assert _check(device, 2e-1, 2e-4, cycles_done=4, interval=3, checks=2, max_sweeps=20)[3] == 0
    assert _check(device, 2e-1, 2e-4, cycles_done=4, interval=3, checks=2, max_sweeps=21)[3] == 1
    assert _check(device, 2e-1, 2e-4, cycles_done=4, interval=3, checks=2, max_cycles=6)[3] == 1
    # a skipped cycle: counted (cycles, sweeps), the residual and the schedule left as they are
    state, rel, active, skip = _check(device, 2e-2, 5e-7, cycles_done=3, interval=1, checks=2, skip=2)
    assert skip == 1 and rel == 2e-2 and active == 1 and state[3] == 3 and state[2] == 12 and state[6] == 2
    # a stall over three skipped cycles: three slow cycles, past the limit of 2 -> SOR
    state, rel, active, skip = _check(device, 1e-3, 0.9e-3, cycles_done=5, interval=3, checks=2)
    assert state[5] == 3 and state[1] == 0 and state[4] == 1 and skip == 0


def test_cpp_coarsen_rows_match_the_warp_kernel(device):
    """The CPU's C++ coarse phi (``coarsen_clearance_rows``) = ``coarsen_clearance``: means of four children in
    float32, 0 where a child is 0 (pinned), on two slice views as ``cpu_threads`` shards launch it."""
    import warp as wp

    from layered_safety.kernels import poisson as kp

    rng = np.random.default_rng(12)
    n, K, ny, nx = 2, 3, 10, 14
    fine_np = rng.normal(size=(n, K, ny, nx)).astype(np.float32)
    fine_np[rng.random(size=fine_np.shape) < 0.1] = 0.0
    fine = wp.array(fine_np, dtype=float, device=device)
    out = {}
    for form in ("warp", "cpp"):
        coarse = wp.full((n, K, ny // 2, nx // 2), 7.0, dtype=float, device=device)
        for k0, k1 in ((0, 1), (1, K)):
            sl = lambda a: a[:, k0:k1]  # noqa: E731
            if form == "warp":
                wp.launch(kp.coarsen_clearance, dim=(n, k1 - k0, ny // 2, nx // 2), device=device,
                          inputs=[sl(fine)], outputs=[sl(coarse)])
            else:
                wp.launch(kp.coarsen_clearance_rows, dim=(n, k1 - k0, ny // 2), device=device, inputs=[sl(fine)],
                          outputs=[sl(coarse)])
        out[form] = coarse.numpy()
    np.testing.assert_array_equal(out["warp"].view(np.uint32), out["cpp"].view(np.uint32))
    assert np.any(out["cpp"] == 0.0) and np.all(out["cpp"] != 7.0)
