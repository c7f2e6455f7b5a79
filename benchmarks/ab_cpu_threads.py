"""CPU A/B of PerceptionPipeline(cpu_threads=...) at 120 x 120 x 18 (20 k points), frames interleaved so that
both see the same machine load; also checks that both give the same h.

    python benchmarks/ab_cpu_threads.py [THREADS ...]     # default: 1 2
"""
import sys
import time

import numpy as np
import warp as wp

wp.config.quiet = True

from layered_safety import MapConfig, PoissonConfig  # noqa: E402
from layered_safety.bench import bench_clouds, frame_pose  # noqa: E402
from layered_safety.footprint import Footprint  # noqa: E402
from layered_safety.pipeline import PerceptionPipeline  # noqa: E402


def main():
    threads = [int(t) for t in sys.argv[1:]] or [1, 2]
    clouds = bench_clouds(20000, 4)
    pipes = {t: PerceptionPipeline(MapConfig(size_cells=(120, 120)), Footprint.go2(), PoissonConfig(num_theta=18),
                                   device="cpu", cpu_threads=t) for t in threads}
    lat = {t: [] for t in threads}
    for k in range(24):
        for t, p in pipes.items():
            start = time.perf_counter()
            p.update(clouds[k % 4], frame_pose(k), 0.05 * (k + 1))
            if k >= 4:
                lat[t].append(time.perf_counter() - start)
    ref = pipes[threads[0]].poisson._u.numpy()
    for t in threads:
        v = np.array(lat[t]) * 1e3
        same = np.array_equal(pipes[t].poisson._u.numpy(), ref)
        print(f"cpu_threads={t}: median {np.median(v):.0f} ms, p10 {np.percentile(v, 10):.0f} ms, "
              f"p90 {np.percentile(v, 90):.0f} ms, same h as {threads[0]} thread(s): {same}")


if __name__ == "__main__":
    main()
