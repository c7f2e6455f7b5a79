"""Where the host time of a CUDA perception frame goes: cProfile of warm ``PerceptionPipeline.update`` calls
(graph replayed), beside the graph's own device time (CUDA events around its replay).

    python benchmarks/profile_host.py [SIZE K FRAMES]
"""
import cProfile
import io
import pstats
import sys
import time

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING


def main():
    from layered_safety import MapConfig, PoissonConfig
    from ab_poisson_cuda import time_pipeline_graph
    from layered_safety.bench import bench_clouds, frame_pose
    from layered_safety.footprint import Footprint
    from layered_safety.pipeline import PerceptionPipeline

    size, K, frames = (int(a) for a in sys.argv[1:4]) if len(sys.argv) > 3 else (120, 18, 30)
    device = wp.get_device("cuda:0")
    cl = bench_clouds(20000, 4)
    p = PerceptionPipeline(MapConfig(size_cells=(size, size)), Footprint.go2(), PoissonConfig(num_theta=K),
                           device=device)
    for k in range(6):
        p.update(cl[k % 4], frame_pose(k), 0.05 * (k + 1))
    graph_seconds = time_pipeline_graph(p)
    wall, gpu = [], []
    prof = cProfile.Profile()
    for k in range(6, 6 + frames):
        s = time.perf_counter()
        prof.enable()
        _, f = p.update(cl[k % 4], frame_pose(k), 0.05 * (k + 1))
        cycles = f.diagnostics.cycles
        prof.disable()
        wall.append(time.perf_counter() - s)
        gpu.append(graph_seconds())
    print(f"{size}x{size}x{K}: update + diagnostics wall median {np.median(wall) * 1e3:.3f} ms, graph device "
          f"{np.median(gpu) * 1e3:.3f} ms, host beside it ~{(np.median(wall) - np.median(gpu)) * 1e3:.3f} ms, "
          f"cycles {cycles}")
    s = io.StringIO()
    pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(22)
    print("\n".join(s.getvalue().splitlines()[:40]))


if __name__ == "__main__":
    main()
