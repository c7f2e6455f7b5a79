"""Theorem "main-thm" (full-order system safety) on the MuJoCo full-order robot.

Tracking controller k: first-order velocity loop with acceleration feed-forward and time constant tau, unsaturated,
so the tracking CLF V = 1/2 |chi_dot - chi_dot_s|^2 has beta = 1/2 and lambda = 2 / tau. The ROM command chi_dot_s is
the library's real-time ISSf CBF-QP (eq. "our-Issf") on an analytic moving-disc safety function h, recomputed every
physics step. With mu = 4 beta (lambda - alpha) / epsilon (the bound eq. "thm1_bound" with equality) the barrier
B = h - V / mu must stay >= 0 along the trajectory, starting from B(0) >= 0 with a large initial tracking error.
"""

import numpy as np
import pytest

from layered_safety.config import SimConfig, TrackingConfig
from layered_safety.realtime import RealTimeSafetyFilter
from layered_safety.sim.controller import TrackingController
from layered_safety.sim.model import SimWorld


def _disc_h(pose, t, c0, vc, radius):
    """h = |p - c(t)| - radius for an obstacle disc moving at vc; (h, grad (3,), dh/dt)."""
    c = np.asarray(c0) + t * np.asarray(vc)
    d = np.asarray(pose[:2]) - c
    n = np.linalg.norm(d)
    u = d / n
    return n - radius, np.array([u[0], u[1], 0.0]), -float(u @ vc)


def _simulate(tau, feedforward, alpha, epsilon, mu, v0, c0, vc, radius, seconds=3.0):
    sim = SimConfig(tracking=TrackingConfig(tau_linear=tau, tau_yaw=tau, max_accel=1e3, max_yaw_accel=1e3,
                                            feedforward=feedforward))
    world = SimWorld(sim, start=(0.0, 0.0, 0.0), start_velocity=v0)
    ctrl = TrackingController(sim, 1.0 / sim.physics_hz)
    rt = RealTimeSafetyFilter(alpha=alpha, epsilon=epsilon)
    mu_ref = np.array([1.0, 0.0, 0.3])  # drive at the obstacle, turning slowly
    barrier, hs = [], []
    for _ in range(int(seconds * sim.physics_hz)):
        pose, vel, t = world.robot_pose(), world.robot_velocity(), world.time
        h, grad, dhdt = _disc_h(pose, t, c0, vc, radius)
        res = rt.filter(mu_ref, pose, h, grad, dhdt)
        e = vel - res.command_world
        barrier.append(h - 0.5 * float(e @ e) / mu)
        hs.append(h)
        world.step(ctrl(res.command, pose, vel))
    return np.array(barrier), np.array(hs)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_barrier_stays_nonnegative(seed):
    rng = np.random.default_rng(seed)
    tau = rng.uniform(0.15, 0.3)
    lam, beta = 2.0 / tau, 0.5
    alpha = rng.uniform(0.5, 2.0)
    epsilon = rng.uniform(1.0, 3.0)
    mu = 4.0 * beta * (lam - alpha) / epsilon
    assert lam >= alpha + epsilon * mu / (4 * beta) - 1e-12
    c0 = np.array([rng.uniform(0.8, 1.0), rng.uniform(-0.2, 0.2)])
    vc = np.array([-rng.uniform(0.3, 0.8), 0.0])
    radius = 0.4
    v0 = np.array([rng.uniform(1.5, 2.0), rng.uniform(-0.5, 0.5), 0.0])  # rushing at it
    b, h = _simulate(tau, True, alpha, epsilon, mu, v0, c0, vc, radius)
    assert b[0] >= 0.0
    # Discrete-time (2 ms) holds of the command cost O(dt) in h; allow 2 mm.
    assert b.min() >= -2e-3, f"B dipped to {b.min():.4f}"
    # Not vacuous: the tracking error is a large part of B at the start, and the obstacle closes in on the robot.
    assert h[0] - b[0] > 0.3 * h[0]
    assert h.min() < 0.6 * h[0]


def test_barrier_violated_when_the_bound_fails():
    """The same scene with a slow tracking loop (lambda far below alpha + eps mu / (4 beta)) breaks B >= 0."""
    alpha, epsilon, tau_good = 1.0, 2.0, 0.2
    mu = 4 * 0.5 * (2.0 / tau_good - alpha) / epsilon
    b, h = _simulate(1.5, False, alpha, epsilon, mu, np.array([1.2, 0.0, 0.0]), np.array([1.4, 0.0]),
                     np.array([-0.6, 0.0]), 0.4)
    assert b[0] >= 0.0 and b.min() < 0.0
