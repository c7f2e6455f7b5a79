"""SafetyField queries: trilinear values, gradients against finite differences of the interpolated field,
continuity across the theta seam, time extrapolation, the conservative answer outside the window, NaN."""

import math

import numpy as np
import pytest

import layered_safety as ls
from layered_safety.errors import InputShapeError

from conftest import TEST_DEVICE

RES = 1.0 / 30.0
N = 40


def random_map(rng, n, blobs=5):
    occ = np.zeros((n, n), dtype=bool)
    for _ in range(blobs):
        cx, cy = rng.integers(0, n, size=2)
        wx, wy = rng.integers(1, 5, size=2)
        occ[max(cy - wy, 0):cy + wy, max(cx - wx, 0):cx + wx] = True
    return occ


@pytest.fixture(scope="module", params=[0, 1])
def field(request):
    occ = random_map(np.random.default_rng(request.param), N)
    psf = ls.PoissonSafetyFunction(ls.MapConfig(size_cells=(N, N), resolution=RES), ls.Footprint.box(0.3, 0.12),
                                   ls.PoissonConfig(num_theta=8, theta_period=2 * math.pi), device=TEST_DEVICE)
    f = psf.solve(occ, (-0.4, 0.2), t=0.0)
    occ2 = np.roll(occ, 1, axis=1)
    f = psf.solve(occ2, (-0.4, 0.2), t=0.1)  # a second frame, so dh/dt is non-zero
    f._keep = psf  # the field views the solver's buffers
    return f


def interior_states(f, rng, m):
    xs, ys = f.cell_centers()
    x = rng.uniform(xs[2], xs[-3], m)
    y = rng.uniform(ys[2], ys[-3], m)
    th = rng.uniform(-2 * math.pi, 4 * math.pi, m)
    return np.stack([x, y, th], axis=1)


def test_value_at_cell_centres_is_the_grid_value(field):
    h = field.values.numpy()
    xs, ys = field.cell_centers()
    rng = np.random.default_rng(2)
    k, iy, ix = rng.integers(0, 8, 20), rng.integers(0, N, 20), rng.integers(0, N, 20)
    states = np.stack([xs[ix], ys[iy], field.thetas[k]], axis=1)
    np.testing.assert_allclose(field.value(states), h[k, iy, ix], rtol=1e-5, atol=1e-6)


def test_trilinear_interpolation_against_numpy(field):
    h = field.values.numpy()
    rng = np.random.default_rng(3)
    states = interior_states(field, rng, 50)
    dth = field.period / 8
    ref = []
    for x, y, th in states:
        gx = (x - field.origin[0]) / RES - 0.5
        gy = (y - field.origin[1]) / RES - 0.5
        gt = th / dth
        ix, iy, it = int(np.floor(gx)), int(np.floor(gy)), int(np.floor(gt))
        ax, ay, at = gx - ix, gy - iy, gt - it
        v = 0.0
        for dk, wk in ((0, 1 - at), (1, at)):
            for dy, wy in ((0, 1 - ay), (1, ay)):
                for dx, wx in ((0, 1 - ax), (1, ax)):
                    v += wk * wy * wx * h[(it + dk) % 8, iy + dy, ix + dx]
        ref.append(v)
    np.testing.assert_allclose(field.value(states), ref, rtol=1e-5, atol=1e-6)


def test_gradient_equals_central_differences_of_the_interpolated_field(field):
    """A shift of exactly one cell (one slice) keeps the interpolation weights, so the interpolated
    central-difference field equals the central difference of the interpolated field."""
    rng = np.random.default_rng(4)
    states = interior_states(field, rng, 40)
    g = field.gradient(states)
    dth = field.period / 8
    for axis, step in ((0, RES), (1, RES), (2, dth)):
        e = np.zeros(3)
        e[axis] = step
        fd = (field.value(states + e) - field.value(states - e)) / (2 * step)
        np.testing.assert_allclose(g[:, axis], fd, rtol=1e-4, atol=2e-4)
    # and close to a small-step derivative (the field is smooth on the scale of a cell)
    fd = (field.value(states + [1e-4, 0, 0]) - field.value(states - [1e-4, 0, 0])) / 2e-4
    assert np.median(np.abs(g[:, 0] - fd)) < 0.2 * np.median(np.abs(g[:, 0])) + 1e-3


def test_continuity_across_the_theta_seam(field):
    rng = np.random.default_rng(5)
    states = interior_states(field, rng, 30)
    for eps in (1e-6, 1e-3):
        below = states.copy()
        below[:, 2] = field.period - eps
        above = states.copy()
        above[:, 2] = eps
        np.testing.assert_allclose(field.value(below), field.value(above), atol=4 * eps * 50 + 1e-5)
    shifted = states.copy()
    shifted[:, 2] += field.period
    np.testing.assert_allclose(field.value(shifted), field.value(states), atol=1e-6)
    np.testing.assert_allclose(field.gradient(shifted), field.gradient(states), atol=1e-5)


def test_time_extrapolation(field):
    rng = np.random.default_rng(6)
    states = interior_states(field, rng, 25)
    now = field.evaluate(states)
    assert np.any(now.dhdt != 0)
    t = field.t + rng.uniform(0, 0.5, 25)
    later = field.evaluate(states, t)
    np.testing.assert_allclose(later.h, now.h + now.dhdt * (t - field.t), rtol=1e-9, atol=1e-9)
    # The gradient of the extrapolated field: finite differences of value(states, t) one cell apart.
    e = np.array([RES, 0, 0])
    fd = (field.value(states + e, t) - field.value(states - e, t)) / (2 * RES)
    np.testing.assert_allclose(later.grad[:, 0], fd, rtol=1e-4, atol=2e-4)
    np.testing.assert_allclose(field.dhdt(states), now.dhdt)
    np.testing.assert_allclose(field.value(states, float(field.t) + 0.2), now.h + 0.2 * now.dhdt, atol=1e-9)


def test_outside_the_window_is_conservative(field):
    x0, y0 = field.origin
    w = N * RES
    ys = np.linspace(y0 + 0.1, y0 + w - 0.1, 7)
    for d in (0.01, 0.1, 0.5):
        states = np.stack([np.full(7, x0 + w + d), ys, np.zeros(7)], axis=1)
        s = field.evaluate(states)
        assert np.all(s.status == 1)
        assert np.all(s.h <= -field.dh0 * d + 1e-9)
        assert np.all(s.grad[:, 0] < 0)  # pointing back into the window (towards -x)
    # decreasing with the distance outside
    far = field.value([[x0 - 1.0, y0 + 0.5, 0.3]])[0]
    near = field.value([[x0 - 0.5, y0 + 0.5, 0.3]])[0]
    assert far < near < 0
    g = field.gradient([[x0 - 1.0, y0 - 1.0, 0.3]])[0]
    np.testing.assert_allclose(g[:2], [field.dh0 / math.sqrt(2)] * 2, rtol=1e-9)
    # The Dirichlet border reads h = 0 on the window edge: continuous into the outside answer.
    edge = field.value([[x0 + w - 1e-9, y0 + 0.5, 0.0], [x0 + w + 1e-9, y0 + 0.5, 0.0]])
    assert abs(edge[0]) < 1e-6 and abs(edge[1]) < 1e-6


def test_nan_states_propagate_as_nan(field):
    s = field.evaluate(np.array([[np.nan, 0.0, 0.0], [0.0, 0.3, 0.1], [0.0, 0.0, np.inf]]))
    assert np.isnan(s.h[0]) and np.isnan(s.h[2]) and np.all(np.isnan(s.grad[[0, 2]]))
    assert np.isnan(s.dhdt[0]) and not np.isnan(s.h[1])
    assert s.status.tolist()[0] == 2 and s.status.tolist()[2] == 2 and s.valid.tolist() == [False, True, False]
    s = field.evaluate(np.zeros((2, 3)), t=np.array([0.1, np.nan]))
    assert not np.isnan(s.h[0]) and np.isnan(s.h[1])


def test_query_shapes_and_dtypes(field):
    s32 = field.evaluate(np.array([[0.1, 0.5, 0.2]], dtype=np.float32))
    s64 = field.evaluate(np.array([0.1, 0.5, 0.2]))
    assert s32.h.dtype == np.float64 and s64.h.shape == (1,) and s64.grad.shape == (1, 3)
    assert field.value(np.zeros((0, 3))).shape == (0,)
    with pytest.raises(InputShapeError):
        field.value(np.zeros((4, 2)))
    with pytest.raises(InputShapeError):
        field.value(np.zeros((4, 3)), t=np.zeros(3))
    with pytest.raises(InputShapeError):
        field.value(np.array([["a", "b", "c"]]))
    assert field.slice_index(field.thetas[3] + 0.01) == 3
    assert field.slice_index(-1e-3) == 0
