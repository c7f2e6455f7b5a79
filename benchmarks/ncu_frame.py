"""One perception frame for Nsight Compute: warm-up frames unprofiled, then one uncaptured frame between
``cuProfilerStart`` / ``cuProfilerStop``, so that ``ncu --profile-from-start off`` sees only that frame's launches
(a captured graph's conditional nodes would hide the solve's kernels from it).

    ncu --profile-from-start off --kernel-name regex:"packed_tile|coarse_arms" --launch-count 8 \\
        --section SpeedOfLight --section Occupancy --csv --page details python benchmarks/ncu_frame.py 512 64
    LINEINFO=1 ncu ... --set full --import-source yes -o tile python benchmarks/ncu_frame.py 512 64
    ncu --import tile.ncu-rep --page source --print-source sass --csv        # per-instruction counts and stalls

``LINEINFO=1`` builds the kernels with line information (``wp.config.lineinfo``). CUDA only.
"""
import ctypes
import os
import sys

import warp as wp

wp.config.log_level = wp.LOG_WARNING


def main():
    from layered_safety import MapConfig, PoissonConfig
    from layered_safety.bench import bench_clouds, frame_pose
    from layered_safety.footprint import Footprint
    from layered_safety.pipeline import PerceptionPipeline

    if os.environ.get("LINEINFO"):
        wp.config.lineinfo = True
    size, K = (int(sys.argv[1]), int(sys.argv[2])) if len(sys.argv) > 2 else (120, 18)
    device = wp.get_device("cuda:0")
    clouds = bench_clouds(20000, 4)
    pipe = PerceptionPipeline(MapConfig(size_cells=(size, size)), Footprint.go2(), PoissonConfig(num_theta=K),
                              device=device, use_graph=False)
    for k in range(4):
        pipe.update(clouds[k % 4], frame_pose(k), 0.05 * (k + 1))
    wp.synchronize_device(device)
    cuda = ctypes.CDLL("libcuda.so.1")
    cuda.cuProfilerStart()
    pipe.update(clouds[0], frame_pose(4), 0.25)
    wp.synchronize_device(device)
    cuda.cuProfilerStop()


if __name__ == "__main__":
    main()
