"""``layered-safety bench``: latency of the perception stages on the CPU and on CUDA, against baselines and
the memory-bandwidth floor.

For each problem size (cells nx x ny, orientation slices K) and cloud size N it measures

* per stage (mapping, lifting + Poisson solve + derivatives, as the Poisson stage exposes them) and end to
  end (one :class:`~layered_safety.pipeline.PerceptionPipeline` update, host wall time including the
  point upload and a device synchronisation), median and 99th percentile over many frames;
* on CUDA, the device time of each stage's captured graph (CUDA events) and the fraction of its
  memory-bandwidth floor: the bytes the stage must move divided by a device-to-device copy bandwidth
  measured in the same run;
* for the Poisson stage, ``scipy.sparse.linalg.spsolve`` and pyamg (where installed) on the same discrete
  system, on the CPU.

Warm-up frames (kernel compilation, graph capture) are excluded from the statistics and reported on their own.
Results are printed as a table and written as JSON; every record names the device it ran on.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import math
import platform
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

SIZES = ((120, 120, 18), (256, 256, 32), (512, 512, 64))
"""(nx, ny, K) of the issue's three problem sizes."""
POINT_COUNTS = (20_000, 200_000)


# ------------------------------------------------------------------------------------------- inputs
def bench_scene():
    """A scene with posts and balls around the sensor, as seen by a Mid-360-like LiDAR."""
    from .synthetic import Cylinder, Scene, Sphere

    angles = np.linspace(0.0, 2.0 * np.pi, 9)[:-1]
    posts = tuple(Cylinder((r * np.cos(a), r * np.sin(a)), 0.10 + 0.02 * i, 1.2)
                  for i, (a, r) in enumerate(zip(angles, (1.0, 1.6, 2.3, 3.1, 1.3, 2.0, 2.8, 3.6))))
    balls = (Sphere((0.8, -0.7, 0.105), 0.105), Sphere((-1.2, 0.9, 0.2), 0.2))
    return Scene(spheres=balls, cylinders=posts)


def bench_clouds(num_points: int, num_frames: int, seed: int = 0) -> list[np.ndarray]:
    """``num_frames`` sensor-frame clouds of exactly ``num_points`` points each (float32, metres).

    Rays are cast at a density that returns more than ``num_points`` points, then ``num_points`` of the
    returns are drawn without replacement, so every frame has the requested size.
    """
    from .synthetic import ScanPattern, scan

    rng = np.random.default_rng(seed)
    scene = bench_scene()
    clouds = []
    rays = max(20_000, 6 * num_points)
    for _ in range(num_frames):
        while True:
            ne = 100
            na = int(math.ceil(rays / ne))
            pts = scan(scene, (0.0, 0.0, 0.30), 0.0, ScanPattern(num_azimuth=na, num_elevation=ne), rng=rng)
            if len(pts) >= num_points:
                break
            rays *= 2
        clouds.append(np.ascontiguousarray(pts[rng.choice(len(pts), num_points, replace=False)]))
    return clouds


def frame_pose(k: int) -> tuple[float, float, float, float]:
    """Sensor pose of frame k: the robot drives slowly forward and turns, so the window rolls now and then."""
    return (0.01 * k, 0.004 * k, 0.30, 0.002 * k)


# ------------------------------------------------------------------------------------------- statistics
def stats_ms(samples_s) -> dict:
    """Median, 99th percentile, min and count of samples given in seconds, reported in milliseconds."""
    a = np.asarray(samples_s, dtype=np.float64) * 1e3
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "min_ms": float(a.min()),
            "n": int(a.size)}


def device_name(device) -> str:
    """The card's name for CUDA devices, the processor for the CPU."""
    device = wp.get_device(device)
    if device.is_cuda:
        return str(device.name)
    return f"CPU ({platform.processor() or platform.machine()}, Warp CPU backend, 1 thread)"


def copy_bandwidth(device, nbytes: int = 1 << 30, reps: int = 20) -> float:
    """Device-to-device copy bandwidth in bytes/s, counting bytes read plus bytes written (CUDA only)."""
    device = wp.get_device(device)
    n = nbytes // 4
    a = wp.zeros(n, dtype=wp.float32, device=device)
    b = wp.zeros(n, dtype=wp.float32, device=device)
    wp.copy(b, a)
    wp.synchronize_device(device)
    start, end = wp.Event(device, enable_timing=True), wp.Event(device, enable_timing=True)
    times = []
    for _ in range(reps):
        device.stream.record_event(start)
        wp.copy(b, a)
        device.stream.record_event(end)
        wp.synchronize_event(end)
        times.append(wp.get_event_elapsed_time(start, end) * 1e-3)
    del a, b
    return 2.0 * n * 4 / float(np.median(times))


def time_graph(graph, device, reps: int) -> list[float]:
    """Device time of each of ``reps`` replays of a captured graph, seconds (CUDA events)."""
    device = wp.get_device(device)
    start, end = wp.Event(device, enable_timing=True), wp.Event(device, enable_timing=True)
    out = []
    for _ in range(reps):
        device.stream.record_event(start)
        wp.capture_launch(graph)
        device.stream.record_event(end)
        wp.synchronize_event(end)
        out.append(wp.get_event_elapsed_time(start, end) * 1e-3)
    return out


def frame_graph_timer(pipe):
    """From now on CUDA events bracket each replay of ``pipe``'s frame graph (a CUDA
    :class:`~layered_safety.pipeline.PerceptionPipeline`): returns a function giving the device time of the last
    frame's replay, seconds (valid once that frame has synchronised). The frames are the caller's own, each with
    its own cloud and warm start, unlike :func:`time_graph`'s replays of one captured frame. The events bracket the
    graph's launch only: a frame whose graph is captured first is timed without the capture."""
    device = pipe.device
    start, end = wp.Event(device, enable_timing=True), wp.Event(device, enable_timing=True)

    def timed_replay():
        graph = pipe._frame_graph()
        device.stream.record_event(start)
        wp.capture_launch(graph)
        device.stream.record_event(end)

    pipe._replay = timed_replay
    return lambda: wp.get_event_elapsed_time(start, end) * 1e-3


def capture(fn, device):
    """Capture the launches that ``fn()`` makes on ``device`` as a CUDA graph."""
    with wp.ScopedCapture(device=device, force_module_load=False) as cap:
        fn()
    return cap.graph


def mapping_bytes(num_points: int, nx: int, ny: int) -> int:
    """Bytes a mapping frame must move at least: read the cloud (12 B a point) and the previous Gamma and M_hat,
    write M0, M_bar, Gamma and M_hat (4 B a cell each)."""
    return 12 * num_points + 6 * 4 * nx * ny


# ------------------------------------------------------------------------------------------- mapping
@dataclass
class _Frames:
    clouds: list
    k: int = 0

    def next(self):
        c = self.clouds[self.k % len(self.clouds)]
        self.k += 1
        return c, frame_pose(self.k), 0.05 * self.k


def bench_mapping(device, nx: int, ny: int, num_points: int, frames: int = 200, warmup: int = 5,
                  clouds: list | None = None, bandwidth: float | None = None) -> dict:
    """Per-frame time of the whole mapping update (``OccupancyMapper.update``) at nx x ny cells, N points.

    Returns a record with ``update`` (host wall time of one update followed by a device synchronisation:
    validation, staging, upload and the kernels, i.e. the latency a caller sees), on CUDA also ``graph``
    (device time of the captured kernel graph alone, CUDA events) and ``pipelined`` (wall time per frame
    of back-to-back updates with one synchronisation at the end), and the bandwidth floor of the kernels.
    """
    from .config import MapConfig
    from .mapping import OccupancyMapper

    device = wp.get_device(device)
    clouds = clouds if clouds is not None else bench_clouds(num_points, 4)
    mapper = OccupancyMapper(MapConfig(size_cells=(nx, ny)), device=device)
    src = _Frames(clouds)
    t0 = time.perf_counter()
    for _ in range(warmup):
        mapper.update(*src.next())
    wp.synchronize_device(device)
    warm_s = time.perf_counter() - t0
    lat = []
    for _ in range(frames):
        c, pose, t = src.next()
        s = time.perf_counter()
        m = mapper.update(c, pose, t)
        wp.synchronize_device(device)
        lat.append(time.perf_counter() - s)
    rec = {"stage": "mapping", "device": device_name(device), "device_alias": str(device), "nx": nx, "ny": ny,
           "num_points": num_points, "kept_points": m.num_kept, "warmup_s": warm_s, "update": stats_ms(lat),
           "floor_bytes": mapping_bytes(num_points, nx, ny)}
    if device.is_cuda:
        s = time.perf_counter()
        for _ in range(frames):
            mapper.update(*src.next())
        wp.synchronize_device(device)
        rec["pipelined"] = {"per_frame_ms": (time.perf_counter() - s) * 1e3 / frames}
        graph = mapper._graphs[mapper._cur]
        if graph is None:
            mapper.update(*src.next())
            graph = mapper._graphs[mapper._cur]
        # Replays of one parity's graph: a frame integrated again and again, which is fine for timing.
        rec["graph"] = stats_ms(time_graph(graph, device, frames))
        if bandwidth:
            rec["copy_bandwidth_GBps"] = bandwidth * 1e-9
            rec["floor_ms"] = rec["floor_bytes"] / bandwidth * 1e3
            rec["floor_fraction"] = rec["floor_ms"] / rec["graph"]["median_ms"]
    return rec


# ------------------------------------------------------------------------------------------- tables
def format_table(records: list[dict]) -> str:
    """A plain-text table of records of :func:`bench_mapping` / :func:`bench_pipeline`."""
    rows = [("stage", "device", "grid", "points", "median ms", "p99 ms", "device median ms", "floor frac")]
    for r in records:
        grid = f"{r['nx']}x{r['ny']}" + (f"x{r['num_theta']}" if "num_theta" in r else "")
        main = r.get("update") or r.get("wall") or {}
        g = r.get("graph") or {}
        frac = r.get("floor_fraction")
        if r["stage"] == "profile":
            main = {"median_ms": sum(r["stage_device_ms"].values()), "p99_ms": float("nan")}
            frac = {k: v for k, v in (r.get("floor_fraction") or {}).items() if v is not None}
        if isinstance(frac, dict):
            frac = " ".join(f"{k[:3]}{k[-4:] if k.startswith('poisson') else ''}={v:.2f}" for k, v in frac.items())
        elif frac is not None:
            frac = f"{frac:.3f}"
        if r["stage"] == "poisson-baselines":
            main = {"median_ms": r["spsolve_ms"], "p99_ms": float("nan")}
        rows.append((r["stage"] + (f"[{r['solver']}]" if "solver" in r else ""), r["device"][:28], grid,
                     str(r.get("num_points", "")), f"{main.get('median_ms', float('nan')):.4f}",
                     f"{main.get('p99_ms', float('nan')):.4f}", f"{g['median_ms']:.4f}" if g else "-", frac or "-"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def run_header(device) -> dict:
    return {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "warp": wp.__version__, "device": device_name(device), "python": platform.python_version()}


def write_json(path: str, payload: dict) -> None:
    with open(path, "w") as f:
        json.dump(payload, f, indent=1)


# ------------------------------------------------------------------------------------------- pipeline
def poisson_bytes(nx: int, ny: int, num_theta: int, sweeps: int, cycles: int, coarse_sweeps: int | None = None) -> dict:
    """Bytes the Poisson stage must move, two ways (float32 phi, float64 h, b, r; per cell and slice):

    * ``once``: write the lifted clearance (4 B) and h (8 B) once, read M_hat once: no iterative solver can
      beat this, and none comes close;
    * ``algorithm``: the passes this solver makes, each at its minimal traffic: a smoothing sweep reads phi,
      b, h and writes h (28 B); a V-cycle adds a residual (28 B), a restriction (10 B), a prolongation
      (18 B) and a norm (20 B); the coarse levels add 1/3 of that (each has a quarter of the cells), with
      ``coarse_sweeps`` smoothing sweeps in all where they smooth otherwise than the finest level's ``sweeps``
      (None: as many).
    """
    cells = nx * ny * num_theta
    once = 4 * nx * ny + 12 * cells
    per_cycle = 28 + 10 + 18 + 20
    coarse_sweeps = sweeps if coarse_sweeps is None else coarse_sweeps
    finest = 28 * sweeps + per_cycle * cycles
    coarse = (28 * coarse_sweeps + per_cycle * cycles) / 3.0 if cycles else 0.0
    algo = cells * (finest + coarse) + once
    return {"once": int(once), "algorithm": int(algo)}


def coarse_sweeps_of(config, cycles: int) -> int:
    """Smoothing sweeps of the levels below the finest over ``cycles`` V-cycles of a solver's ``config`` (its
    counts filled in, ``PoissonSafetyFunction.config``), for :func:`poisson_bytes`."""
    return int(cycles) * (config.coarse_pre_smooth + config.coarse_post_smooth)


def bench_pipeline(device, nx: int, ny: int, num_theta: int, num_points: int, frames: int = 50, warmup: int = 3,
                   clouds: list | None = None, bandwidth: float | None = None, solver: str = "multigrid",
                   cpu_threads: int | str = 1) -> dict:
    """End-to-end latency of :class:`~layered_safety.pipeline.PerceptionPipeline` and its stages.

    ``wall``: host wall time of ``update`` (validation, upload, the graph, wait for the device).
    ``cold_wall``: frames with the solver's warm start forgotten (``reset``) before each.
    On CUDA, ``graph`` / ``cold_graph``: device time of those same frames' graphs (CUDA events around each
    frame's replay: every timed frame is a new cloud solved from the last frame's solution, or from scratch).
    ``stages``: ``mapping``, the mapping graph captured on its own and replayed (its work does not depend on the
    state it runs on); ``poisson`` (lifting -> derivatives), each frame's graph less the mapping's median. A
    replayed Poisson graph would solve an already converged field again, so it is never timed that way.
    """
    from .config import MapConfig, PoissonConfig
    from .footprint import Footprint
    from .pipeline import PerceptionPipeline

    device = wp.get_device(device)
    clouds = clouds if clouds is not None else bench_clouds(num_points, 4)
    pipe = PerceptionPipeline(MapConfig(size_cells=(nx, ny)), Footprint.go2(),
                              PoissonConfig(num_theta=num_theta, solver=solver), device=device,
                              cpu_threads=cpu_threads)
    src = _Frames(clouds)
    t0 = time.perf_counter()
    for _ in range(warmup):
        pipe.update(*src.next())
    # A cold frame of each buffer parity, then warm ones again: every graph the timed frames replay is captured
    # (graphs are keyed by (parity, cold start)), so no timed frame pays for a capture.
    for _ in range(2):
        pipe.poisson.reset()
        pipe.update(*src.next())
    for _ in range(max(warmup, 2)):
        pipe.update(*src.next())
    wp.synchronize_device(device)
    warm_s = time.perf_counter() - t0
    graph_seconds = frame_graph_timer(pipe) if pipe.use_graph else None
    lat, gpu, sweeps, cycles, conv = [], [], [], [], []
    for _ in range(frames):
        c, pose, t = src.next()
        s = time.perf_counter()
        m, f = pipe.update(c, pose, t)
        wp.synchronize_device(device)
        lat.append(time.perf_counter() - s)
        if graph_seconds is not None:
            gpu.append(graph_seconds())
        d = f.diagnostics
        sweeps.append(d.sweeps)
        cycles.append(d.cycles)
        conv.append(d.converged)
    # Cold: the solver forgets its previous solution (the map keeps its evidence).
    cold, cold_gpu = [], []
    for _ in range(max(3, frames // 10)):
        pipe.poisson.reset()
        c, pose, t = src.next()
        s = time.perf_counter()
        m, f = pipe.update(c, pose, t)
        wp.synchronize_device(device)
        cold.append(time.perf_counter() - s)
        if graph_seconds is not None:
            cold_gpu.append(graph_seconds())
        cd = f.diagnostics
    rec = {"stage": "pipeline", "device": device_name(device), "device_alias": str(device), "nx": nx, "ny": ny,
           "num_theta": num_theta, "num_points": num_points, "solver": solver, "warmup_s": warm_s,
           "cpu_threads": len(pipe.poisson._shards) if pipe.poisson._shards else 1,
           "wall": stats_ms(lat), "cold_wall": stats_ms(cold), "converged_all": bool(all(conv)),
           "sweeps_median": float(np.median(sweeps)), "cycles_median": float(np.median(cycles)),
           "cold_sweeps": cd.sweeps, "cold_cycles": cd.cycles, "cold_converged": cd.converged,
           "fallback": cd.fallback, "kept_points": m.num_kept, "occupied_cells": int(m.occupancy.numpy().sum())}
    if gpu:
        rec["graph"] = stats_ms(gpu)
        rec["cold_graph"] = stats_ms(cold_gpu)
        mapping = stats_ms(time_graph(capture(pipe.mapper._launch, device), device, frames))
        stages = {"mapping": mapping,
                  "poisson": stats_ms([g - mapping["median_ms"] * 1e-3 for g in gpu])}
        rec["stages"] = stages
        if bandwidth:
            cyc = int(np.median(cycles))
            pb = poisson_bytes(nx, ny, num_theta, int(np.median(sweeps)), cyc, coarse_sweeps_of(pipe.poisson.config, cyc))
            floors = {"mapping": mapping_bytes(num_points, nx, ny), "poisson_once": pb["once"],
                      "poisson_algorithm": pb["algorithm"]}
            rec["copy_bandwidth_GBps"] = bandwidth * 1e-9
            rec["floor_bytes"] = floors
            rec["floor_fraction"] = {
                "mapping": floors["mapping"] / bandwidth * 1e3 / stages["mapping"]["median_ms"],
                "poisson_once": floors["poisson_once"] / bandwidth * 1e3 / stages["poisson"]["median_ms"],
                "poisson_algorithm": floors["poisson_algorithm"] / bandwidth * 1e3 / stages["poisson"]["median_ms"],
            }
    return rec


def baseline_poisson(nx: int, ny: int, num_theta: int, num_points: int, clouds: list | None = None,
                     slices: int = 2) -> dict:
    """scipy ``spsolve`` and pyamg on the same discrete system as the solver (CPU), per slice, scaled to K slices.

    The system is rebuilt from the solver's own clearance phi and right-hand side by the plain reference
    assembly of ``tests/test_poisson.py``'s convention (scaled Shortley-Weller rows), one slice at a time;
    ``slices`` slices are solved and the time is multiplied by K / slices.
    """
    from .config import MapConfig, PoissonConfig
    from .footprint import Footprint
    from .pipeline import PerceptionPipeline

    clouds = clouds if clouds is not None else bench_clouds(num_points, 2)
    pipe = PerceptionPipeline(MapConfig(size_cells=(nx, ny)), Footprint.go2(), PoissonConfig(num_theta=num_theta),
                              device="cpu")
    src = _Frames(clouds)
    for _ in range(3):
        m, f = pipe.update(*src.next())
    psf = pipe.poisson
    phi = psf._phi.numpy()[0]
    rhs = psf._levels[0].rhs.numpy()[0]
    dirichlet = psf._dirichlet.numpy()[0]
    rec = {"stage": "poisson-baselines", "device": device_name("cpu"), "nx": nx, "ny": ny, "num_theta": num_theta,
           "num_points": num_points, "slices_timed": slices}
    import scipy.sparse.linalg as spla

    a_list = [(_assemble(phi[k], dirichlet[k], psf.config.min_fraction), rhs[k].ravel()) for k in range(slices)]
    t = time.perf_counter()
    sols = [spla.spsolve(a.tocsc(), b) for a, b in a_list]
    rec["spsolve_ms"] = (time.perf_counter() - t) * 1e3 * num_theta / slices
    ours = psf._u.numpy()[0]
    rec["spsolve_vs_ours_rel"] = float(max(np.abs(s - ours[k].ravel()).max() / max(np.abs(s).max(), 1e-30)
                                           for k, s in enumerate(sols)))
    try:
        import pyamg
    except ImportError:
        rec["pyamg_ms"] = None
    else:
        t = time.perf_counter()
        for a, b in a_list:
            ml = pyamg.ruge_stuben_solver(a.tocsr())
            ml.solve(b, tol=psf.config.tolerance)
        rec["pyamg_ms"] = (time.perf_counter() - t) * 1e3 * num_theta / slices
        t = time.perf_counter()
        mls = [pyamg.ruge_stuben_solver(a.tocsr()) for a, _ in a_list]
        setup = time.perf_counter() - t
        t = time.perf_counter()
        for ml, (a, b) in zip(mls, a_list):
            ml.solve(b, tol=psf.config.tolerance)
        rec["pyamg_solve_only_ms"] = (time.perf_counter() - t) * 1e3 * num_theta / slices
        rec["pyamg_setup_ms"] = setup * 1e3 * num_theta / slices
    return rec


def _assemble(phi: np.ndarray, dirichlet: int, s_min: float):
    """The scaled Shortley-Weller matrix of one slice (see :mod:`layered_safety.poisson`), -A so that A h = b
    reads sum_a w_a (v_a - h_i) = b_i; pinned rows are h_i = 0 (written as -h_i = 0)."""
    import scipy.sparse as sp

    ny, nx = phi.shape
    n = nx * ny
    rows, cols, vals = [], [], []
    idx = np.arange(n).reshape(ny, nx)
    for iy in range(ny):
        for ix in range(nx):
            p = phi[iy, ix]
            arms = []
            for dy, dx in ((0, -1), (0, 1), (-1, 0), (1, 0)):
                jy, jx = iy + dy, ix + dx
                if 0 <= jy < ny and 0 <= jx < nx:
                    q = phi[jy, jx]
                    if (p > 0) == (q > 0):
                        arms.append((1.0, 1.0, idx[jy, jx]))
                    else:
                        arms.append((float(p) / (float(p) - float(q)), 1.0, None))
                elif dirichlet:
                    arms.append((0.5, 1.0, None))
                else:
                    arms.append((1.0, 0.0, None))
            i = idx[iy, ix]
            if min(a[0] for a in arms) < s_min:
                rows.append(i), cols.append(i), vals.append(-1.0)
                continue
            diag = 0.0
            for a, (s, active, j) in enumerate(arms):
                s_opp = arms[a ^ 1][0]
                w = active * 2.0 / (s * (s + s_opp))
                diag -= w
                if j is not None and w != 0.0:
                    rows.append(i), cols.append(j), vals.append(w)
            rows.append(i), cols.append(i), vals.append(diag)
    return sp.coo_matrix((vals, (rows, cols)), shape=(n, n))


# ------------------------------------------------------------------------------------------- driver
def run_all(devices=None, sizes=SIZES, points=POINT_COUNTS, frames: int = 50, baselines: bool = True,
            solvers=("multigrid",), mapping: bool = True, log=print, cpu_threads: int | str = 1) -> dict:
    """Every benchmark of ``layered-safety bench``: mapping, pipeline (per solver), Poisson baselines (CPU).

    Returns ``{"runs": [header per device], "records": [...]}``; ``log`` gets one table row per record.
    """
    wp.init()
    devices = devices or (["cpu"] + (["cuda:0"] if wp.is_cuda_available() else []))
    clouds = {n: bench_clouds(n, 4) for n in points}
    runs, records = [], []

    def emit(rec):
        records.append(rec)
        log(format_table([rec]).splitlines()[-1])

    for dev in devices:
        d = wp.get_device(dev)
        head = run_header(d)
        bw = copy_bandwidth(d) if d.is_cuda else None
        head["copy_bandwidth_GBps"] = bw * 1e-9 if bw else None
        runs.append(head)
        nframes = frames if d.is_cuda else max(5, frames // 10)
        for nx, ny, k in sizes:
            for n in points:
                if mapping:
                    emit(bench_mapping(d, nx, ny, n, frames=4 * nframes, clouds=clouds[n], bandwidth=bw))
                for solver in solvers:
                    if not d.is_cuda and nx * ny * k > 256 * 256 * 32:
                        continue  # the single-threaded CPU backend takes minutes a frame at 512 x 512 x 64
                    # SOR's work grows like cells^1.5: a few frames suffice where one takes a second.
                    few = solver == "sor" and nx * ny * k > 256 * 256 * 32
                    emit(bench_pipeline(d, nx, ny, k, n, frames=3 if few else nframes, warmup=1 if few else 3,
                                        clouds=clouds[n], bandwidth=bw, solver=solver, cpu_threads=cpu_threads))
        if d.is_cuda:
            for nx, ny, k in sizes:
                emit(profile_stages(d, nx, ny, k, points[0], clouds=clouds[points[0]], bandwidth=bw))
    skipped = []
    if baselines:
        reason = cpu_kernels_unavailable()
        if reason is not None:  # e.g. a Warp build without its CPU compiler (the GPU machine): keep the rest
            skipped.append({"stage": "poisson-baselines", "reason": reason})
            log(f"poisson baselines skipped: Warp cannot build kernels on the CPU here ({reason})")
        else:
            for nx, ny, k in sizes:
                if nx * ny <= 256 * 256:
                    emit(baseline_poisson(nx, ny, k, points[0], clouds=clouds[points[0]][:2]))
    return {"runs": runs, "records": records, "skipped": skipped}


def cpu_kernels_unavailable() -> str | None:
    """Why Warp cannot build kernels for its CPU device here (None: it can). The Poisson baselines assemble their
    system from the solver run on the CPU device."""
    from layered_safety.kernels import poisson as kpois

    try:
        wp.load_module(kpois, device="cpu")
    except Exception as exc:  # Warp raises AttributeError / RuntimeError for a missing CPU compiler
        return f"{type(exc).__name__}: {exc}"
    return None


def plot_latency(records: list[dict], path: str) -> None:
    """Latency-vs-size chart (PNG, matplotlib Agg): end-to-end pipeline median per device, solver and cloud
    size against the number of unknowns nx ny K, log-log, with the issue's targets."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = {}
    for r in records:
        if r["stage"] != "pipeline":
            continue
        key = (r["device"], r["solver"], r["num_points"])
        series.setdefault(key, []).append((r["nx"] * r["ny"] * r["num_theta"], r["wall"]["median_ms"]))
    # tall enough for the legend beside the axes (one line a series)
    fig, ax = plt.subplots(figsize=(11.0, max(4.2, 0.16 * len(series) + 1.0)), dpi=120)
    colors = plt.get_cmap("tab20").colors  # one colour a series up to 20, then again with another marker
    for i, ((dev, solver, n), pts) in enumerate(sorted(series.items())):
        pts.sort()
        x, y = zip(*pts)
        short = dev.split(" (")[0] if dev.startswith("CPU") else dev
        marker = ("o" if n < 100_000 else "s") if i < len(colors) else ("^" if n < 100_000 else "D")
        ax.plot(x, y, marker=marker, color=colors[i % len(colors)],
                linestyle="-" if solver == "multigrid" else "--", label=f"{short}, {solver}, {n // 1000} k points")
    for cells, ms, label in ((120 * 120 * 18, 0.3, "target 120x120x18 (H100)"),
                             (256 * 256 * 32, 1.5, "target 256x256x32 (H100)"),
                             (120 * 120 * 18, 50.0, "target CPU 120x120x18")):
        ax.plot([cells], [ms], marker="*", markersize=12, color="k", linestyle="none")
        ax.annotate(label, (cells, ms), textcoords="offset points", xytext=(6, -4), fontsize=7)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("unknowns nx * ny * K")
    ax.set_ylabel("perception update, median [ms]")
    ax.set_title("point cloud -> converged safety field, end to end")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the axes: no data hidden
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ------------------------------------------------------------------------------------------- per-stage profile
_STAGE_OF_KERNEL = (
    ("mapping", ("stamp_points", "convolve_rows_stamped", "update_cells")),
    ("lifting", ("init_clearance", "compact_boundary", "footprint_table", "scatter_boundary", "lift_discs",
                 "coarsen_clearance", "coarse_tiles", "sign_bits", "coarse_arms", "mark_regular", "list_off_mask")),
    ("forcing", ("measure_regions", "reduce_region_stats", "compute_forcing", "assemble_rhs", "pack_block_level",
                 "pack_level_rows", "pack_listed_rows")),
    ("derivatives", ("time_derivative", "derivatives")),
    ("solve", ("start_solve", "shift_initial_guess", "sweep", "restrict_residual", "prolong", "smooth_restrict",
               "vcycle_slices", "_slice_vcycle", "grid_vcycle_kernel", "packed_tile_kernel", "tile_smoother_kernel",
               "residual_norms", "reduce_norms", "check_convergence", "reduce_check_convergence", "krylov_start",
               "gcr_")),
)
"""The perception frame's stage of each kernel, by the start of its key (a kernel factory's key starts with the
factory's name); every kernel a frame launches must be named here (``_stage_of``)."""


def _stage_of(kernel_key: str) -> str:
    """The stage in ``_STAGE_OF_KERNEL`` of a kernel whose key starts with one of the stage's names; ValueError for
    a kernel it does not name (a profile charges no launch to a stage by default: that had put the coarse tiles,
    the lifting's work, in the solve)."""
    for stage, names in _STAGE_OF_KERNEL:
        if any(kernel_key.startswith(n) for n in names):
            return stage
    raise ValueError(f"bench: kernel {kernel_key!r} has no stage in _STAGE_OF_KERNEL")


def stage_bytes(nx: int, ny: int, num_theta: int, num_points: int, sweeps: int, cycles: int,
                coarse_sweeps: int | None = None) -> dict:
    """Bytes each stage must move at least (float32 maps and phi, float64 h; see :func:`poisson_bytes`):
    mapping (cloud + six map grids), lifting (read M_hat, write phi on every level, the coarse arms), forcing (read phi, write b),
    solve (the passes of the solver at minimal traffic), derivatives (dh/dt: read h, h_prev, dh/dt_prev, write
    dh/dt; the packed derivatives: read h and dh/dt, write the record of ``kernels.field.vec8``, 8 float32; until
    2026-12-22 this counted 8 float64, 32 B a cell too many)."""
    from layered_safety.kernels import field as kfield

    c, ck = nx * ny, nx * ny * num_theta
    solve = (poisson_bytes(nx, ny, num_theta, sweeps, cycles, coarse_sweeps)["algorithm"]
             - poisson_bytes(nx, ny, num_theta, 0, 0)["once"])
    coarse, lx, ly = 0, nx, ny  # coarse levels as the solver builds them (PoissonConfig.min_coarse_cells = 4)
    while lx % 2 == 0 and ly % 2 == 0 and lx // 2 >= 4 and ly // 2 >= 4:
        lx, ly, coarse = lx // 2, ly // 2, coarse + 1
    # lifting: read M_hat, write phi on every level; the coarse arms read the finest phi once (the walks of the
    # levels from 4 finest cells a side read its sign bits, 1/16 of its bytes a level, left out) and write 16 B a
    # coarse cell (~1/3 of the cells). Until 2026-12-22 the floor had the arms read the finest phi once a coarse
    # level, as the walks then did.
    lifting = 4 * c + 4 * ck * 4 / 3 + 4 * ck * min(coarse, 1) + 16 * ck / 3
    return {"mapping": mapping_bytes(num_points, nx, ny), "lifting": int(lifting),
            "forcing": 12 * ck, "solve": int(solve),
            "derivatives": (8 * 4 + 8 * 2 + wp.types.type_size_in_bytes(kfield.vec8)) * ck}


_REPLAY_ZERO_FIRST_OUTPUT = ("compact_boundary",)
"""Kernels whose first output is an atomic counter that indexes their other outputs: zeroed before each repetition
of a replay (a memset in the timed graph), so that repeating them stays in bounds."""


@contextlib.contextmanager
def timed_launches(device, key_of, replay: int = 0, before_replay=None):
    """Inside the block every ``wp.launch`` / ``wp.launch_tiled`` on ``device`` is timed: yields ``(ms, count)``,
    dicts summing milliseconds and launches per ``key_of(kernel, launch_kwargs)``.

    ``replay`` = 0: each launch is waited for, with CUDA events around it on CUDA (CPU launches are synchronous).
    On CUDA this charges each launch the host's launch overhead too (tens of microseconds in Warp), which is most
    of what a small kernel's entry shows. ``replay`` = R > 0 (CUDA): the launches run as they come, untimed, and
    when the block ends each one is captured ``R`` times into a graph that is replayed once to warm up and once
    timed (CUDA events around it), so ``ms`` gets its device time inside a graph, launch gap included, as in the
    frame's own graph; ``ms`` is filled at the end of the block. The replays run on the state the block left (they
    change it: use it for timing only); the data-dependent work of a kernel is then that of the block's last
    state, and copies (``wp.copy``) are not counted. ``before_replay``: called before each replay of each launch
    (e.g. to mark a solver's worlds active again, since a converged world's kernels return at once)."""
    device = wp.get_device(device)
    replay = replay if device.is_cuda else 0
    if device.is_cuda:
        e0, e1 = wp.Event(device, enable_timing=True), wp.Event(device, enable_timing=True)
    ms, count = {}, {}
    recorded = []
    originals = {"launch": wp.launch, "launch_tiled": wp.launch_tiled}

    def timer(orig):
        def timed(kernel, *args, **kwargs):
            key = key_of(kernel, kwargs)
            count[key] = count.get(key, 0) + 1
            if replay:
                recorded.append((orig, kernel, args, kwargs, key))
                return orig(kernel, *args, **kwargs)
            if not device.is_cuda:
                start = time.perf_counter()
                out = orig(kernel, *args, **kwargs)
                t = (time.perf_counter() - start) * 1e3
            else:
                device.stream.record_event(e0)
                out = orig(kernel, *args, **kwargs)
                device.stream.record_event(e1)
                wp.synchronize_event(e1)
                t = wp.get_event_elapsed_time(e0, e1)
            ms[key] = ms.get(key, 0.0) + t
            return out
        return timed

    for name, orig in originals.items():
        setattr(wp, name, timer(orig))
    try:
        yield ms, count
    finally:
        for name, orig in originals.items():
            setattr(wp, name, orig)
    for orig, kernel, args, kwargs, key in recorded:
        ms[key] = ms.get(key, 0.0) + _replay_ms(device, replay, orig, kernel, args, kwargs, e0, e1, before_replay)


def _replay_ms(device, repeats, launch, kernel, args, kwargs, e0, e1, before=None) -> float:
    """Device time of one launch inside a graph, milliseconds: the mean of ``repeats`` captured launches
    (``before()``, if given, runs before each replay, outside the timed region)."""
    zero = any(kernel.key.startswith(n) for n in _REPLAY_ZERO_FIRST_OUTPUT)
    with wp.ScopedCapture(device=device) as capture:
        for _ in range(repeats):
            if zero:
                kwargs["outputs"][0].zero_()
            launch(kernel, *args, **kwargs)
    for timed in (False, True):
        if before is not None:
            before()
        if timed:
            device.stream.record_event(e0)
        wp.capture_launch(capture.graph)
    device.stream.record_event(e1)
    wp.synchronize_event(e1)
    return wp.get_event_elapsed_time(e0, e1) / repeats


def profile_stages(device, nx: int, ny: int, num_theta: int, num_points: int, frames: int = 3,
                   clouds: list | None = None, bandwidth: float | None = None, replay: int = 20) -> dict:
    """Device time per stage of a perception frame on CUDA: each launch's time inside a graph, of one uncaptured
    frame (``timed_launches`` with ``replay``), or with ``replay`` = 0 (and on the CPU) the median of ``frames``
    frames with events around each launch (which adds the host's launch overhead to every launch), summed per
    stage. With ``bandwidth``, each stage's floor time
    (``stage_bytes`` / bandwidth) and fraction of it."""
    from .config import MapConfig, PoissonConfig
    from .footprint import Footprint
    from .pipeline import PerceptionPipeline

    device = wp.get_device(device)
    clouds = clouds if clouds is not None else bench_clouds(num_points, 3)
    pipe = PerceptionPipeline(MapConfig(size_cells=(nx, ny)), Footprint.go2(), PoissonConfig(num_theta=num_theta),
                              device=device, use_graph=False)
    src = _Frames(clouds)
    for _ in range(3):
        pipe.update(*src.next())
    wp.synchronize_device(device)
    per_frame, launches = [], {}
    # A replay changes the state (sweeps and corrections applied again, the map integrated again), so only one
    # frame is profiled that way: its figures are already means of 2 x replay launches each.
    for _ in range(1 if replay and device.is_cuda else frames):
        # Each replay starts with every world active: a converged world's solver kernels return at once.
        with timed_launches(device, lambda kernel, kwargs: _stage_of(kernel.key), replay=replay,
                            before_replay=lambda: pipe.poisson._active.fill_(1)) as (ms, launches):
            m, f = pipe.update(*src.next())
        per_frame.append(ms)
    d = f.diagnostics
    stages = {s: float(np.median([fr.get(s, 0.0) for fr in per_frame])) for s in
              ("mapping", "lifting", "forcing", "solve", "derivatives")}
    rec = {"stage": "profile", "device": device_name(device), "nx": nx, "ny": ny, "num_theta": num_theta,
           "num_points": num_points, "timing": f"graph replay x{replay}" if replay and device.is_cuda else "events per launch",
           "stage_device_ms": stages, "launches_per_frame": launches, "sweeps": d.sweeps, "cycles": d.cycles}
    if bandwidth:
        floors = stage_bytes(nx, ny, num_theta, num_points, d.sweeps, d.cycles,
                             coarse_sweeps_of(pipe.poisson.config, d.cycles))
        rec["floor_ms"] = {s: b / bandwidth * 1e3 for s, b in floors.items()}
        rec["floor_fraction"] = {s: rec["floor_ms"][s] / stages[s] if stages[s] > 0 else None for s in stages}
        rec["times_floor"] = {s: stages[s] / rec["floor_ms"][s] if rec["floor_ms"][s] > 0 else None for s in stages}
    return rec
