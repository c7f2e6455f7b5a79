"""Device time of every kernel of one uncaptured perception frame, by kernel (CUDA events around each launch).

    python benchmarks/profile_kernels.py [SIZE K] [VARIANT ...]    # variants as in ab_poisson_cuda.py
"""
import sys
import time

import warp as wp

wp.config.log_level = wp.LOG_WARNING


def main():
    from ab_poisson_cuda import apply_variant
    from layered_safety import MapConfig, PoissonConfig
    from layered_safety.bench import bench_clouds, frame_pose, timed_launches
    from layered_safety.footprint import Footprint
    from layered_safety.pipeline import PerceptionPipeline

    size, K = (int(sys.argv[1]), int(sys.argv[2])) if len(sys.argv) > 2 else (120, 18)
    labels = sys.argv[3:] or ["default"]
    device = wp.get_device("cuda:0")
    cl = bench_clouds(20000, 4)
    for label in labels:
        with apply_variant(label) as config:
            pipe = PerceptionPipeline(MapConfig(size_cells=(size, size)), Footprint.go2(),
                                      PoissonConfig(num_theta=K, **config), device=device, use_graph=False)
            for k in range(4):
                pipe.update(cl[k % 4], frame_pose(k), 0.05 * (k + 1))
            wp.synchronize_device(device)
            by_kernel = lambda kernel, kwargs: kernel.key.split("__locals__")[-1] + str(kwargs.get("dim", ""))  # noqa: E731
            with timed_launches(device, by_kernel) as (acc, cnt):
                s = time.perf_counter()
                _, field = pipe.update(cl[0], frame_pose(4), 0.25)
                wall = time.perf_counter() - s
        print(f"== {size}x{size}x{K} {label}: {sum(acc.values()):.3f} ms device in {sum(cnt.values())} launches, "
              f"cycles {field.diagnostics.cycles}, wall {wall * 1e3:.1f} ms")
        for key, ms in sorted(acc.items(), key=lambda x: -x[1])[:12]:
            print(f"  {ms:8.3f} ms {cnt[key]:4d}x {ms / cnt[key] * 1e3:8.1f} us  {key}")


if __name__ == "__main__":
    sys.path.insert(0, __import__("os").path.dirname(__file__))
    main()
