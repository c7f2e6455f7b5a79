"""PerceptionPipeline against the stages run one after the other by independent instances.

The reference is the plain sequence: an OccupancyMapper and a PoissonSafetyFunction of their own (no
pipeline, no shared graph), fed the same frames. On CUDA the pipeline runs every frame as one captured
graph, so these tests check that the graph computes the same maps and fields, that clouds of different
sizes replay the same graph, and that bad frames leave both stages untouched.
"""

import numpy as np
import pytest
import warp as wp

from layered_safety import (Footprint, MapConfig, OccupancyMapper, PoissonConfig, PoissonSafetyFunction,
                            TimestampError)
from layered_safety.errors import PointCloudError
from layered_safety.pipeline import PerceptionPipeline
from layered_safety.synthetic import Cylinder, ScanPattern, Scene, Sphere, scan

from conftest import TEST_DEVICE

# A small grid keeps the CPU solves quick; 0.1 m cells make a 4.8 m window like the default map's.
MAP = MapConfig(size_cells=(48, 40), resolution=0.1)
PSF = PoissonConfig(num_theta=4, tolerance=1e-8)
FOOT = Footprint.box(0.4, 0.2)
SEEDS = [0, 1, 2]


def _frames(seed: int, count: int, sizes=None):
    """Scans of a scene with a moving ball while the sensor drives and turns (the window rolls)."""
    rng = np.random.default_rng(seed)
    posts = (Cylinder((1.1, 0.5), 0.15, 1.0), Cylinder((-0.8, -1.0), 0.2, 1.0), Cylinder((0.3, -1.4), 0.1, 1.0))
    out = []
    for k in range(count):
        t = 0.1 * (k + 1)
        pose = (0.07 * k, -0.05 * k, 0.3, 0.05 * k * (seed + 1))
        ball = Sphere((-1.2 + t, 0.9, 0.12), 0.12)
        pts = scan(Scene(spheres=(ball,), cylinders=posts), pose[:3], pose[3],
                   ScanPattern(num_azimuth=180, num_elevation=16), rng=rng)
        if sizes is not None:  # clouds of different sizes (with repeats when a scan returned fewer points)
            pts = pts[rng.choice(len(pts), sizes[k % len(sizes)], replace=sizes[k % len(sizes)] > len(pts))]
        out.append((pts, pose, t))
    return out


def _reference(device, frames, nworld=1):
    mapper = OccupancyMapper(MAP, device=device, use_graph=False)
    psf = PoissonSafetyFunction(MAP, FOOT, PSF, device=device, use_graph=False)
    out = []
    for pts, pose, t in frames:
        m = mapper.update(pts, pose, t)
        f = psf.update(m)
        out.append((m.occupancy.numpy().copy(), m.confidence.numpy().copy(), m.origin, f.values.numpy().copy(),
                    f.dhdt_grid.numpy().copy(), f.diagnostics.converged))
    return out


def _check_frame(m, f, ref):
    occ, conf, origin, h, dhdt, conv = ref
    np.testing.assert_array_equal(m.occupancy.numpy(), occ)
    np.testing.assert_allclose(m.confidence.numpy(), conf, rtol=1e-6, atol=1e-7)
    assert m.origin == origin and f.origin == origin
    assert f.converged and conv
    scale = max(np.abs(h).max(), 1e-9)
    # Both solves stop at the same relative residual, not at the same iterate: compare to well within it.
    np.testing.assert_allclose(f.values.numpy(), h, rtol=0, atol=1e-5 * scale)
    np.testing.assert_allclose(f.dhdt_grid.numpy(), dhdt, rtol=0, atol=1e-3 * max(np.abs(dhdt).max(), scale))


@pytest.mark.parametrize("seed", SEEDS)
def test_pipeline_matches_the_stages_run_separately(device, seed):
    frames = _frames(seed, 5)
    ref = _reference(device, frames)
    pipe = PerceptionPipeline(MAP, FOOT, PSF, device=device)
    assert pipe.use_graph == wp.get_device(device).is_cuda
    for (pts, pose, t), r in zip(frames, ref):
        m, f = pipe.update(pts, pose, t)
        assert m.t == t and f.t == t
        _check_frame(m, f, r)
    # The obstacles are in the map and h is negative inside the lifted obstacles, positive in free space.
    assert np.any(m.occupancy.numpy() > 0.5)
    h = f.values.numpy()
    assert h.max() > 0 and h.min() < 0


def test_clouds_of_any_size_replay_the_same_graphs(device):
    # Up to the point buffer's capacity (1024 to start with) every cloud size replays the graphs already
    # captured (one per buffer parity and cold/warm solve); a larger cloud grows the buffer and is captured
    # anew (the last frame); the results stay exact throughout.
    sizes = [37, 900, 250, 1024, 1, 640, 1500]
    frames = _frames(7, 7, sizes=sizes)
    ref = _reference(device, frames)
    pipe = PerceptionPipeline(MAP, FOOT, PSF, device=device)
    seen = []
    for (pts, pose, t), r in zip(frames, ref):
        assert len(pts) in sizes
        m, f = pipe.update(pts, pose, t)
        _check_frame(m, f, r)
        assert m.num_points == len(pts)
        seen.append(dict(pipe._graphs))
    if pipe.use_graph:
        # Frame 0 is a cold solve on parity 0, then warm solves alternate parities: three graphs, no more.
        assert [len(g) for g in seen[:-1]] == [1, 2, 3, 3, 3, 3]
        assert all(seen[i][k] is seen[-2][k] for i in range(2, 6) for k in seen[i])  # replayed, not recaptured
        assert pipe.mapper._capacity == 2048 and pipe._graph_capacity == 2048
        assert len(seen[-1]) == 1 and not any(g is seen[-2].get(k) for k, g in seen[-1].items())


def test_batch_of_worlds_equals_single_worlds(device):
    fa, fb = _frames(1, 4), _frames(2, 4)
    ra, rb = _reference(device, fa), _reference(device, fb)
    pipe = PerceptionPipeline(MAP, FOOT, PSF, device=device, nworld=2)
    for (a, b, ref_a, ref_b) in zip(fa, fb, ra, rb):
        maps, fields = pipe.update_batch([a[0], b[0]], [a[1], b[1]], a[2])
        _check_frame(maps[0], fields[0], ref_a)
        _check_frame(maps[1], fields[1], ref_b)


def test_bad_frames_leave_both_stages_as_they_were(device):
    frames = _frames(3, 2)
    pipe = PerceptionPipeline(MAP, FOOT, PSF, device=device)
    m, f = pipe.update(*frames[0])
    occ, h = m.occupancy.numpy().copy(), f.values.numpy().copy()
    pts, pose, t = frames[1]
    for bad in (dict(t=t - 1.0), dict(t=frames[0][2]), dict(t=float("nan"))):
        with pytest.raises(TimestampError):
            pipe.update(pts, pose, **bad)
    with pytest.raises(PointCloudError):
        pipe.update(pts[:, :2], pose, t)
    np.testing.assert_array_equal(pipe.occupancy_batch.numpy()[0], occ)
    np.testing.assert_array_equal(pipe.poisson._u.numpy()[0], h)
    # The next good frame is processed as if the bad ones never came.
    ref = _reference(device, frames)
    m, f = pipe.update(pts, pose, t)
    _check_frame(m, f, ref[1])


def test_an_unconverged_solve_says_so(device):
    frames = _frames(4, 1)
    cfg = PoissonConfig(num_theta=4, tolerance=1e-12, max_sweeps=2, solver="sor", check_every=1)
    pipe = PerceptionPipeline(MAP, FOOT, cfg, device=device)
    m, f = pipe.update(*frames[0])
    assert not f.converged
    assert f.diagnostics.residual > 1e-12
    assert f.diagnostics.sweeps <= 2


# ---------------------------------------------------------------- the benchmark harness (layered-safety bench)
def test_bench_clouds_have_exactly_the_requested_size():
    from layered_safety.bench import bench_clouds

    for n in (1, 777, 5000):
        clouds = bench_clouds(n, 2, seed=n)
        assert [c.shape for c in clouds] == [(n, 3), (n, 3)]
        assert all(c.dtype == np.float32 and np.all(np.isfinite(c)) for c in clouds)
        assert not np.array_equal(clouds[0], clouds[1])  # a fresh scan every frame


@wp.kernel
def _add_one(a: wp.array(dtype=int)):
    a[wp.tid()] += 1


def test_timed_launches_counts_every_launch_and_replays_each_in_a_graph(device):
    """``timed_launches``: every launch is counted and timed; with ``replay`` = R on CUDA each launch runs once as
    it comes and then 2 R times more (R to warm the graph up, R timed), which the counter shows exactly."""
    from layered_safety.bench import timed_launches

    repeats = 3 if wp.get_device(device).is_cuda else 0
    a = wp.zeros(5, dtype=int, device=device)
    with timed_launches(device, lambda kernel, kwargs: "add", replay=repeats) as (ms, count):
        for _ in range(2):
            wp.launch(_add_one, dim=5, inputs=[a], device=device)
    assert count == {"add": 2} and ms["add"] > 0.0
    np.testing.assert_array_equal(a.numpy(), 2 + 2 * 2 * repeats)
    # before_replay runs before each of the two replays of each launch (none without replays), outside the graph.
    calls = []
    with timed_launches(device, lambda kernel, kwargs: "add", replay=repeats,
                        before_replay=lambda: (calls.append(1), a.zero_())) as (ms, count):
        wp.launch(_add_one, dim=5, inputs=[a], device=device)
    assert len(calls) == (2 if repeats else 0)
    np.testing.assert_array_equal(a.numpy(), repeats if repeats else 2 + 2 * 2 * repeats + 1)


def test_stage_profile_puts_every_launch_of_a_frame_in_a_stage(device):
    from layered_safety.bench import profile_stages

    rec = profile_stages(device, 48, 40, 2, 3000, frames=1, replay=2, bandwidth=1e11)
    stages = ("mapping", "lifting", "forcing", "solve", "derivatives")
    assert set(rec["stage_device_ms"]) == set(stages) and set(rec["launches_per_frame"]) == set(stages)
    assert all(rec["stage_device_ms"][s] > 0.0 and rec["launches_per_frame"][s] > 0 for s in stages)
    assert rec["timing"] == ("graph replay x2" if wp.get_device(device).is_cuda else "events per launch")
    assert all(rec["times_floor"][s] == rec["stage_device_ms"][s] / rec["floor_ms"][s] for s in stages)
    assert rec["cycles"] >= 1


def test_stage_profile_names_the_stage_of_every_kernel_of_a_frame():
    """Every kernel of the kernels modules (but the field's query, which no frame launches) and of their kernel
    factories has a stage in the profile's table, none by default, and these by hand: the coarse levels' phi and
    arms are the lifting's work (its floor counts their bytes), whichever form builds them (the per-level kernels
    or CUDA's coarse tiles, which only CUDA launches, so a frame profiled on the CPU never sees them), the region
    statistics' reduction the forcing's, the footprint table the lifting's; a kernel the table does not name is an
    error, not a default stage."""
    from layered_safety.bench import _stage_of
    from layered_safety.kernels import field as kf, lifting as kl, mapping as km, poisson as kp

    kernels = {name: obj for mod in (kp, kl, km, kf) for name, obj in vars(mod).items()
               if isinstance(obj, wp.Kernel) and obj is not kf.query}
    assert len(kernels) > 50
    stages = {name: _stage_of(k.key) for name, k in kernels.items()}
    factories = [kp.coarse_tiles_kernel(levels) for levels in (1, 2, 3)]
    factories += [kp.slice_vcycle_kernel(30, 30, 2, 256, True, True), kp.grid_vcycle_kernel(8, 8, 2, 256),
                  kp.tile_smoother_kernel(1), kp.packed_tile_kernel(1, 32), km.update_cells_tiled_kernel(3)]
    assert [_stage_of(k.key) for k in factories] == ["lifting"] * 3 + ["solve"] * 4 + ["mapping"]
    expected = {"coarsen_clearance": "lifting", "sign_bits": "lifting", "coarse_arms_tiled": "lifting",
                "footprint_table": "lifting", "reduce_region_stats": "forcing", "measure_regions_cells": "forcing",
                "check_convergence": "solve", "reduce_check_convergence": "solve", "residual_norms_cells": "solve",
                "update_cells_stamped": "mapping", "time_derivative": "derivatives", "derivatives": "derivatives"}
    assert {name: stages[name] for name in expected} == expected
    assert set(stages.values()) == {"mapping", "lifting", "forcing", "solve", "derivatives"}
    with pytest.raises(ValueError, match="no stage"):
        _stage_of(kf.query.key)


def test_the_derivatives_floor_counts_the_bytes_the_frame_writes():
    """``stage_bytes``' derivatives: dh/dt reads h, h_prev and dh/dt_prev and writes dh/dt (4 float64), the packed
    derivatives read h and dh/dt (2 float64) and write one record a cell of the solver's own field array (8 float32:
    32 B, which the floor had counted as 64)."""
    from layered_safety.bench import stage_bytes

    psf = PoissonSafetyFunction(MapConfig(size_cells=(16, 12)), Footprint.circle(0.0), PoissonConfig(num_theta=2),
                                device=TEST_DEVICE)
    record = wp.types.type_size_in_bytes(psf._field.dtype)
    assert record == 32 and psf._field.shape[-3:] == (2, 12, 16)
    assert stage_bytes(16, 12, 2, 100, 4, 2)["derivatives"] == (4 * 8 + 2 * 8 + record) * 16 * 12 * 2


def test_the_solve_floor_counts_the_coarse_levels_own_sweeps():
    """``poisson_bytes``' passes at minimal traffic, counted by hand for 2 V-cycles of V(1,1) on a 10 x 8 x 3 grid:
    28 B a cell a sweep, 76 B a cell a V-cycle for its residual, restriction, prolongation and norm, a third of
    that again for the coarse levels, whose own sweeps count where they smooth otherwise (V(2,2): 8 sweeps)."""
    from types import SimpleNamespace

    from layered_safety.bench import coarse_sweeps_of, poisson_bytes

    cells, once = 10 * 8 * 3, 4 * 10 * 8 + 12 * 10 * 8 * 3
    same = poisson_bytes(10, 8, 3, 4, 2)
    assert same == {"once": once, "algorithm": int(cells * (28 * 4 + 76 * 2) * 4 / 3 + once)}
    assert poisson_bytes(10, 8, 3, 4, 2, coarse_sweeps=4) == same
    assert coarse_sweeps_of(SimpleNamespace(coarse_pre_smooth=2, coarse_post_smooth=2), 2) == 8
    more = poisson_bytes(10, 8, 3, 4, 2, coarse_sweeps=8)["algorithm"]
    assert more == int(cells * ((28 * 4 + 76 * 2) + (28 * 8 + 76 * 2) / 3) + once)
    assert poisson_bytes(10, 8, 3, 0, 0) == {"once": once, "algorithm": once}


def test_bench_pipeline_times_the_graphs_of_its_own_frames(device, monkeypatch):
    """On CUDA ``graph`` / ``cold_graph`` are the device times of the timed frames themselves (one per frame,
    each inside that frame's wall time), not replays of one captured frame, which would solve a converged field
    again; every graph they replay (both buffer parities, warm and cold) is captured in the warm-up, so no timed
    frame includes a capture. The CPU has no graph and reports none."""
    from layered_safety import bench

    captured = []
    timer = bench.frame_graph_timer

    def spy(pipe):
        captured.append(set(pipe._graphs))
        return timer(pipe)

    monkeypatch.setattr(bench, "frame_graph_timer", spy)
    rec = bench.bench_pipeline(device, 48, 40, 2, 3000, frames=4, warmup=1, bandwidth=1e11)
    if not wp.get_device(device).is_cuda:
        assert "graph" not in rec and "stages" not in rec and captured == []
        return
    assert captured == [{(0, False), (1, False), (0, True), (1, True)}]
    assert rec["graph"]["n"] == rec["wall"]["n"] == 4 and rec["cold_graph"]["n"] == rec["cold_wall"]["n"] == 3
    assert 0.0 < rec["graph"]["median_ms"] <= rec["wall"]["median_ms"]
    assert 0.0 < rec["cold_graph"]["median_ms"] <= rec["cold_wall"]["median_ms"]
    assert rec["stages"]["poisson"]["median_ms"] == pytest.approx(
        rec["graph"]["median_ms"] - rec["stages"]["mapping"]["median_ms"])


def test_bench_skips_the_cpu_baselines_where_warp_cannot_build_cpu_kernels(monkeypatch):
    """Where Warp has no CPU compiler (the GPU machine's build) the Poisson baselines are skipped with the reason,
    and the other results are kept (they used to be lost with an exception at the end of the run)."""
    from layered_safety import bench

    reason = "RuntimeError: no CPU compiler (test)"
    monkeypatch.setattr(bench, "cpu_kernels_unavailable", lambda: reason)
    lines = []
    out = bench.run_all(devices=["cpu"], sizes=[(48, 40, 2)], points=[3000], mapping=False, solvers=(),
                        log=lines.append)
    assert out["records"] == [] and out["skipped"] == [{"stage": "poisson-baselines", "reason": reason}]
    assert any("skipped" in line and reason in line for line in lines)


@pytest.mark.cpu_only("the bench's Poisson baselines solve on the CPU device; --cpu-threads is a CPU feature")
def test_bench_cli_on_a_small_grid_and_its_poisson_reference(tmp_path):
    """``layered-safety bench`` end to end on the CPU; the scipy reference it times must be the solver's own
    discrete system, so spsolve's solution has to agree with the solver's to well within its tolerance."""
    import json

    from layered_safety.cli import main

    out = tmp_path / "bench.json"
    assert main(["bench", "--device", "cpu", "--sizes", "48x40x2", "--points", "3000", "--frames", "20",
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    stages = [r["stage"] for r in data["records"]]
    assert stages == ["mapping", "pipeline", "poisson-baselines"]
    pipe = data["records"][1]
    assert pipe["converged_all"] and pipe["cold_converged"]
    assert 0 < pipe["wall"]["median_ms"] <= pipe["wall"]["p99_ms"]
    assert data["records"][2]["spsolve_vs_ours_rel"] < 1e-4
    assert data["runs"][0]["device"].startswith("CPU")
    assert pipe["cpu_threads"] == 1
    assert main(["bench", "--device", "cpu", "--sizes", "48x40x2", "--points", "3000", "--frames", "10",
                 "--no-baselines", "--cpu-threads", "2", "--json", str(out)]) == 0
    threaded = json.loads(out.read_text())["records"][1]
    assert threaded["cpu_threads"] == 2 and threaded["converged_all"]
    with pytest.raises(SystemExit):
        main(["bench", "--device", "cpu", "--cpu-threads", "0"])
    for bad in (["--sizes", "120,256"], ["--sizes", "48x40"], ["--sizes", "48x0x2"], ["--points", "many"],
                ["--points", "0"]):  # a usage error (exit status 2), not a traceback
        with pytest.raises(SystemExit) as err:
            main(["bench", "--device", "cpu", *bad])
        assert err.value.code == 2


def test_held_frames_keep_the_field_and_its_age():
    """Empty clouds (a sensor drop-out) neither refresh the field's time nor re-solve it."""
    pipe = PerceptionPipeline(MapConfig(size_cells=(40, 40), resolution=0.05), Footprint.circle(0.1),
                              PoissonConfig(num_theta=4), device=TEST_DEVICE)
    rng = np.random.default_rng(3)
    pts = scan(Scene(cylinders=(Cylinder((0.5, 0.2), 0.1, 1.0),)), (0, 0, 0.3), 0.0, rng=rng)
    for k in range(3):
        m, f = pipe.update(pts, (0, 0, 0.3, 0), 0.1 * (k + 1))
    h = f.values.numpy().copy()
    m2, f2 = pipe.update(np.zeros((0, 3)), (0, 0, 0.3, 0), 1.0)
    assert m2.held and m2.t == pytest.approx(0.3) and f2 is f and f2.t == pytest.approx(0.3)
    np.testing.assert_array_equal(f2.values.numpy(), h)
    # A rejected frame (time not past the last integrated one) changes neither stage.
    g = pipe.mapper.confidence_batch.numpy().copy()
    with pytest.raises(TimestampError):
        pipe.update(pts, (0, 0, 0.3, 0), 0.2)
    np.testing.assert_array_equal(pipe.mapper.confidence_batch.numpy(), g)
    m3, f3 = pipe.update(pts, (0, 0, 0.3, 0), 1.1)
    assert not m3.held and f3.t == pytest.approx(1.1)


def test_a_frame_rejected_after_the_mapper_ran_leaves_no_trace(device):
    """The pipeline stages the mapper first and commits it last; a frame whose mapping kernels ran but that is
    not committed (a later stage refused it) must not change the next frame's point map or confidence."""
    frames = _frames(5, 3)
    clean = OccupancyMapper(MAP, device=device, use_graph=False)
    dirty = OccupancyMapper(MAP, device=device, use_graph=False)
    pts, pose, t = frames[0]
    clean.update(pts, pose, t)
    dirty.update(pts, pose, t)
    other = frames[2][0] + np.float32(0.3)  # a different cloud, run but never committed
    dirty._prepare([other], [frames[1][1]], frames[1][2])
    dirty._run()
    pts, pose, t = frames[1]
    a, b = clean.update(pts, pose, t), dirty.update(pts, pose, t)
    np.testing.assert_array_equal(b.point_map.numpy(), a.point_map.numpy())
    np.testing.assert_array_equal(b.confidence.numpy(), a.confidence.numpy())
    np.testing.assert_array_equal(b.occupancy.numpy(), a.occupancy.numpy())


def _cross_device_check(device_under_test: str, reference: str = "cpu"):
    """The pipeline on ``device_under_test`` against the stages on ``reference``: the map within a few cells
    (float32 transforms may put a point on the other side of a cell edge), and the field, solved again on
    ``reference`` from the pipeline's own map, to well within the solver's tolerance."""
    frames = _frames(11, 4)
    pipe = PerceptionPipeline(MAP, FOOT, PSF, device=device_under_test)
    mapper = OccupancyMapper(MAP, device=reference)
    psf = PoissonSafetyFunction(MAP, FOOT, PSF, device=reference)
    for pts, pose, t in frames:
        m, f = pipe.update(pts, pose, t)
        m_ref = mapper.update(pts, pose, t)
        differ = np.count_nonzero(m.occupancy.numpy() != m_ref.occupancy.numpy())
        assert differ <= 0.002 * m_ref.occupancy.numpy().size
        f_ref = psf.update_batch(m.occupancy.numpy()[None], [m.origin_cells], t)[0]
        assert f.converged and f_ref.converged
        h, h_ref = f.values.numpy(), f_ref.values.numpy()
        np.testing.assert_allclose(h, h_ref, rtol=0, atol=1e-5 * np.abs(h_ref).max())


@pytest.mark.cpu_only("compares CUDA with the CPU device")
@pytest.mark.skipif(not (wp.is_cuda_available() and wp.is_cpu_available()),
                    reason="needs CUDA and Warp's CPU backend in the same process")
def test_cuda_pipeline_matches_the_cpu_stages():
    _cross_device_check("cuda:0")


def test_cross_device_check_itself_on_one_device():
    # The same comparison with the test device on both sides, so that the check is exercised wherever the tests run.
    _cross_device_check(TEST_DEVICE, reference=TEST_DEVICE)


@pytest.mark.parametrize("seed", SEEDS[:2])
def test_the_fused_frame_sequence_matches_the_stages(device, seed):
    """The bookkeeping of the graph path (mapper staged first and committed last, the solver reading this
    parity's M_hat, launches over the whole point capacity, cold then warm solves) run as the same fused
    sequence uncaptured, so that it is checked on the CPU too."""
    frames = _frames(seed, 5, sizes=[300, 1500, 40, 900, 1200])
    ref = _reference(device, frames)
    pipe = PerceptionPipeline(MAP, FOOT, PSF, device=device, use_graph=False)
    pipe._fused = True
    pipe.mapper._captured_by_owner = True
    for (pts, pose, t), r in zip(frames, ref):
        m, f = pipe.update(pts, pose, t)
        _check_frame(m, f, r)
    assert pipe.mapper._launch_points == pipe.mapper._capacity == 2048
