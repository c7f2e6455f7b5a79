"""Footprints: exact signed distances, the conservative ellipse polygon, half-turn symmetry, dict round trip."""

import math

import numpy as np
import pytest

import layered_safety as ls
from layered_safety.errors import ConfigError

from conftest import TEST_DEVICE


def box_sd(q, a, b):
    """Exact signed distance to the box |x| <= a, |y| <= b (the textbook formula)."""
    d = np.abs(q) - np.array([a, b])
    outside = np.linalg.norm(np.maximum(d, 0.0), axis=1)
    inside = np.minimum(np.max(d, axis=1), 0.0)
    return outside + inside


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_box_and_circle_signed_distance(seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1, 1, (500, 2))
    np.testing.assert_allclose(ls.Footprint.box(0.7, 0.31).signed_distance(q), box_sd(q, 0.35, 0.155), atol=1e-12)
    np.testing.assert_allclose(ls.Footprint.box(0.7, 0.31, margin=0.05).signed_distance(q),
                               box_sd(q, 0.35, 0.155) - 0.05, atol=1e-12)
    np.testing.assert_allclose(ls.Footprint.circle(0.2).signed_distance(q), np.linalg.norm(q, axis=1) - 0.2)
    np.testing.assert_allclose(ls.Footprint.circle(0.0).signed_distance(q), np.linalg.norm(q, axis=1))


def test_ellipse_polygon_contains_the_ellipse_and_is_tight():
    fp = ls.Footprint.ellipse(0.6, 0.3)
    t = np.linspace(0, 2 * math.pi, 2000)
    on = np.stack([0.3 * np.cos(t), 0.15 * np.sin(t)], axis=1)
    sd = fp.signed_distance(on)
    assert np.all(sd <= 1e-12)
    assert sd.min() > -0.3 * (1 / math.cos(math.pi / 32) - 1) - 1e-9


def test_polygon_orientation_and_symmetry():
    cw = [(0.2, 0.1), (0.2, -0.1), (-0.2, -0.1), (-0.2, 0.1)]
    fp = ls.Footprint.polygon(cw)
    assert fp.signed_distance([[0.0, 0.0]])[0] == pytest.approx(-0.1)
    assert fp.symmetric_half_turn
    assert ls.Footprint.circle(0.1).symmetric_half_turn and ls.Footprint.go2().symmetric_half_turn
    assert ls.Footprint.g1().symmetric_half_turn
    tri = ls.Footprint.polygon([(0.3, 0.0), (-0.1, 0.15), (-0.1, -0.15)])
    assert not tri.symmetric_half_turn
    psf = ls.PoissonSafetyFunction(ls.MapConfig(size_cells=(8, 8)), tri, ls.PoissonConfig(num_theta=4), device=TEST_DEVICE)
    assert psf.period == pytest.approx(2 * math.pi)


def test_rotated_vertices():
    fp = ls.Footprint.box(0.4, 0.2)
    r = fp.rotated_vertices(math.pi / 2)
    np.testing.assert_allclose(r, fp.vertex_array[:, ::-1] * [-1, 1], atol=1e-12)


def test_from_dict_round_trip():
    for d in ({"type": "box", "length": 0.7, "width": 0.31, "margin": 0.02}, {"type": "circle", "radius": 0.2},
              {"type": "ellipse", "length": 0.4, "width": 0.3}, {"type": "go2"}, {"type": "g1", "margin": 0.05},
              {"type": "polygon", "vertices": [[0.3, 0.0], [-0.1, 0.2], [-0.1, -0.2]]}):
        fp = ls.Footprint.from_dict(d)
        back = ls.Footprint.from_dict(fp.to_dict())
        q = np.random.default_rng(0).uniform(-0.5, 0.5, (100, 2))
        np.testing.assert_allclose(back.signed_distance(q), fp.signed_distance(q), atol=1e-12)
    assert ls.Footprint.go2().circumradius == pytest.approx(math.hypot(0.35, 0.155))


@pytest.mark.parametrize("bad", [
    lambda: ls.Footprint.box(0.0, 0.3), lambda: ls.Footprint.box(0.3, np.nan), lambda: ls.Footprint.circle(-1.0),
    lambda: ls.Footprint.box(0.3, 0.2, margin=-0.1), lambda: ls.Footprint.polygon([(1, 1), (2, 1), (2, 2)]),
    lambda: ls.Footprint.polygon([(0, 0), (1, 0), (2, 0)]), lambda: ls.Footprint.from_dict({"type": "hexagon"}),
    lambda: ls.Footprint.from_dict({"type": "box", "length": 0.3}),
    lambda: ls.Footprint.from_dict({"type": "circle", "radius": 0.1, "colour": "red"}),
    lambda: ls.Footprint.ellipse(0.3, 0.2, sides=2)])
def test_bad_footprints(bad):
    with pytest.raises(ConfigError):
        bad()
