"""LayeredSafetyFilter: presets, modes, the predictive hold, safe behaviour before perception and on bad input, and
end to end on synthetic LiDAR scans and on a solved Poisson safety function."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from layered_safety import (ConfigError, Footprint, InputShapeError, LayeredConfig, LayeredSafetyFilter, MapConfig,
                            PoissonConfig, PoissonSafetyFunction, PredictiveSafetyFilter, RealTimeSafetyFilter,
                            TimestampError,
                            VelocityLimits)
from layered_safety.synthetic import Cylinder, ScanPattern, Scene, scan

from conftest import TEST_DEVICE

# A small grid keeps perception fast on the CPU (3.2 m window at 5 cm, 8 orientation slices).
SMALL_MAP = MapConfig(size_cells=(64, 64), resolution=0.05)
SMALL_POISSON = PoissonConfig(num_theta=8)
MODES = ("none", "predictive", "realtime", "multistage", "state_constrained_mpc")


def small_config(preset="go2"):
    return LayeredConfig.from_preset(preset).replace(map=SMALL_MAP, poisson=SMALL_POISSON)


class DiscField:
    """Analytic oracle: h = |p - c(t)| - r, c(t) = c0 + v t (the field's own time is ``t``)."""

    def __init__(self, center, radius, velocity=(0.0, 0.0), t=0.0):
        self.c0, self.r, self.v, self.t = np.array(center, float), radius, np.array(velocity, float), t

    def evaluate(self, states, t=None):
        states = np.atleast_2d(states)
        tt = np.full(len(states), self.t) if t is None else np.broadcast_to(t, (len(states),))
        d = states[:, :2] - (self.c0 + self.v * tt[:, None])
        dist = np.linalg.norm(d, axis=1)
        n = d / dist[:, None]
        return SimpleNamespace(h=dist - self.r, grad=np.column_stack([n, np.zeros(len(states))]), dhdt=-(n @ self.v))


def rot(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------------------------ presets
def test_presets_load_with_their_numbers(tmp_path):
    go2, g1 = LayeredConfig.from_preset("go2"), LayeredConfig.from_preset("g1")
    assert go2.name == "go2" and g1.name == "g1"
    assert go2.limits == VelocityLimits(vx=(-1.0, 1.5), vy=(-0.8, 0.8), wz=(-2.0, 2.0))
    assert go2.footprint.name == "box" and g1.footprint.name == "ellipse"
    assert go2.predictive.horizon == 20 and go2.predictive.dt == 0.05 and go2.predictive.weights == (5.0, 5.0, 1.0)
    assert go2.predictive_rate_hz == 20.0
    assert g1.limits.vx[1] < go2.limits.vx[1] and g1.map.z_max == 1.40
    user = tmp_path / "mine.toml"
    user.write_text('[footprint]\ntype = "circle"\nradius = 0.3\n[realtime]\nalpha = 4.0\nepsilon = 8.0\n'
                    '[limits]\nvx = [-0.5, 0.5]\nvy = [-0.5, 0.5]\nwz = [-1, 1]\n[layered]\npredictive_rate_hz = 10\n'
                    '[sim]\nmass = 3.0\n')
    cfg = LayeredConfig.from_preset(str(user))
    assert cfg.name == "mine" and cfg.realtime.alpha == 4.0 and cfg.predictive_rate_hz == 10
    assert cfg.footprint.name == "circle"
    with pytest.raises(ConfigError):
        LayeredConfig.from_preset("spot")
    bad = tmp_path / "bad.toml"
    bad.write_text("[realtim]\nalpha = 1.0\n")
    with pytest.raises(ConfigError):
        LayeredConfig.from_preset(str(bad))
    bad.write_text("[realtime]\nalpha = -1.0\n")
    with pytest.raises(ConfigError):
        LayeredConfig.from_preset(str(bad))
    with pytest.raises(ConfigError):
        LayeredSafetyFilter(go2, mode="fastest")


# ------------------------------------------------------------------------------------------------ modes
@pytest.mark.parametrize("preset", ["go2", "g1"])
@pytest.mark.parametrize("mode", MODES)
def test_before_perception_is_safe_and_uncertified(mode, preset):
    f = LayeredSafetyFilter(small_config(preset), mode=mode, device=TEST_DEVICE)
    sc = f.command((0.0, 0.0, 0.0), (1.0, 0.2, 0.3), 0.0)
    assert not sc.certified and sc.reason
    if mode == "none":
        np.testing.assert_array_equal(sc.command, [1.0, 0.2, 0.3])
    else:
        np.testing.assert_array_equal(sc.command, [0.0, 0.0, 0.0])
    assert math.isnan(sc.h)


@pytest.mark.parametrize("preset", ["go2", "g1"])
def test_modes_on_an_oracle_field(preset):
    """Each mode returns what the docs say, on an analytic field given through set_field."""
    pose, mu_d = np.array([0.0, 0.0, 0.4]), np.array([0.8, 0.0, 0.0])
    oracle = DiscField((1.2, 0.6), 0.4)
    out = {}
    for mode in MODES:
        f = LayeredSafetyFilter(small_config(preset), mode=mode, device=TEST_DEVICE)
        f.set_field(oracle)
        out[mode] = f.command(pose, mu_d, 0.0)
    assert not out["none"].certified
    np.testing.assert_array_equal(out["none"].command, mu_d)
    rt = out["realtime"].realtime
    np.testing.assert_array_equal(rt.mu_ref, mu_d)
    np.testing.assert_array_equal(out["realtime"].command, rt.command)
    assert out["realtime"].certified and out["realtime"].predictive is None
    ms = out["multistage"]
    np.testing.assert_allclose(ms.realtime.mu_ref, ms.predictive)  # the CBF-QP filters mu_p, not mu_d
    assert ms.certified and ms.plan.shape == (21, 3)
    pr = out["predictive"]
    assert pr.realtime is None and pr.certified == pr.predictive_result.ok
    np.testing.assert_allclose(pr.command, pr.predictive_result.command)
    sc = out["state_constrained_mpc"]
    assert sc.predictive_result is not None and sc.plan is not None
    # The state-constrained baseline and the DCBF layer solve different problems.
    assert np.abs(sc.predictive - pr.predictive).max() > 1e-4
    baseline = LayeredSafetyFilter(small_config(), mode="state_constrained_mpc", device=TEST_DEVICE)
    assert baseline.predictive_filter.constraint == "state"
    # Expected value of h at the pose from the oracle.
    assert ms.h == pytest.approx(math.hypot(1.2, 0.6) - 0.4)


def test_predictive_layer_runs_at_its_rate_and_holds_in_world_frame():
    f = LayeredSafetyFilter(small_config(), mode="multistage", device=TEST_DEVICE)
    f.set_field(DiscField((1.0, 0.3), 0.35))
    fresh, held = [], []
    for k in range(11):  # 100 Hz control for 0.1 s, predictive at 20 Hz
        yaw = 0.05 * k  # the robot turns: the held command is fixed in the world, so its body form changes
        sc = f.command((0.0, 0.0, yaw), (0.8, 0.0, 0.0), 0.01 * k)
        fresh.append(sc.predictive_fresh)
        held.append(rot(yaw) @ sc.predictive)
        assert sc.timings["predictive"] > 0 if sc.predictive_fresh else sc.timings["predictive"] == 0.0
    assert fresh == [k % 5 == 0 for k in range(11)]
    for k in range(1, 5):
        np.testing.assert_allclose(held[k], held[0], atol=1e-12)


def test_timestamps_shapes_and_stale_fields():
    f = LayeredSafetyFilter(small_config(), mode="realtime", device=TEST_DEVICE)
    f.set_field(DiscField((2.0, 0.0), 0.4), t=0.0)
    assert f.command((0, 0, 0), (0.5, 0, 0), 0.1).certified
    with pytest.raises(TimestampError):
        f.command((0, 0, 0), (0.5, 0, 0), 0.05)
    with pytest.raises(TimestampError):
        f.command((0, 0, 0), (0.5, 0, 0), math.nan)
    with pytest.raises(InputShapeError):
        f.command((0, 0), (0.5, 0, 0), 0.2)
    with pytest.raises(InputShapeError):
        f.command((0, 0, 0), (0.5, 0), 0.2)
    stale = f.command((0, 0, 0), (0.5, 0, 0), 0.1 + f.config.max_field_age + 0.5)
    assert not stale.certified and "old" in stale.reason
    nan_pose = f.command((math.nan, 0, 0), (0.5, 0, 0), 2.0)
    assert not nan_pose.certified and np.all(nan_pose.command == 0.0)


def test_infeasible_real_time_layer_is_reported():
    """An obstacle rushing at the robot faster than the limits allow: the command is the best one in the box and
    the result is not certified."""
    cfg = small_config().replace(limits=VelocityLimits(vx=(-0.3, 0.3), vy=(-0.3, 0.3), wz=(-0.5, 0.5)))
    f = LayeredSafetyFilter(cfg, mode="realtime", device=TEST_DEVICE)
    f.set_field(DiscField((0.6, 0.0), 0.4, velocity=(-3.0, 0.0)), t=0.0)
    sc = f.command((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)
    assert sc.realtime.status == "infeasible" and not sc.certified and "infeasible" in sc.reason
    assert sc.command[0] == pytest.approx(-0.3)


# ------------------------------------------------------------------------------------------------ end to end
def test_end_to_end_on_synthetic_scans(device):
    """Perception at 10 Hz and control at 100 Hz: the multistage filter steers a single integrator driven straight
    at a post around it; the robot's box never touches the post."""
    f = LayeredSafetyFilter(small_config(), mode="multistage", device=device)
    post = Cylinder((1.3, 0.05), 0.15, 1.0)
    rng = np.random.default_rng(1)
    pattern = ScanPattern(num_azimuth=250, num_elevation=20)
    fp = Footprint.go2()
    pose, hs, certified = np.zeros(3), [], []
    for k in range(200):
        t = 0.01 * k
        if k % 10 == 0:
            pts = scan(Scene(cylinders=(post,)), (pose[0], pose[1], 0.3), pose[2], pattern=pattern, rng=rng)
            fld = f.update_perception(pts, (pose[0], pose[1], 0.3, pose[2]), t, robot_pose=pose)
            assert fld.converged
        sc = f.command(pose, (1.0, 0.0, 0.0), t)
        hs.append(sc.h)
        certified.append(sc.certified)
        assert sc.timings["perception"] > 0 and sc.timings["realtime"] > 0
        pose = pose + 0.01 * (rot(pose[2]) @ sc.command)
        # Ground truth: the post's centre, in the body frame, lies outside the (unmargined) box by its radius.
        q = rot(pose[2]).T @ np.array([post.center[0] - pose[0], post.center[1] - pose[1], 0.0])
        assert fp.signed_distance(q[None, :2])[0] > post.radius
    assert np.mean(certified) > 0.95
    assert min(hs) > 0.0 and min(hs) < 0.5  # it did pass close
    assert pose[0] > 1.5  # and it got past


@pytest.mark.parametrize("alpha,eps", [(1.0, 10.0), (3.0, 5.0), (8.0, math.inf)])
def test_closed_loop_invariance_on_a_solved_psf(alpha, eps):
    """A point-like robot (circle footprint) driven straight at a disc obstacle through the real-time filter on a
    solved Poisson safety function never reaches h < 0 beyond the Euler discretisation."""
    res = SMALL_MAP.resolution
    psf = PoissonSafetyFunction(SMALL_MAP, Footprint.circle(0.2), SMALL_POISSON, device=TEST_DEVICE)
    origin = np.array([-1.6, -1.6])
    xs = origin[0] + (np.arange(64) + 0.5) * res
    gx, gy = np.meshgrid(xs, origin[1] + (np.arange(64) + 0.5) * res)
    occ = (gx - 0.6) ** 2 + (gy - 0.05) ** 2 <= 0.25**2
    field = psf.solve(occ, origin, t=0.0)
    assert field.converged
    filt = RealTimeSafetyFilter(alpha, eps)
    pose, dt, hs = np.array([-0.9, 0.0, 0.0]), 5e-3, []
    for _ in range(600):
        r = filt.filter_field(field, pose, rot(pose[2]).T @ np.array([1.0, 0.0, 0.0]))
        assert r.certified
        hs.append(r.h)
        pose = pose + dt * r.command_world
    hs = np.array(hs)
    assert hs[0] > 0.3 and hs.min() < 0.3
    # Up to discretisation: Euler steps of 5 mm, and the grid (the field's gradient is the interpolated central
    # difference of h, not the exact derivative of the interpolated h, so they disagree by a fraction of a cell).
    print(f"alpha {alpha} eps {eps}: min h {hs.min():.5f}")
    assert hs.min() >= -0.15 * res
    # The zero level of h sits at the footprint radius from the obstacle (to a couple of cells).
    assert math.hypot(pose[0] - 0.6, pose[1] - 0.05) >= 0.25 + 0.2 - 2 * res


def test_unconverged_poisson_solve_is_not_certified():
    """A field whose solve stopped short of its tolerance is used (it is the best estimate) but never certified."""
    cfg = small_config().replace(poisson=PoissonConfig(num_theta=8, max_cycles=1, max_sweeps=2, tolerance=1e-12))
    f = LayeredSafetyFilter(cfg, mode="multistage", device=TEST_DEVICE)
    pts = scan(Scene(cylinders=(Cylinder((1.0, 0.0), 0.15, 1.0),)), (0.0, 0.0, 0.3), 0.0,
               ScanPattern(num_azimuth=200, num_elevation=16), np.random.default_rng(0))
    fld = f.update_perception(pts, (0.0, 0.0, 0.3, 0.0), 0.0)
    assert not fld.converged
    sc = f.command((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), 0.0)
    assert not sc.certified and "did not converge" in sc.reason


# ------------------------------------------------------------------------------------------------ certification
class UnconvergedDisc(DiscField):
    converged = False


def test_unconverged_fields_are_never_certified_by_any_layer():
    """An oracle or solved field whose ``converged`` is False certifies nothing, even when every constraint holds."""
    fld = UnconvergedDisc((2.0, 0.0), 0.3)
    rt = RealTimeSafetyFilter(alpha=2.0, epsilon=5.0)
    res = rt.filter_field(fld, (0.0, 0.0, 0.0), (0.1, 0.0, 0.0), 0.0)
    assert res.status == "unconverged_field" and not res.certified and res.margin >= 0
    ok = rt.filter_field(DiscField((2.0, 0.0), 0.3), (0.0, 0.0, 0.0), (0.1, 0.0, 0.0), 0.0)
    assert ok.certified and np.allclose(ok.command, res.command)
    plan = PredictiveSafetyFilter(horizon=10).plan(fld, (0.0, 0.0, 0.0), (0.1, 0.0, 0.0), 0.0)
    assert plan.max_violation <= plan.violation_tolerance and not plan.ok
    for mode in ("predictive", "realtime", "multistage"):
        f = LayeredSafetyFilter(small_config(), mode=mode, device=TEST_DEVICE)
        f.set_field(fld, 0.0)
        sc = f.command((0.0, 0.0, 0.0), (0.1, 0.0, 0.0), 0.0)
        assert not sc.certified and "converge" in sc.reason


def test_a_new_field_triggers_a_new_plan():
    """A held plan is only certified against the field it was computed on: a new field re-plans at once."""
    f = LayeredSafetyFilter(small_config(), mode="predictive", device=TEST_DEVICE)
    f.set_field(DiscField((1.0, 0.3), 0.35), 0.0)
    assert f.command((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), 0.0).predictive_fresh
    assert not f.command((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), 0.01).predictive_fresh
    f.set_field(DiscField((0.6, 0.0), 0.35), 0.02)  # an obstacle appears right ahead
    sc = f.command((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), 0.02)
    assert sc.predictive_fresh and sc.plan is not None
    assert np.all(DiscField((0.6, 0.0), 0.35).evaluate(sc.plan).h >= -1e-3)


def test_a_failed_call_does_not_advance_the_clock():
    class Broken(DiscField):
        def evaluate(self, states, t=None):
            raise RuntimeError("field backend failed")

    f = LayeredSafetyFilter(small_config(), mode="realtime", device=TEST_DEVICE)
    f.set_field(Broken((1.0, 0.0), 0.3), 0.0)
    with pytest.raises(RuntimeError):
        f.command((0.0, 0.0, 0.0), (0.1, 0.0, 0.0), 5.0)
    f.set_field(DiscField((1.0, 0.0), 0.3), 0.0)
    assert f.command((0.0, 0.0, 0.0), (0.1, 0.0, 0.0), 0.1).certified  # t = 0.1 is not "backwards"


def test_sensor_dropout_makes_the_field_stale():
    """Empty clouds for longer than max_field_age end the certification, whatever the layers say."""
    f = LayeredSafetyFilter(small_config(), mode="multistage", device=TEST_DEVICE)
    rng = np.random.default_rng(21)
    pts = scan(Scene(cylinders=(Cylinder((1.0, 0.4), 0.1, 1.0),)), (0, 0, 0.3), 0.0, rng=rng)
    for k in range(3):
        f.update_perception(pts, (0, 0, 0.3, 0), 0.1 * (k + 1))
    assert f.command((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.3).certified
    t = 0.3
    for k in range(10):
        t += 0.1
        f.update_perception(np.zeros((0, 3)), (0, 0, 0.3, 0), t)
    sc = f.command((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), t)
    assert not sc.certified and "old" in sc.reason and sc.field_age == pytest.approx(t - 0.3)
