"""Device time of every kernel of a perception frame on CUDA, by kernel, beside the frame graph's own time.

Each launch of one uncaptured frame is replayed ``PROFILE_REPLAY`` (default 20) times in a graph of its own and
timed there (``layered_safety.bench.timed_launches``), so an entry is its device time inside a graph, launch gap
included; ``PROFILE_REPLAY=0``: CUDA events around each uncaptured launch instead (which charges every launch the
host's launch overhead, tens of microseconds). The same configuration's frame graph is timed first (CUDA events
around its replays, median of 10 frames after 5) as the figure the sum should approach; the sum leaves out copies
and the graph's conditional nodes.

    python benchmarks/profile_kernels.py [SIZE K] [VARIANT ...]    # variants as in ab_poisson_cuda.py
"""
import os
import sys
import time

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING


def main():
    from ab_poisson_cuda import apply_variant, time_pipeline_graph
    from layered_safety import MapConfig, PoissonConfig
    from layered_safety.bench import bench_clouds, frame_pose, timed_launches
    from layered_safety.footprint import Footprint
    from layered_safety.pipeline import PerceptionPipeline

    size, K = (int(sys.argv[1]), int(sys.argv[2])) if len(sys.argv) > 2 else (120, 18)
    labels = sys.argv[3:] or ["default"]
    replay = int(os.environ.get("PROFILE_REPLAY", "20"))
    device = wp.get_device("cuda:0")
    cl = bench_clouds(20000, 4)
    for label in labels:
        with apply_variant(label) as config:
            make = lambda graph: PerceptionPipeline(MapConfig(size_cells=(size, size)), Footprint.go2(),  # noqa: E731
                                                    PoissonConfig(num_theta=K, **config), device=device,
                                                    use_graph=graph)
            pipe = make(True)
            graph_seconds = time_pipeline_graph(pipe)
            graph = []
            for k in range(15):
                pipe.update(cl[k % 4], frame_pose(k), 0.05 * (k + 1))
                wp.synchronize_device(device)
                if k >= 5:
                    graph.append(graph_seconds() * 1e3)
            del pipe
            pipe = make(False)
            for k in range(4):
                pipe.update(cl[k % 4], frame_pose(k), 0.05 * (k + 1))
            wp.synchronize_device(device)
            by_kernel = lambda kernel, kwargs: kernel.key.split("__locals__")[-1] + str(kwargs.get("dim", ""))  # noqa: E731
            s = time.perf_counter()
            with timed_launches(device, by_kernel, replay=replay,
                                before_replay=lambda: pipe.poisson._active.fill_(1)) as (acc, cnt):
                _, field = pipe.update(cl[0], frame_pose(4), 0.25)
                wp.synchronize_device(device)
                wall = time.perf_counter() - s
        how = f"graph replay x{replay}" if replay else "events per launch"
        print(f"== {size}x{size}x{K} {label}: frame graph {np.median(graph):.3f} ms (median); kernels ({how}) "
              f"{sum(acc.values()):.3f} ms in {sum(cnt.values())} launches, cycles {field.diagnostics.cycles}, "
              f"uncaptured wall {wall * 1e3:.1f} ms")
        for key, ms in sorted(acc.items(), key=lambda x: -x[1])[:int(os.environ.get("PROFILE_TOP", "24"))]:
            print(f"  {ms:8.3f} ms {cnt[key]:4d}x {ms / cnt[key] * 1e3:8.1f} us  {key}")


if __name__ == "__main__":
    sys.path.insert(0, __import__("os").path.dirname(__file__))
    main()
