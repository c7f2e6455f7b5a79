"""Closed-loop trials on hand-computable cases, with filters written plainly here (the layered filter has its own tests).

- a nominal pass-through filter: the robot stands still and a ball passes at a known distance, so the minimum
  exact clearance and the ground-truth h0 are known;
- the library's real-time ISSf filter on the exact clearance of the true obstacles: the loop avoids a ball.
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from layered_safety.config import MapConfig, SimConfig
from layered_safety.realtime import RealTimeSafetyFilter
from layered_safety.sim import metrics
from layered_safety.sim.groundtruth import ClearanceGroundTruth, PsfGroundTruth
from layered_safety.sim.scenario import Scenario
from layered_safety.sim.trial import Trial

from conftest import TEST_DEVICE

SIM = SimConfig()


class NominalFilter:
    """Sends mu_d unchanged (what mode "none" means); counts the LiDAR frames it was given."""

    def __init__(self):
        self.frames = []

    def update_perception(self, points, sensor_pose, t, robot_pose=None):
        self.frames.append((t, len(points)))

    def command(self, pose, mu_des_body, t):
        return SimpleNamespace(command=np.asarray(mu_des_body, dtype=np.float64), h=math.nan, certified=False,
                               timings={"realtime": 0.0})


class OracleRealtimeFilter:
    """Real-time ISSf CBF-QP on the exact clearance of the true obstacle positions (read from the world)."""

    def __init__(self, world_ref, alpha=3.0, epsilon=2.0):
        self.world_ref = world_ref
        self.rt = RealTimeSafetyFilter(alpha=alpha, epsilon=epsilon)
        self.gt = ClearanceGroundTruth(SIM.footprint)

    def update_perception(self, points, sensor_pose, t, robot_pose=None):
        pass

    def command(self, pose, mu_des_body, t):
        w = self.world_ref()
        c = w.obstacle_positions()[None, :, :2]
        h, g = self.gt.h_and_grad(np.asarray(pose)[None], c, w.obstacle_radii())
        vel = np.array([ob.velocity for ob in w.obstacles])
        # Obstacles move: dh/dt = -grad_xy h . v of the nearest obstacle (its centre velocity).
        d = np.linalg.norm(c[0] - np.asarray(pose[:2]), axis=1) - w.obstacle_radii()
        dhdt = -float(g[0, :2] @ vel[int(np.argmin(d))])
        res = self.rt.filter(mu_des_body, pose, h[0], g[0], dhdt)
        return SimpleNamespace(command=res.command, h=h[0], certified=res.certified, timings={"realtime": 0.0})


def _scenario(offset, speed=1.0, arrival=1.5, duration=3.0):
    return Scenario.from_dict({"name": "pass", "duration": duration, "obstacles": [
        {"kind": "ball", "radius": 0.105, "speed": speed, "heading_deg": -90.0, "arrival": arrival, "offset": offset,
         "target": [0.0, 0.0]}]})


@pytest.mark.parametrize("dist", [0.6, 0.9])
def test_ball_passing_at_known_distance(dist):
    # Heading -90 (moving -y): the left normal is +x, so offset = dist passes dist in front of the robot centre.
    sc = _scenario(dist)
    filt = NominalFilter()
    trial = Trial(sc, "none", seed=0, trial_index=0, safety_filter=filt, sim_config=SIM)
    snap = trial.step()
    assert snap.new_scan and snap.points.shape[1] == 3 and not snap.contact
    log = trial.run()
    assert not log.contact and len(log.t) == 300
    assert len(filt.frames) == 30 and np.allclose([f[0] for f in filt.frames], np.arange(30) * 0.1)
    np.testing.assert_allclose(log.pose, 0.0, atol=1e-9)
    np.testing.assert_allclose(log.gt_t, np.arange(31) * 0.1, atol=1e-9)
    clear = ClearanceGroundTruth(SIM.footprint).h0(log.gt_pose, log.gt_obstacles, log.obstacle_radii)
    # Closest approach at t = 1.5 s (a sample): gap = dist - half length - radius.
    assert metrics.robustness(clear) == pytest.approx(dist - 0.35 - 0.105, abs=0.005)
    # The front face is flat: the gap is that minimum while the ball is within the box's width (|y| <= 0.155).
    assert np.all(clear[14:17] == pytest.approx(dist - 0.35 - 0.105, abs=0.005))
    assert metrics.effort(log.command, log.mu_d, SIM.effort_weights, log.control_dt) == 0.0


def test_ground_truth_psf_minimum_at_closest_approach():
    from layered_safety.footprint import Footprint

    dist = 0.8
    sc = _scenario(dist, duration=2.0)
    trial = Trial(sc, "none", safety_filter=NominalFilter(), sim_config=SIM)
    log = trial.run()
    gt = PsfGroundTruth(MapConfig(), Footprint.go2(), device=TEST_DEVICE)
    # Only the samples around the closest approach (t = 1.5 s) to keep the test fast.
    sel = slice(13, 18)
    h0 = gt.h0(log.gt_pose[sel], log.gt_obstacles[sel], log.obstacle_radii, log.gt_t[sel])
    assert int(np.argmin(h0)) == 2
    # Reference: a fresh solve with the ball exactly at its closest point (dist, 0) and the robot at the origin.
    ref_gt = PsfGroundTruth(MapConfig(), Footprint.go2(), device=TEST_DEVICE)
    ref = ref_gt.h0(np.zeros((1, 3)), np.array([[[dist, 0.0]]]), np.array([0.105]), np.array([1.5]))[0]
    assert h0.min() == pytest.approx(ref, abs=0.01)
    assert 0.0 < ref < 1.0


def test_contact_is_failure_and_effort_counts():
    sc = _scenario(0.0, duration=3.0)
    log = Trial(sc, "none", safety_filter=NominalFilter(), sim_config=SIM).run()
    assert log.contact
    # Ball (moving -y) reaches the box side (half width 0.155) at (1.5 - (0.155 + 0.105)) s.
    assert log.contact_time == pytest.approx(1.5 - 0.26, abs=0.02)
    assert log.t[-1] < 1.5  # stopped at the contact


@pytest.mark.parametrize("seed", [0, 1])
def test_realtime_filter_in_the_loop_avoids_the_ball(seed):
    sc = Scenario.from_dict({"name": "dodge", "duration": 3.0, "obstacles": [
        {"kind": "ball", "radius": 0.105, "speed": 1.0, "heading_deg": 90.0, "heading_jitter_deg": 5.0,
         "arrival": 1.8, "offset": 0.0, "offset_jitter": 0.1}]})
    holder = {}
    filt = OracleRealtimeFilter(lambda: holder["trial"].world)
    trial = Trial(sc, "realtime", seed=seed, safety_filter=filt, sim_config=SIM)
    holder["trial"] = trial
    log = trial.run()
    assert not log.contact
    clear = ClearanceGroundTruth(SIM.footprint).h0(log.gt_pose, log.gt_obstacles, log.obstacle_radii)
    assert clear.min() > 0.0
    assert metrics.effort(log.command, log.mu_d, SIM.effort_weights, log.control_dt) > 0.0
    assert np.linalg.norm(log.pose[-1, :2]) > 0.1  # it had to move


def test_trials_are_deterministic():
    sc = Scenario.from_dict({"name": "d", "duration": 1.0, "obstacles": [
        {"speed": 1.0, "speed_jitter": 0.2, "heading_jitter_deg": 10.0, "offset_jitter": 0.3}]})
    a = Trial(sc, "none", seed=4, trial_index=2, safety_filter=NominalFilter(), sim_config=SIM)
    b = Trial(sc, "none", seed=4, trial_index=2, safety_filter=NominalFilter(), sim_config=SIM)
    sa, sb = a.step(), b.step()
    np.testing.assert_array_equal(sa.points, sb.points)
    la, lb = a.run(), b.run()
    np.testing.assert_array_equal(la.gt_obstacles, lb.gt_obstacles)
    c = Trial(sc, "none", seed=4, trial_index=3, safety_filter=NominalFilter(), sim_config=SIM)
    assert not np.array_equal(c.step().points, sa.points)
