"""CUDA A/B of per-thread register caps: the device time of single kernels of a perception frame as built in
``layered_safety.kernels.poisson`` ("committed") and rebuilt with ``cuda_max_registers`` = 64 / 48 / 32 (or the
caps in ``REG_CAPS``).

The kernels run on the solver's own state after a few bench frames (every world active again), each launch
captured ``REPEATS`` times into a graph and timed by CUDA events around the graph's replays (median of three), so
an entry is one launch's device time inside a graph. Where it comes from: ``kernels.poisson.CAPPED_REGISTERS``.

    python benchmarks/ab_registers.py SIZE K [NAME,NAME...]    # names: prefixes of the cases below

On the CPU the kernels are launched once each (a check of the wiring) and no time is given.
"""
import os
import sys

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING

REPEATS = 20
CAPS = tuple(int(c) or None for c in os.environ.get("REG_CAPS", "0,64,48,32").split(","))
"""The caps compared (``REG_CAPS``, comma-separated; 0: the kernel as committed)."""


def cases(psf):
    """{name: (kernel, launch arguments)} of the kernels worth a cap, on ``psf``'s state."""
    import layered_safety.poisson as P
    from layered_safety.kernels import poisson as kp

    top, lev1, n, K = psf._levels[0], psf._levels[1], psf.nworld, psf.config.num_theta
    s_min = wp.float64(psf.config.min_fraction)
    half = (n, K, top.ny, (top.nx + 1) // 2)
    out = {
        "residual_norms_cells": (kp.residual_norms_cells, dict(
            dim=(n, psf._norm_parts.shape[1]), block_dim=P._BLOCK_DIM,
            inputs=[s_min, top.phi, top.u, top.rhs, psf._dirichlet, psf._no_skip], outputs=[psf._norm_parts])),
        "measure_regions_cells": (kp.measure_regions_cells, dict(
            dim=(n, K, psf._region_blocks), block_dim=P._BLOCK_DIM,
            inputs=[psf.map_config.resolution, psf._region_blocks, top.phi], outputs=[psf._region_parts])),
        "mark_regular": (kp.mark_regular, dict(dim=top.u.shape, inputs=[top.nx, top.phi, psf._no_arms, 0],
                                               outputs=[top.regular])),
        "assemble_rhs": (kp.assemble_rhs, dict(
            dim=top.u.shape, inputs=[top.nx, psf.map_config.resolution, s_min, top.phi, psf._forcing,
                                     psf._dirichlet, top.regular, int(top.packed is not None)],
            outputs=[top.rhs, *(top.packed or psf._no_packed)])),
        "shift_initial_guess": (kp.shift_initial_guess, dict(
            dim=top.u.shape, inputs=[top.nx, psf._u_prev, top.phi, psf._forcing, psf._forcing_prev, psf._frame],
            outputs=[top.u])),
        "prolong_add": (kp.prolong_add, dict(dim=top.u.shape, inputs=[wp.float64(1.0), lev1.u, psf._dirichlet,
                                                                      psf._active], outputs=[top.u])),
    }
    if top.packed is not None:  # the finest level relaxed by per-cell launches on packed rows
        out["sweep_packed"] = (kp.sweep_packed, dict(dim=half, inputs=[0, wp.float64(1.0), top.regular, *top.packed,
                                                                       top.rhs, psf._active], outputs=[top.u]))
        out["restrict_residual_packed"] = (kp.restrict_residual_packed, dict(
            dim=lev1.u.shape, inputs=[top.regular, *top.packed, top.u, top.rhs], outputs=[lev1.rhs, lev1.u]))
        out["pack_block_level"] = (kp.pack_block_level, dict(
            dim=top.u.shape, inputs=[0, s_min, top.phi, *psf._arms(top), psf._dirichlet, 1, top.regular],
            outputs=list(top.packed)))
    for li, coarse in enumerate(psf._levels[1:]):  # the coarse arms' kernel of each level, as _lift_slices picks it
        block = 2 << li
        args = [block, psf.clamp_value, top.phi, psf._sign_bits, P._ARMS_BITS_FROM["cuda"], coarse.phi]
        if block >= P._ARMS_TILED_BLOCK:
            out[f"coarse_arms_tiled{li}"] = (kp.coarse_arms_tiled, dict(
                dim=(n, K, coarse.ny * coarse.nx), block_dim=P._arms_tiled_threads(block), inputs=args,
                outputs=[coarse.arms]))
        elif block >= P._ARMS_SPLIT_BLOCK and coarse.arms_flat is not None:
            out[f"coarse_arms_split{li}"] = (kp.coarse_arms_split, dict(
                dim=(n, K, coarse.ny, 4 * coarse.nx), inputs=args, outputs=[coarse.arms_flat]))
        elif block < P._ARMS_SPLIT_BLOCK:
            out[f"coarse_arms{li}"] = (kp.coarse_arms, dict(dim=(n, K, coarse.ny, coarse.nx), inputs=args,
                                                             outputs=[coarse.arms]))
    return out


def launch_us(kernel, spec, device):
    """Device time of one launch inside a graph, microseconds (None on the CPU: launched once, untimed)."""
    from layered_safety.bench import capture, time_graph

    def launch():
        if "block_dim" in spec:
            wp.launch_tiled(kernel, device=device, **spec)
        else:
            wp.launch(kernel, device=device, **spec)

    launch()
    wp.synchronize_device(device)
    if not device.is_cuda:
        return None
    graph = capture(lambda: [launch() for _ in range(REPEATS)], device)
    time_graph(graph, device, 1)  # warm-up
    return float(np.median(time_graph(graph, device, 3))) / REPEATS * 1e6


def main():
    from layered_safety import MapConfig, PoissonConfig
    from layered_safety.bench import _Frames, bench_clouds
    from layered_safety.footprint import Footprint
    from layered_safety.pipeline import PerceptionPipeline

    size, K = int(sys.argv[1]), int(sys.argv[2])
    device = wp.get_device("cuda:0" if wp.is_cuda_available() else "cpu")
    pipe = PerceptionPipeline(MapConfig(size_cells=(size, size)), Footprint.go2(), PoissonConfig(num_theta=K),
                              device=device)
    src = _Frames(bench_clouds(20000, 3))
    for _ in range(4):
        pipe.update(*src.next())
    wp.synchronize_device(device)
    pipe.poisson._active.fill_(1)
    only = sys.argv[3].split(",") if len(sys.argv) > 3 else None
    caps = " / ".join("committed" if c is None else f"cap {c}" for c in CAPS)
    print(f"== {size}x{size}x{K} on {device.name}: one launch inside a graph, us ({caps})")
    for name, (kernel, spec) in cases(pipe.poisson).items():
        if only and not any(name.startswith(o) for o in only):
            continue
        row = []
        for regs in CAPS:
            k = kernel if regs is None else wp.kernel(kernel.func, cuda_max_registers=regs, module="unique",
                                                      enable_backward=False)
            us = launch_us(k, spec, device)
            row.append("-" if us is None else f"{us:8.1f}")
        print(f"{name:26s} " + "  ".join(row), flush=True)


if __name__ == "__main__":
    main()
