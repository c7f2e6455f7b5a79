"""Every shipped scenario runs briefly: physics and sensing sanity with a nominal (pass-through) filter, and the
layered filter in the loop for a short stretch; evaluation outputs (table, plot, results.json) and the CLI."""

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from layered_safety.sim import evaluate as ev
from layered_safety.sim.scenario import load_scenario, load_sim_config
from layered_safety.sim.trial import Trial

from conftest import TEST_DEVICE


class NominalFilter:
    def __init__(self):
        self.clouds = []

    def update_perception(self, points, sensor_pose, t, robot_pose=None):
        self.clouds.append((np.asarray(sensor_pose), np.asarray(points, dtype=np.float64)))

    def command(self, pose, mu_des_body, t):
        return SimpleNamespace(command=np.asarray(mu_des_body, dtype=np.float64), h=math.nan, certified=False,
                               timings={})


@pytest.mark.parametrize("name", ["one-ball-slow", "one-ball-fast", "two-ball", "three-ball", "humanoid", "walk"])
def test_each_scenario_runs_briefly(name):
    sc = load_scenario(name)
    sim = load_sim_config(sc.platform)
    filt = NominalFilter()
    trial = Trial(sc, "none", seed=1, trial_index=0, safety_filter=filt, sim_config=sim)
    for _ in range(100):  # 1 s
        snap = trial.step()
    log = trial.log()
    # The robot follows its nominal command (standing, or walking at vx for the walk scenario), lagging by tau.
    tau = sim.tracking.tau_linear
    vx = sc.nominal_command[0]
    expected_x = vx * (1.0 - tau * (1.0 - math.exp(-1.0 / tau)))
    assert snap.pose[0] == pytest.approx(expected_x, abs=0.01)
    assert abs(snap.pose[1]) < 1e-6
    # Obstacles move along their straight lines (balls roll freely, pedestrians walk).
    obs = sc.randomize(1, 0)
    for k, ob in enumerate(obs):
        np.testing.assert_allclose(snap.obstacles[k, :2], ob.center_at(snap.t), atol=0.02)
    # Every obstacle within 4 m of the sensor shows up in the cloud of the last frame.
    tf, pts = filt.clouds[-1]
    world = pts @ tf[:3, :3].T + tf[:3, 3]
    assert np.any(np.abs(world[:, 2]) < 0.02)  # floor hits are kept
    for k, ob in enumerate(obs):
        c = ob.center_at(log.t[-1] - 0.0)
        if np.hypot(*(c - snap.pose[:2])) < 4.0:
            d = np.hypot(world[:, 0] - c[0], world[:, 1] - c[1])
            assert np.sum(d < ob.radius + 0.1) >= 3, f"obstacle {k} not seen"


def test_layered_filter_in_the_loop_briefly():
    sc = load_scenario("one-ball-slow")
    trial = Trial(sc, "multistage", seed=0, trial_index=0, device=TEST_DEVICE)
    snaps = [trial.step() for _ in range(25)]  # 0.25 s: three LiDAR frames
    assert sum(s.new_scan for s in snaps) == 3
    assert all(np.isfinite(s.safe.h) for s in snaps)
    assert all(s.safe.certified for s in snaps)
    lim = trial.filter.config.limits
    assert all(lim.contains(s.command) for s in snaps)
    assert not snaps[-1].contact


def _fake_rows(rng, n, opt, rob, fail_every=0):
    rows = []
    for k in range(n):
        ok = not (fail_every and k % fail_every == 0)
        rows.append({"trial": k, "success": ok, "optimality": float(opt + 0.02 * rng.normal()),
                     "robustness": float(rob + 0.05 * rng.normal()) if ok else -0.05})
    return rows


def test_summary_table_and_plot(tmp_path):
    rng = np.random.default_rng(0)
    per_mode = {"predictive": _fake_rows(rng, 12, 0.15, 0.3), "realtime": _fake_rows(rng, 12, 0.07, 0.6, 4),
                "multistage": _fake_rows(rng, 12, 0.11, 0.65)}
    summ = ev.summarise(per_mode)
    assert summ["realtime"]["success_rate"] == pytest.approx(9 / 12)
    opt = np.array([r["optimality"] for r in per_mode["realtime"] if r["success"]])
    m, lo, hi = ev.metrics.t_interval(opt)
    assert summ["realtime"]["optimality"] == {"mean": m, "ci_low": lo, "ci_high": hi}
    res = {"scenario": "x", "trials": 12, "seed": 0, "modes": summ}
    table = ev.table_markdown([res])
    row = table.strip().splitlines()[-1].split(" | ")
    # predictive has the highest optimality lower bound; multistage the highest robustness bound and success.
    assert row[1].startswith("**") and not row[5].startswith("**") and row[10].startswith("**")
    assert row[11] == "**100**" and row[3] == "**100**" and row[7] == "75"
    ev.pareto_plot(res, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 1000
    json.dumps(ev._jsonable(res))


def test_eval_cli_and_determinism(tmp_path):
    from layered_safety.cli import main

    scen = tmp_path / "tiny.toml"
    scen.write_text('name = "tiny"\nplatform = "go2"\nduration = 0.15\n[[obstacles]]\nkind = "ball"\nspeed = 1.0\n'
                    'heading_deg = 90.0\narrival = 0.5\noffset_jitter = 0.1\n')
    outs = []
    for k in range(2):
        out = tmp_path / f"out{k}"
        assert main(["eval", "--scenario-file", str(scen), "--modes", "realtime", "--trials", "2", "--seed", "3",
                     "--out", str(out), "--device", TEST_DEVICE]) == 0
        outs.append(json.loads((out / "results.json").read_text()))
    assert outs[0] == outs[1]
    res = outs[0]
    assert res["scenario"] == "tiny" and res["trials"] == 2 and res["seed"] == 3
    mode = res["modes"]["realtime"]
    assert set(mode) >= {"success_rate", "optimality", "robustness", "welfare", "per_trial"}
    assert set(mode["robustness"]) == {"mean", "ci_low", "ci_high"}
    assert [r["trial"] for r in mode["per_trial"]] == [0, 1]
    assert (tmp_path / "out0" / "table.md").read_text().startswith("| Scenario |")
    assert main(["eval", "--scenario", "one-ball-slow", "--scenario-file", str(scen)]) == 2
    assert main(["eval", "--scenario", "no-such-thing", "--trials", "1", "--out", str(tmp_path / "x")]) == 2
    assert main(["eval", "--scenario-file", str(scen), "--modes", "bogus", "--trials", "1", "--out", str(tmp_path / "y")]) == 2
