"""Viewer data preparation (colour maps, marching squares, frames, replay files, frame sources) against plain
references, and the viser app driven in-process without a browser (the browser test is test_viewer_browser.py)."""

import math
import socket
import sys

import numpy as np
import pytest

from layered_safety.errors import ConfigError, InputShapeError, TimestampError
from layered_safety.synthetic import ScanPattern
from layered_safety.viewer import (Frame, Obstacle, Replay, ReplaySource, ReplayWriter, SyntheticSource,
                                   heatmap_rgba, height_rgb, safety_rgb, zero_contour_segments)
from layered_safety.viewer.colors import CONFIDENCE_STOPS, HEIGHT_STOPS, NAN_RGB, SAFETY_STOPS, apply_stops
from layered_safety.viewer.sources import kinematic_obstacles, world_points

from conftest import TEST_DEVICE

SEEDS = [0, 1, 2]
SMALL_PATTERN = ScanPattern(num_azimuth=180, num_elevation=16)


# Colour maps ---------------------------------------------------------------------------------------------------
def _stops_reference(u, stops):
    """Per-element piecewise-linear interpolation, written plainly."""
    out = np.zeros((len(u), 3))
    for i, x in enumerate(u):
        x = min(max(x, 0.0), 1.0)
        for (p0, c0), (p1, c1) in zip(stops[:-1], stops[1:]):
            if p0 <= x <= p1:
                w = (x - p0) / (p1 - p0)
                out[i] = [(1 - w) * a + w * b for a, b in zip(c0, c1)]
                break
    return out


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("stops", [SAFETY_STOPS, CONFIDENCE_STOPS, HEIGHT_STOPS])
def test_apply_stops_matches_reference(seed, stops):
    u = np.random.default_rng(seed).uniform(-0.2, 1.2, 200)
    got = apply_stops(u, stops)
    assert got.dtype == np.uint8 and got.shape == (200, 3)
    np.testing.assert_allclose(got, _stops_reference(u, stops), atol=0.5 + 1e-9)


def test_colour_ends_nan_and_bad_stops():
    np.testing.assert_array_equal(apply_stops(np.array([0.0, 1.0]), SAFETY_STOPS), [SAFETY_STOPS[0][1], SAFETY_STOPS[-1][1]])
    np.testing.assert_array_equal(apply_stops(np.array([np.nan]), SAFETY_STOPS)[0], NAN_RGB)
    with pytest.raises(InputShapeError):
        apply_stops(np.zeros(3), ((0.0, (0, 0, 0)), (0.5, (1, 1, 1))))


@pytest.mark.parametrize("seed", SEEDS)
def test_safety_colours_diverge_about_zero(seed):
    h = np.random.default_rng(seed).uniform(-2.0, 2.0, 500)
    rgb = safety_rgb(h, 2.0).astype(int)
    np.testing.assert_array_equal(safety_rgb(np.zeros(1), 1.0)[0], SAFETY_STOPS[2][1])  # h = 0 is the white stop
    pos, neg = h > 0.1, h < -0.1
    assert np.all(rgb[pos, 2] > rgb[pos, 0])  # safe: bluer than red
    assert np.all(rgb[neg, 0] > rgb[neg, 2])  # unsafe: redder than blue
    with pytest.raises(InputShapeError):
        safety_rgb(h, 0.0)


@pytest.mark.parametrize("seed", SEEDS)
def test_heatmap_images(seed):
    rng = np.random.default_rng(seed)
    gamma = rng.uniform(0, 1, (7, 9))
    conf = heatmap_rgba(gamma, "confidence")
    assert conf.shape == (7, 9, 4)
    np.testing.assert_array_equal(conf[..., 3], np.rint(255 * gamma).astype(np.uint8))  # alpha = Gamma
    occ = (rng.uniform(0, 1, (7, 9)) > 0.5).astype(np.float32)
    img = heatmap_rgba(occ, "occupancy")
    np.testing.assert_array_equal(img[..., 3] == 255, occ == 1)
    np.testing.assert_array_equal(img[..., 3] == 0, occ == 0)
    h = rng.normal(size=(7, 9))
    him = heatmap_rgba(h, "h")
    assert np.all(him[..., 3] == 255)
    np.testing.assert_array_equal(him[..., :3], safety_rgb(h, np.abs(h).max()))
    for bad in (np.zeros(5), np.zeros((0, 3))):
        with pytest.raises(InputShapeError):
            heatmap_rgba(bad, "h")
    with pytest.raises(InputShapeError):
        heatmap_rgba(h, "nope")


def test_height_colours_follow_height():
    z = np.linspace(0.0, 1.0, 11)
    np.testing.assert_allclose(height_rgb(z, 0.0, 1.0), _stops_reference(z, HEIGHT_STOPS), atol=0.5 + 1e-9)
    with pytest.raises(InputShapeError):
        height_rgb(z, 1.0, 1.0)


# Marching squares ---------------------------------------------------------------------------------------------
def _grid(nx, ny, res, origin):
    xs = origin[0] + (np.arange(nx) + 0.5) * res
    ys = origin[1] + (np.arange(ny) + 0.5) * res
    return np.meshgrid(xs, ys)  # (ny, nx) each, [iy, ix]


def _crossings_reference(v, origin, res, level=0.0):
    """Every grid edge whose end samples lie on different sides of ``level``, with its interpolated crossing,
    by plain loops; returns {rounded point: number of squares that share the edge}."""
    ny, nx = v.shape
    out = {}

    def add(p, squares):
        out[(round(p[0], 9), round(p[1], 9))] = squares

    def centre(iy, ix):
        return origin[0] + (ix + 0.5) * res, origin[1] + (iy + 0.5) * res

    for iy in range(ny):
        for ix in range(nx):
            for dy, dx in ((0, 1), (1, 0)):
                jy, jx = iy + dy, ix + dx
                if jy >= ny or jx >= nx:
                    continue
                a, b = v[iy, ix], v[jy, jx]
                if (a >= level) == (b >= level):
                    continue
                w = (level - a) / (b - a)
                pa, pb = centre(iy, ix), centre(jy, jx)
                # A horizontal edge is shared by the squares below and above it, a vertical one by left and right.
                squares = (iy > 0) + (iy < ny - 1) if dx else (ix > 0) + (ix < nx - 1)
                add((pa[0] + w * (pb[0] - pa[0]), pa[1] + w * (pb[1] - pa[1])), squares)
    return out


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("kind", ["smooth", "noise"])
def test_contour_endpoints_are_exactly_the_edge_crossings(seed, kind):
    rng = np.random.default_rng(seed)
    ny, nx, res, origin = 23, 31, 0.05, tuple(rng.uniform(-2, 2, 2))
    if kind == "smooth":
        X, Y = _grid(nx, ny, res, origin)
        v = sum(rng.uniform(0.5, 1) * np.exp(-((X - rng.uniform(X.min(), X.max())) ** 2 +
                                               (Y - rng.uniform(Y.min(), Y.max())) ** 2) / 0.05) for _ in range(6)) - 0.3
    else:
        v = rng.normal(size=(ny, nx))  # many saddles
    seg = zero_contour_segments(v, origin, res)
    ref = _crossings_reference(v, origin, res)
    assert len(ref) > 0
    ends = {}
    for p in seg.reshape(-1, 2):
        key = (round(p[0], 9), round(p[1], 9))
        ends[key] = ends.get(key, 0) + 1
    # Every crossing is the end of one segment per square that shares its edge, and there is no other end point.
    assert ends == ref
    assert np.all(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1) <= res * math.sqrt(2) + 1e-12)


def test_contour_of_a_linear_field_is_the_line():
    ny, nx, res, origin = 10, 12, 0.1, (-0.6, -0.5)
    X, Y = _grid(nx, ny, res, origin)
    seg = zero_contour_segments(X - 0.123, origin, res)
    np.testing.assert_allclose(seg[..., 0], 0.123, atol=1e-12)
    total = np.abs(seg[:, 1, 1] - seg[:, 0, 1]).sum()
    np.testing.assert_allclose(total, (ny - 1) * res, rtol=1e-12)  # spans the sample rows from first to last


@pytest.mark.parametrize("seed", SEEDS)
def test_contour_of_a_circle(seed):
    rng = np.random.default_rng(seed)
    res, n = 0.04, 80
    origin = (0.0, 0.0)
    c, r = rng.uniform(1.2, 2.0, 2), rng.uniform(0.4, 1.0)
    X, Y = _grid(n, n, res, origin)
    seg = zero_contour_segments(np.hypot(X - c[0], Y - c[1]) - r, origin, res)
    d = np.hypot(seg[..., 0] - c[0], seg[..., 1] - c[1]) - r
    assert np.abs(d).max() < 0.25 * res**2 / r + 1e-9  # interpolation error of the distance function
    np.testing.assert_allclose(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1).sum(), 2 * np.pi * r, rtol=0.01)


def test_contour_saddles_follow_the_centre():
    # c0 = [0, 0] and c2 = [1, 1] high, c1 and c3 low.
    inside = zero_contour_segments(np.array([[1.0, -1.0], [-1.0, 1.0]]), (0, 0), 1.0)  # mean 0: centre inside
    outside = zero_contour_segments(np.array([[1.0, -1.0], [-1.0, 0.9]]), (0, 0), 1.0)  # mean < 0: centre outside
    assert len(inside) == len(outside) == 2

    def as_set(seg):
        return {frozenset(map(tuple, np.round(s, 9))) for s in seg}

    # Cell-centre samples at 0.5 and 1.5; edge midpoints at 1.0 (inside: mean 0 gives midpoints everywhere).
    assert as_set(inside) == {frozenset({(1.0, 0.5), (1.5, 1.0)}), frozenset({(1.0, 1.5), (0.5, 1.0)})}
    # Centre outside: the contour cuts off the high corners c0 (left/bottom) and c2 (right/top).
    ends = as_set(outside)
    assert len(ends) == 2
    for s in ends:
        xs = sorted(p[0] for p in s)
        assert (xs[0] == 0.5 and xs[1] == 1.0) or (xs[0] > 1.0 and xs[1] == 1.5)


def test_contour_skips_non_finite_and_checks_input():
    v = np.array([[1.0, -1.0, -1.0], [1.0, np.nan, -1.0]])
    assert len(zero_contour_segments(v)) == 0  # both squares touch the NaN
    assert zero_contour_segments(np.ones((3, 3))).shape == (0, 2, 2)
    for bad in (np.zeros(4), np.zeros((1, 5))):
        with pytest.raises(InputShapeError):
            zero_contour_segments(bad)
    with pytest.raises(InputShapeError):
        zero_contour_segments(np.zeros((3, 3)), resolution=0.0)


# Frames and replay files -------------------------------------------------------------------------------------
def analytic_frame(t, rng, k=6, shape=(24, 30), res=0.1, theta_period=2 * math.pi):
    """A frame with every part filled: h is the distance to a disk whose centre moves with theta."""
    ny, nx = shape
    origin = (-1.5, -1.2)
    X, Y = _grid(nx, ny, res, origin)
    thetas = np.arange(k) * theta_period / k
    h = np.stack([np.hypot(X - 0.5 - 0.2 * math.cos(th), Y - 0.3) - 0.4 for th in thetas]).astype(np.float32)
    return Frame(t=t, pose=(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-3, 3)),
                 obstacles=(Obstacle("sphere", (0.5, 0.3, 0.105), 0.105), Obstacle("cylinder", (-1, 1, 0), 0.2, 1.5)),
                 points=rng.normal(size=(int(rng.integers(10, 50)), 3)).astype(np.float32), grid_origin=origin,
                 resolution=res, occupancy=(h[0] < 0).astype(np.float32), confidence=rng.uniform(0, 1, shape),
                 h=h, thetas=thetas, theta_period=theta_period, plan=rng.normal(size=(11, 3)),
                 nominal=rng.normal(size=3), predictive=rng.normal(size=3), safe=rng.normal(size=3),
                 h_value=float(rng.normal()), dhdt=float(rng.normal()), margin=float(rng.normal()), certified=True,
                 timings={"mapping": 1e-3, "poisson": 2e-3}, status=f"frame at {t}")


def test_frame_is_a_snapshot():
    rng = np.random.default_rng(0)
    grid, pts, pose = rng.uniform(size=(5, 6)).astype(np.float32), rng.normal(size=(4, 3)).astype(np.float32), np.zeros(3)
    f = Frame(t=0.0, pose=pose, occupancy=grid, confidence=grid, points=pts)
    before = (f.occupancy.copy(), f.points.copy())
    grid[:] = 7.0
    pts[:] = 7.0
    pose[:] = 7.0
    np.testing.assert_array_equal(f.occupancy, before[0])
    np.testing.assert_array_equal(f.points, before[1])
    np.testing.assert_array_equal(f.pose, 0.0)


def test_frame_checks_its_input():
    rng = np.random.default_rng(0)
    ok = analytic_frame(0.0, rng)
    base = {k: getattr(ok, k) for k in ok.__dataclass_fields__}
    bad = [dict(pose=(0, 0)), dict(pose=(0, np.nan, 0)), dict(t=math.inf), dict(points=np.zeros((3, 2))),
           dict(h=ok.h[0]), dict(thetas=None), dict(thetas=ok.thetas[:2]), dict(occupancy=np.zeros((3, 3))),
           dict(safe=np.zeros(2)), dict(footprint=np.zeros((2, 2))), dict(resolution=0.0), dict(theta_period=0.0)]
    for change in bad:
        with pytest.raises(InputShapeError):
            Frame(**{**base, **change})
    with pytest.raises(InputShapeError):
        Obstacle("cube", (0, 0, 0), 1.0)
    with pytest.raises(InputShapeError):
        Obstacle("cylinder", (0, 0, 0), 1.0)  # no height


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("period", [2 * math.pi, math.pi])
def test_slice_index_is_nearest_on_the_circle(seed, period):
    rng = np.random.default_rng(seed)
    for _ in range(20):
        f = analytic_frame(0.0, rng, k=int(rng.integers(1, 19)), theta_period=period)
        yaw = f.pose[2]
        dist = [min(abs(th - yaw + n * period) for n in range(-4, 5)) for th in f.thetas]
        assert f.slice_index() == int(np.argmin(dist))
        theta = rng.uniform(-10, 10)
        dist = [min(abs(th - theta + n * period) for n in range(-8, 9)) for th in f.thetas]
        assert f.slice_index(theta) == int(np.argmin(dist))


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("h_slices", ["all", "heading"])
def test_replay_round_trip(tmp_path, seed, h_slices):
    rng = np.random.default_rng(seed)
    frames = [analytic_frame(0.1 * i, rng) for i in range(5)]
    frames[2] = Frame(t=0.2, pose=(0, 0, 0))  # a frame with every optional part missing
    path = tmp_path / "sub" / "trial.npz"
    with ReplayWriter(path, meta={"scenario": "one-ball-slow", "mode": "realtime", "seed": seed},
                      h_slices=h_slices) as log:
        for f in frames:
            log.add(f)
    rep = Replay(path)
    assert len(rep) == 5 and rep.meta["mode"] == "realtime"
    for f, g in zip(frames, (rep.frame(i) for i in range(5))):
        assert g.t == f.t and g.status == f.status and g.obstacles == f.obstacles and g.certified == f.certified
        np.testing.assert_array_equal(g.pose, f.pose)
        for name in ("points", "plan", "nominal", "predictive", "safe", "occupancy"):
            a, b = getattr(f, name), getattr(g, name)
            if name == "points" and a is None:
                assert len(b) == 0
                continue
            assert (a is None) == (b is None), name
            if a is not None:
                np.testing.assert_array_equal(b, a)
        for name in ("h_value", "dhdt", "margin"):
            assert getattr(g, name) == getattr(f, name)
        assert g.timings == f.timings
        if f.confidence is None:
            assert g.confidence is None
        else:
            np.testing.assert_allclose(g.confidence, f.confidence, atol=1e-3)  # float16
        if f.h is None:
            assert g.h is None
        elif h_slices == "all":
            np.testing.assert_allclose(g.h, f.h, atol=2e-3, rtol=1e-3)
            np.testing.assert_array_equal(g.thetas, f.thetas)
        else:
            k = f.slice_index()
            np.testing.assert_allclose(g.h[0], f.h[k], atol=2e-3, rtol=1e-3)
            assert g.thetas.tolist() == [f.thetas[k]]
    src = ReplaySource(path)
    assert src.scenario == "one-ball-slow" and src.mode == "realtime"
    assert src.reset().t == 0.0 and src.step().t == 0.1
    assert src.seek(99).t == frames[-1].t and src.step() is None
    assert rep.index_at(0.25) == 2 and rep.index_at(-1.0) == 0 and rep.index_at(9.0) == 4


def test_replay_errors(tmp_path):
    rng = np.random.default_rng(0)
    log = ReplayWriter(tmp_path / "a.npz")
    log.add(analytic_frame(1.0, rng))
    with pytest.raises(TimestampError):
        log.add(analytic_frame(0.5, rng))
    with pytest.raises(InputShapeError):
        log.add(analytic_frame(2.0, rng, shape=(10, 10)))
    with pytest.raises(InputShapeError):
        log.add("not a frame")
    assert log.close() == tmp_path / "a.npz"
    with pytest.raises(ConfigError):
        log.add(analytic_frame(3.0, rng))
    assert ReplayWriter(tmp_path / "empty.npz").close() is None
    with pytest.raises(ConfigError):
        ReplayWriter(tmp_path / "b.npz", h_slices="some")
    with pytest.raises(ConfigError):
        ReplayWriter(tmp_path / "b.npz", meta={"x": object()})
    with pytest.raises(FileNotFoundError):
        Replay(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not an archive")
    with pytest.raises(ConfigError):
        Replay(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", header=np.array('{"format": "something else"}'))
    with pytest.raises(ConfigError):
        Replay(tmp_path / "other.npz")
    with pytest.raises(IndexError):
        Replay(tmp_path / "a.npz").frame(1)


# Frame sources -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", SEEDS)
def test_world_points(seed):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(20, 3))
    x, y, z, yaw = rng.normal(size=4)
    got = world_points(p, (x, y, z, yaw))
    for q, g in zip(p, got):
        ref = (x + math.cos(yaw) * q[0] - math.sin(yaw) * q[1], y + math.sin(yaw) * q[0] + math.cos(yaw) * q[1], z + q[2])
        np.testing.assert_allclose(g, ref, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1])
def test_synthetic_source_runs_the_pipeline(device, seed):
    from layered_safety.sim.scenario import load_scenario

    src = SyntheticSource("walk", "realtime", seed=seed, device=device, pattern=SMALL_PATTERN, fields=False, loop=False)
    scen = load_scenario("walk")
    truth = scen.randomize(seed, 0)
    frames = [src.reset()] + [src.step() for _ in range(24)]  # the pedestrian enters the map window at ~2 s
    for i, f in enumerate(frames):
        assert f.t == pytest.approx(0.1 * i)
        # The robot integrates the nominal command (no filter ran) and says so.
        np.testing.assert_allclose(f.pose, [0.6 * f.t, 0.0, 0.0], atol=1e-12)
        assert f.certified is None and "uncertified" in f.status and f.h is None
        np.testing.assert_array_equal(f.safe, scen.nominal_command)
        # Obstacles on their straight lines.
        (ob,) = f.obstacles
        np.testing.assert_allclose(ob.center[:2], truth[0].center_at(f.t), atol=1e-12)
        # Every LiDAR point is on the ground or on the pedestrian's surface (range noise 1 cm).
        p = f.points.astype(np.float64)
        on_ground = np.abs(p[:, 2]) < 0.05
        r = np.hypot(p[:, 0] - ob.center[0], p[:, 1] - ob.center[1])
        on_walker = (np.abs(r - ob.radius) < 0.06) & (p[:, 2] <= ob.height + 0.05)
        assert np.all(on_ground | on_walker)
        assert on_walker.sum() > 0 if np.hypot(*(np.array(ob.center[:2]) - f.pose[:2])) < 4.0 else True
        assert f.occupancy.shape == f.confidence.shape == (120, 120)
    # Some frames after it entered the window, the mapper marks the pedestrian's cells occupied.
    f = frames[-1]
    (ob,) = f.obstacles
    ny, nx = f.occupancy.shape
    X, Y = _grid(nx, ny, f.resolution, f.grid_origin)
    near = np.hypot(X - ob.center[0], Y - ob.center[1]) <= ob.radius + 0.1
    assert f.occupancy[near].sum() > 0 and f.occupancy[~near].sum() <= 0.02 * f.occupancy.size
    # Ending, restarting and selecting.
    while src.step() is not None:
        pass
    assert src.reset(scenario="one-ball-slow", mode="none").t == 0.0 and src.mode == "none"
    with pytest.raises(ConfigError):
        src.reset(mode="bogus")
    with pytest.raises(ConfigError):
        SyntheticSource("no-such-scenario", device=device)


@pytest.mark.parametrize("mode", ["multistage", "none"])
def test_synthetic_source_with_the_layered_filter(device, mode):
    from layered_safety.field import SafetyField

    src = SyntheticSource("one-ball-fast", mode, seed=1, device=device, pattern=SMALL_PATTERN, loop=False)
    frames = [src.reset(), src.step(), src.step()]
    fld = src._filter.field
    assert isinstance(fld, SafetyField)
    f = frames[-1]
    # The frame carries the filter's own field and map, on one grid.
    np.testing.assert_allclose(f.h, fld.values.numpy(), rtol=1e-6, atol=1e-7)  # float32 copy of float64
    assert f.h.shape == (18, 120, 120) and f.theta_period == pytest.approx(math.pi)  # the Go2 box: half-turn symmetric
    assert f.grid_origin == pytest.approx(tuple(fld.origin)) and f.occupancy.shape == f.h.shape[1:]
    np.testing.assert_allclose(f.h_value, fld.evaluate(f.pose, f.t).h[0], rtol=1e-9, atol=1e-12)
    # Every read-out value is there, and the certification is honest for the mode.
    assert f.h_value is not None and f.dhdt is not None and set(f.timings) >= {"perception", "realtime", "predictive"}
    if mode == "none":
        assert f.certified is False and "NOT certified" in f.status
        np.testing.assert_array_equal(f.safe, f.nominal)
        assert f.plan is None and f.predictive is None and f.margin is None
    else:
        assert f.plan.shape == (21, 3) and f.predictive is not None
        np.testing.assert_allclose(f.plan[0], f.pose, atol=1e-9)  # the plan starts at the robot
        assert f.certified == (f.margin >= -1e-9)  # certified means the ISSf constraint holds at the command
        assert ("command certified" in f.status) == f.certified


def test_trial_source_and_its_trial_log(device, tmp_path):
    from layered_safety.viewer.sources import TrialSource

    src = TrialSource("one-ball-slow", "multistage", seed=2, device=device, loop=False)
    trial = src._trial
    first = src.step()
    second = src.step()
    period = trial.lidar_every / trial.substeps / trial.sim.realtime_hz
    assert second.t == pytest.approx(first.t + period)
    for f in (second,):
        (ball,) = f.obstacles
        np.testing.assert_allclose(ball.center, trial.world.obstacle_positions()[0])
        np.testing.assert_allclose(f.pose, trial.world.robot_pose())
        # World-frame cloud: ground returns at z = 0 and ball returns on its sphere (1 cm noise; the ball has
        # moved for at most one LiDAR period since the scan at ~1 m/s).
        p = f.points.astype(np.float64)
        on_ground = np.abs(p[:, 2]) < 0.05
        on_ball = np.abs(np.linalg.norm(p - np.asarray(ball.center), axis=1) - ball.radius) < 0.05 + 1.2 * period
        assert np.all(on_ground | on_ball) and on_ground.mean() > 0.5
        fld = trial.filter.field
        np.testing.assert_allclose(f.h, fld.values.numpy(), rtol=1e-6, atol=1e-7)
        assert f.certified == (f.margin >= -1e-9) and "MuJoCo trial one-ball-slow" in f.status
    # Full replays of a trial: every layer of its frames survives the file.
    with ReplayWriter(tmp_path / "full.npz", meta={"scenario": "one-ball-slow"}) as w:
        w.add(first)
        w.add(second)
    back = Replay(tmp_path / "full.npz").frame(1)
    k = second.slice_index()
    np.testing.assert_allclose(back.h[0], second.h[k], atol=2e-3, rtol=1e-3)
    np.testing.assert_array_equal(back.points, second.points)
    np.testing.assert_array_equal(back.plan, second.plan)
    assert back.certified == second.certified and back.status == second.status
    # The trial's own log (what `eval --record` writes) plays back too: no cloud or field, the rest as logged.
    log = trial.log()
    path = tmp_path / "trial_000.npz"
    np.savez_compressed(path, **log.to_npz_dict())
    rep = ReplaySource(path)
    assert len(rep) == len(log.t) and rep.mode == "multistage" and rep.scenario == "one-ball-slow"
    for i in (0, len(log.t) - 1):
        g = rep.seek(i)
        assert g.t == log.t[i] and g.certified == log.certified[i] and g.h is None and g.points is None
        np.testing.assert_array_equal(g.pose, log.pose[i])
        np.testing.assert_array_equal(g.safe, log.command[i])
        assert g.h_value == pytest.approx(log.h[i])
        (ball,) = g.obstacles
        assert ball.kind == "sphere" and ball.radius == pytest.approx(0.105)
        np.testing.assert_allclose(ball.center, [np.interp(log.t[i], log.gt_t, log.gt_obstacles[:, 0, c]) for c in range(3)])


def test_kinematic_obstacles():
    from layered_safety.sim import Obstacle as SimObstacle

    obs = kinematic_obstacles((SimObstacle("ball", 0.1, (1.0, 2.0), (0.5, -1.0)),
                               SimObstacle("pedestrian", 0.3, (0.0, 0.0), (1.0, 0.0), height=1.7)), 2.0)
    assert obs == (Obstacle("sphere", (2.0, 0.0, 0.1), 0.1), Obstacle("cylinder", (2.0, 0.0, 0.0), 0.3, 1.7))


# Scene geometry of the app (plain NumPy) ---------------------------------------------------------------------
@pytest.mark.parametrize("seed", SEEDS)
def test_prism_mesh_is_closed_and_outward(seed):
    from layered_safety.viewer.app import prism_mesh

    rng = np.random.default_rng(seed)
    a = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(3, 12))))
    poly = np.c_[np.cos(a), np.sin(a)] * rng.uniform(0.2, 1.0)  # convex, counter-clockwise
    for p in (poly, poly[::-1]):
        height = rng.uniform(0.1, 1.0)
        v, f = prism_mesh(p, height)
        tri = v[f].astype(np.float64)
        # Divergence theorem: with outward faces the signed volume is area x height.
        vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
        area = 0.5 * abs(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))
        np.testing.assert_allclose(vol, area * height, rtol=1e-5)
        # Closed: every edge is shared by exactly two triangles, once in each direction.
        edges = [(int(t[i]), int(t[(i + 1) % 3])) for t in f for i in range(3)]
        assert sorted(edges) == sorted((b, a) for a, b in edges)


@pytest.mark.parametrize("seed", SEEDS)
def test_yaw_and_command_arrows(seed):
    from layered_safety.viewer.app import ARROW_SECONDS, command_arrows, yaw_wxyz

    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-np.pi, np.pi)
    w, x, y, z = yaw_wxyz(yaw)
    # Rotate (1, 0, 0) by the quaternion: the result is (cos yaw, sin yaw, 0).
    np.testing.assert_allclose([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)],
                               [math.cos(yaw), math.sin(yaw), 0.0], atol=1e-12)
    nominal, safe = rng.normal(size=3), rng.normal(size=3)
    f = Frame(t=0.0, pose=(1.0, -2.0, yaw), nominal=nominal, predictive=np.array([0.0, 0.0, 0.7]), safe=safe)
    pts, rgb, names = command_arrows(f)
    assert names == ["nominal", "safe"] and pts.shape == (2, 2, 3) and rgb.shape == (2, 3)  # no linear part: no arrow
    for (start, end), cmd in zip(pts, (nominal, safe)):
        vx = math.cos(yaw) * cmd[0] - math.sin(yaw) * cmd[1]
        vy = math.sin(yaw) * cmd[0] + math.cos(yaw) * cmd[1]
        np.testing.assert_allclose(end - start, [ARROW_SECONDS * vx, ARROW_SECONDS * vy, 0.0], atol=1e-12)
        np.testing.assert_allclose(start[:2], [1.0, -2.0])


# The viser app, in-process -------------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_viewer_without_viser_says_how_to_install(monkeypatch, capsys):
    from layered_safety import cli
    from layered_safety.viewer import ViewerDependencyError, require_viser

    monkeypatch.setitem(sys.modules, "viser", None)  # makes `import viser` fail
    with pytest.raises(ViewerDependencyError, match=r"pip install 'layered-safety\[viewer\]'"):
        require_viser()
    assert cli.main(["view", "--port", str(free_port())]) == 2
    assert "pip install 'layered-safety[viewer]'" in capsys.readouterr().err


def test_viewer_app_in_process(tmp_path):
    pytest.importorskip("viser")  # a dev install has it; the browser test requires it outright
    from layered_safety.viewer import LAYERS, Viewer

    rng = np.random.default_rng(3)
    path = tmp_path / "trial.npz"
    with ReplayWriter(path, meta={"scenario": "demo"}, h_slices="all") as log:
        for i in range(6):
            log.add(analytic_frame(0.1 * i, rng))
    viewer = Viewer(ReplaySource(path), port=free_port(), playing=False)
    try:
        assert viewer.url.startswith("http://127.0.0.1:")  # this machine only, unless a host is given
        assert viewer.frames_shown == 1 and viewer.frame.t == 0.0
        assert viewer.step().t == pytest.approx(0.1) and viewer.time_slider.value == pytest.approx(0.1)
        # The drawn slice follows the heading until the slider picks one.
        assert viewer.theta_index(viewer.frame) == viewer.frame.slice_index()
        assert viewer.theta_slider.max == 5 and not viewer.theta_slider.disabled
        viewer.theta_slider.value = (viewer.frame.slice_index() + 2) % 6
        assert not viewer.follow_heading.value
        assert viewer.theta_index(viewer.frame) == (viewer.frame.slice_index() + 2) % 6
        # The time slider seeks.
        viewer.time_slider.value = 0.4
        assert viewer.frame.t == pytest.approx(0.4) and not viewer.playing
        # Layer toggles hide their scene nodes.
        for name in LAYERS:
            assert name in viewer._nodes
        viewer.layer_boxes["Safety function h"].value = False
        assert viewer._nodes["Safety function h"].visible is False
        viewer.layer_boxes["Safety function h"].value = True
        assert viewer._nodes["Safety function h"].visible is True
        text = viewer.readout.content
        assert "∂h/∂t" in text and "constraint margin" in text and "poisson time" in text
        assert viewer.step().t == pytest.approx(0.5) and viewer.step() is None  # the end pauses
        assert not viewer.playing
    finally:
        viewer.close()


class _FailingSource:
    """A frame source whose second frame fails (as a solver or a simulator may)."""

    kind, scenarios, modes, scenario, mode = "live", ("x",), ("none",), "x", "none"

    def reset(self, scenario=None, mode=None):
        return Frame(t=0.0, pose=(0, 0, 0))

    def step(self):
        raise ConfigError("the source broke")


def test_viewer_stops_and_says_why_when_a_step_fails():
    pytest.importorskip("viser")
    import time

    from layered_safety.viewer import Viewer

    viewer = Viewer(_FailingSource(), port=free_port(), rate_hz=50.0, playing=True)
    try:
        viewer.start()
        deadline = time.time() + 10.0
        while viewer.error is None and time.time() < deadline:
            time.sleep(0.02)
        assert isinstance(viewer.error, ConfigError) and not viewer.playing
        assert "Playback stopped" in viewer.readout.content and "the source broke" in viewer.readout.content
    finally:
        viewer.close()


def test_viewer_plays_a_live_source(device):
    pytest.importorskip("viser")
    from layered_safety.viewer import Viewer

    src = SyntheticSource("one-ball-slow", "multistage", device=device, pattern=SMALL_PATTERN, fields=False)
    viewer = Viewer(src, port=free_port(), rate_hz=50.0, playing=True)
    try:
        viewer.start()
        import time

        deadline = time.time() + 20.0
        while viewer.frames_shown < 4 and time.time() < deadline:
            time.sleep(0.05)
        assert viewer.frames_shown >= 4
        viewer.pause()
        viewer.mode_dropdown.value = "none"  # selecting restarts the trial in the new mode
        time.sleep(0.1)
        assert src.mode == "none" and viewer.frame.t == 0.0
    finally:
        viewer.close()


# Command line and example ------------------------------------------------------------------------------------
def test_demo_view_and_view_pass_their_arguments_to_the_viewer(monkeypatch):
    import layered_safety.viewer.app as app
    from layered_safety import cli

    calls = []
    monkeypatch.setattr(app, "serve", lambda **kw: calls.append(kw) or 0)
    assert cli.main(["demo", "--view", "--scenario", "two-ball", "--mode", "realtime", "--seed", "4"]) == 0
    assert cli.main(["view", "--replay", "x.npz", "--host", "0.0.0.0", "--port", "9001", "--kinematic",
                     "--duration", "1.5"]) == 0
    assert cli.main(["demo", "--view", "--scenario-file", "mine.toml"]) == 0
    demo, view, demo_file = calls
    assert demo_file["scenario"] == "mine.toml"
    assert (demo["scenario"], demo["mode"], demo["seed"], demo["host"], demo["port"]) == ("two-ball", "realtime", 4,
                                                                                          "127.0.0.1", 8080)
    assert demo["replay"] is None and not demo["kinematic"]
    assert (view["replay"], view["host"], view["port"], view["kinematic"], view["duration"]) == ("x.npz", "0.0.0.0",
                                                                                                  9001, True, 1.5)


def test_view_reports_bad_input(capsys, tmp_path):
    pytest.importorskip("viser")
    from layered_safety import cli

    assert cli.main(["view", "--replay", str(tmp_path / "missing.npz"), "--port", str(free_port())]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert cli.main(["view", "--scenario", "no-such", "--port", str(free_port()), "--kinematic"]) == 2
    assert "unknown scenario" in capsys.readouterr().err
    assert cli.main(["view", "--mode", "bogus", "--port", str(free_port())]) == 2
    assert "mode" in capsys.readouterr().err


def test_viewer_example_runs_headless(device, capsys):
    import importlib.util
    import pathlib

    pytest.importorskip("viser")  # the example builds the viewer's scene (its GPU run had no viser installed)

    path = pathlib.Path(__file__).resolve().parents[1] / "examples" / "02_viewer.py"
    spec = importlib.util.spec_from_file_location("example_02_viewer", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--headless", "--device", device, "--frames", "2", "--scenario", "one-ball-fast"]) == 0
    out = capsys.readouterr().out
    assert "t** = 0.2" in out and "constraint margin" in out and "MuJoCo trial one-ball-fast" in out


SHORT_SCENARIO = """
name = "short-ball"
description = "one-ball-slow cut to 0.35 s, for tests"
platform = "go2"
duration = 0.35
nominal_command = [0.0, 0.0, 0.0]
start = [0.0, 0.0, 0.0]

[[obstacles]]
kind = "ball"
radius = 0.105
speed = 1.0
heading_deg = 90.0
arrival = 1.5
"""


@pytest.mark.parametrize("kinematic", [False, True])
def test_view_record_writes_a_full_replay(tmp_path, capsys, kinematic):
    from layered_safety import cli

    scenario = tmp_path / "short-ball.toml"
    scenario.write_text(SHORT_SCENARIO)
    out = tmp_path / "rec" / "trial.npz"
    argv = ["view", "--record", str(out), "--scenario", str(scenario), "--mode", "realtime", "--device", TEST_DEVICE]
    assert cli.main(argv + (["--kinematic"] if kinematic else [])) == 0
    assert "--replay" in capsys.readouterr().out
    rep = Replay(out)
    assert rep.meta["scenario"] == "short-ball" and rep.meta["mode"] == "realtime"
    assert rep.meta["source"] == ("SyntheticSource" if kinematic else "TrialSource")
    assert rep.times[0] < 0.05 and rep.times[-1] == pytest.approx(0.3 if kinematic else 0.35, abs=1e-9)
    assert np.all(np.diff(rep.times) > 0)
    # Each frame kept its own map and field (not views of buffers that later frames overwrote): the occupied
    # cells lie inside the lifted obstacles of the same frame, where h <= 0.
    occupied_frames = 0
    for i in range(len(rep)):
        f = rep.frame(i)
        occ = f.occupancy > 0.5
        if occ.any():
            occupied_frames += 1
            assert np.all(f.h[0][occ] <= 1e-3), f"frame {i}: occupied cells outside h <= 0"
    assert occupied_frames >= 2 and len({rep.frame(i).occupancy.sum() for i in range(len(rep))}) >= 3
    last = rep.frame(len(rep) - 1)
    assert last.h is not None and last.h.shape == (1, 120, 120) and last.points is not None and len(last.points) > 0
    assert last.occupancy is not None and last.certified is not None and last.margin is not None
    # A scenario given as a file can be chosen again by its name after switching away.
    src = SyntheticSource(str(scenario), device=TEST_DEVICE, fields=False, pattern=SMALL_PATTERN, loop=False)
    assert src.scenario == "short-ball" and "short-ball" in src.scenarios
    src.reset(scenario="walk")
    assert src.reset(scenario="short-ball").t == 0.0 and src.scenario == "short-ball"
    with pytest.raises(ConfigError):
        from layered_safety.viewer import record_trial

        record_trial(SyntheticSource(str(scenario), device=TEST_DEVICE, fields=False, pattern=SMALL_PATTERN, loop=True),
                     tmp_path / "never.npz")
