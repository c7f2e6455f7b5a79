"""CUDA A/B of the Poisson stage in one process, pipeline end to end (20 k points), same card, same run.

Variants of the committed code, switched at run time through module knobs (no file edits):
  default    as committed: per-cell sweep launches on the large levels, the coarse end as one block V-cycle
  percell    per-cell launches on every level (no block V-cycle)
  g4k, g16k  the block V-cycle from the first level of <= 4096 / 16384 cells a slice (default: 1024)
  b64, b256  ... of <= 64 / 256 cells a slice (more levels as per-cell launches)
  gall       every level in the block V-cycle: one launch per V-cycle (256 threads a block); gall512 / gall1024:
             512 / 1024 threads (1024 is the default block size)
  t256, t512 the block V-cycle with 256 / 512 threads a block (its launch bound: 255 / 128 registers a thread
             instead of 64)
  held, unheld  the block V-cycle's sweeps of a level in a row (the coarsest level's, and the block levels' 2 + 2)
             with each thread's rows held in registers / read every pass (poisson._BLOCK_HELD_SWEEPS; default:
             held since 2026-12-22, so ``held`` is the default)
  noregtiles the region statistics by a measure_regions_cells launch instead of the coarse tiles' blocks
             (poisson._REGIONS_IN_TILES, the default since 2026-12-22, with the tiles' cap of 80 registers,
             poisson._COARSE_TILE_REGISTERS, which the kernel without them takes anyway); regtiles96: the statistics
             in the tiles uncapped (96 registers on sm_90)
  nomaptiles the mapping's fused update by update_cells_stamped instead of 16 x 16 tiles in shared memory
             (mapping._TILED_CONVOLUTION, the default on CUDA since 2026-12-22)
  scatter256, scatter1024, scatter2048, scatter8192  the lifting's boundary sweep with 256 / 1024 / 2048 / 8192
             threads a (world, slice, box row) instead of 512 (poisson._SCATTER_LANES, 512 since 2026-12-22, 2048
             before; its launch is sized on the host for any boundary count)
  pts0, pts12, pts20  no small packed tiles (poisson._PACKED_TILE_SMALL_BLOCKS 0: tiles of 32 on every tiled level) /
             the levels below the finest whose tiles of 32 would give fewer blocks than the SMs in small tiles from
             12 / 20 cells a side instead of 16 (poisson._PACKED_TILE_SMALL, since 2026-12-22; the side the largest
             even one from it down to half of it that divides the level: 16 gives 12 on 120 x 120's 60 x 60 level
             and 16 on 256 x 256's 64 x 64, 12 gives 12 and 8, 20 gives 20 and 16); pts16b06, pts16b2: with that
             threshold at 0.6 / 2 blocks an SM (poisson._PACKED_TILE_SMALL_BLOCKS, default 1); ptsb128: 128 threads
             a block on every tiled level (poisson._PACKED_TILE_BLOCK_DIM, default 256). The session's recorded runs
             (benchmarks/data/h100_2026-12-22_s19_ab_small_tiles_*.json) ran before the side search, with one fixed
             small side each (pts32 there: what pts0 is now)
  b256t      the block V-cycle from levels of <= 256 cells a slice, the levels above it from 30^2 cells by packed
             tiles (120^2's 30^2 level, 256^2's 32^2); rb1, rb2: the norms' reductions with 1 / 2 blocks an SM
             (poisson._REDUCE_BLOCKS_PER_SM, default 4)
  s18        the four as before 2026-12-22 (2048 lanes, update_cells_stamped, measure_regions_cells, tiles of 32)
  s19        the nineteenth session's defaults: V(1,1) on the finest level (V(2,2) below it) and the finest level by
             packed tiles only from 128^2 cells a slice (the default since 2026-12-22: V(1,2), packed tiles from 100^2,
             PoissonConfig.post_smooth, poisson._PACKED_TILE_MIN_CELLS); ptf0: the finest level's tiles always of 32
             (poisson._PACKED_TILE_FINEST_BLOCKS 0; default: smaller where 32 gives under 3 blocks an SM, 24 at 120^2)
  coarse4    the coarsest level's former fixed 4 SOR sweeps (2026-12-13 12:50 UTC to 2026-12-22; the default since:
             about half its side, poisson.coarsest_sweeps: 8 at 120^2, whose coarsest level is 15^2; 4 at 256^2
             and 512^2); coarse8: at least 8
  gcr        PoissonConfig(acceleration="gcr"): each cycle one GCR(4) iteration preconditioned by the V-cycle
  s11, s12, s21  1 + 1 / 1 + 2 / 2 + 1 smoothing sweeps (on the finest level and, given so, below it too: s11 is
             V(1,1) everywhere, unlike the default's 2 + 2 below)
  cs1, cs2, cs3  1 + 1 / 2 + 2 / 3 + 3 smoothing sweeps on the levels below the finest (cs12 / cs21: 1 + 2 /
             2 + 1; PoissonConfig.coarse_pre_smooth/coarse_post_smooth; default 2 + 2 since 2026-12-22); s11cs2 /
             s11cs12: 1 + 1 on the finest, 2 + 2 / 1 + 2 below; cs2t: cs2 with packed tiles on the coarse levels
             from 50^2 cells a slice (poisson._PACKED_TILE_MIN_COARSE_CELLS: 120^2's 60^2 level), t1: those tiles
             alone; cs2c8, cs2tc8: with at least 8 coarsest sweeps. Since 2026-12-22 the default is cs2t (2 + 2
             below the finest level on both devices, those tiles from 50^2 cells: cs2, cs2t and t1 are then the
             default); v11: CUDA's former default (V(1,1)
             everywhere, the coarse levels by per-cell launches, the finest level's tiles from 128^2 cells), cs2p:
             2 + 2 by per-cell launches
  s22, s3    2 + 2 / 3 + 3 smoothing sweeps (PoissonConfig.pre_smooth/post_smooth; default 1 + 2 on the finest
             level up to 2^23 finest cells and 1 + 1 beyond since 2026-12-22, 1 + 1 on CUDA from 2026-12-13
             22:40 UTC, 2 + 2 before)
  unpacked, packed  the per-cell levels' rows rebuilt in every pass / packed once a frame on both devices
             (default: packed on CUDA only, poisson._PACKED_ROWS)
  split2, nosplit  coarse arms by a thread an arm from cells of 2 finest cells a side / never (default 4)
  bits2, nobits  coarse arms' first changes of side from the sign bits from cells of 2 finest cells a side (by a
             thread an arm there: the per-cell kernel never reads the bits) / never
             (every sample walked, no sign-bits launch; default from 4, poisson._ARMS_BITS_FROM); notiled: no tiled
             coarse arms (a thread an arm on every level from 4 finest cells a side); bits2notiled: both
  rhsrows0   the finest level's packed rows by a pack_block_level launch of their own (default: written by
             assemble_rhs, poisson._FUSED_RHS_ROWS)
  map2       the mapping's convolution and update as two launches (mapping._FUSED_CONVOLUTION; default on CUDA:
             one)
  uncapped   every coarse_arms / coarse_arms_split launch uncapped (poisson._ARMS_CAPPED_FROM; default: the capped
             twins from 2^18 threads a launch)
  tiles0, tiles1, tiles2  the first 0 / 1 / 2 coarse levels' phi and arms (and the sign bits) by coarse tiles
             (poisson._COARSE_TILE_LEVELS; default 3: one launch for the 2-, 4- and 8-cell levels); tiles0: a
             coarsen_clearance and a coarse-arms launch a level and a sign_bits launch; tr64, tr80: their kernel
             under a cap of 64 / 80 registers (poisson._COARSE_TILE_REGISTERS), tr64b128 / tr64b512: 64 with 128 /
             512 threads a block (default 256), tiles2r64: two levels under 64
  arms8, arms4  coarse arms by the tiled kernel from coarse cells of 8 / 4 finest cells a side (default 16)
  c2, c3     2 / 3 V-cycles (each with its norms and check) per iteration of the convergence loop
  tol3, tol9 tolerance 1e-3 / 1e-9 instead of 1e-6: fewer / more V-cycles, so the frame's cost per V-cycle is the
             slope between them
  fused      the prolongation inside the first post-smoothing sweep (poisson._FUSED_PROLONG; default: its own
             launch before them)
  rb8, rb16, rbfull  the reductions over every cell (residual norms, region statistics) with at most 8 / 16 blocks
             an SM / one cell a thread (default 4 blocks an SM, poisson._REDUCE_BLOCKS_PER_SM; 8 before
             2026-12-13 22:30 UTC); rb4: 4
  bshared, bglobal  the block V-cycle's u and b in shared memory / in global scratch (poisson._BLOCK_SHARED;
             default shared since 2026-12-14 02:30 UTC)
  lanes1, lanes2, lanes4, lanes8  the element-wise kernels with 1 / 2 / 4 / 8 cells a thread
             (poisson._CUDA_CELLS_PER_THREAD; default 4 since 2026-12-14 02:30 UTC, 1 before)
  ptile8, ptile16, ptile32  the per-cell levels' smoothing steps by packed tiles of 8 / 16 / 32 cells a side, the
             restriction and prolongation fused in (poisson._PACKED_TILES; default 32 from 128^2 cells a slice since
             2026-12-14 02:50 UTC, from 100^2 since 2026-12-22, smaller on the finest level where 32 gives under 3
             blocks an SM, poisson._PACKED_TILE_FINEST_BLOCKS), ptile0: none (the per-cell launches); ptile16t128, ptile32t512: with 128 / 512
             threads a block (default 256); ptile32m16k, ptile32m64k: only on finest levels of at least 128^2 /
             256^2 cells a slice (poisson._PACKED_TILE_MIN_CELLS; the coarse levels keep their own threshold,
             50^2 since 2026-12-22)
  ptile120   packed tiles from 100^2 cells a slice on the finest level (120^2's too; the default since
             2026-12-22, so now the same as default); ptile120m50: from 50^2 (the coarse levels from 50^2 by default
             since 2026-12-22)
  cpusteps   (the CPU) a V-cycle as two launches a level (a step and its restriction, the prolongation and a step,
             a thread a slice each) instead of one launch a thread a slice through every level
             (poisson._CPU_SLICE_VCYCLE); cpusplit: three launches a level (sweeps, restriction, prolongation;
             poisson._CPU_FUSED_STEPS off too); cpuwarpnorms: the CPU's norms over the cells off the plain-cell mask
             by Warp code instead of C++ (poisson._CPU_NATIVE_OFF_MASK); cpuold: all three off; cpunorms0: the
             residual norms a launch of their own after the V-cycle a slice at a time (poisson._CPU_SLICE_NORMS off)
  grid       every V-cycle of the convergence loop one persistent launch (poisson._GRID_VCYCLE; grid barriers), with
             V(1,1) on every level (the grid V-cycle takes one pair of counts: not the default's)
  tile       the tile smoother on the large levels (one launch per smoothing step, restriction and norms fused)
  tile_t512  ... with 512 threads a block; tile_s3: with 3 + 3 sweeps; tile_t32: 32 x 32 tiles (512 threads;
             ~51 KB of shared memory, above the 48 KB gate: falls back to per-cell sweeps unless
             poisson._TILE_SHARED_BYTES is raised)
A ``:cold`` suffix (``default:cold``) times cold frames: the solver is reset before every frame
(``PoissonSafetyFunction.reset``: no warm start, so the full-multigrid start runs; dh/dt starts over), and,
with ``AB_BASE=DIR`` (a directory holding an older ``layered_safety`` package with its ``kernels`` inside;
cuda_check.sh makes one from BASE), the same loop run on that code in a subprocess ("base").

    python benchmarks/ab_poisson_cuda.py            # AB_SIZES=120,256,512 (default and "all": 120,256), AB_VARIANTS=a,b

Prints a table; writes ``$OUT/ab.json`` (or ``/tmp/ab.json``).
"""
import contextlib
import json
import os
import subprocess
import sys
import time

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING

TILE = {"_TILE_SMOOTHER": "cuda"}
VARIANTS = {"default": {},
            "percell": {"_BLOCK_CELLS": {"cuda": 0, "cpu": 0}},
            "b64": {"_BLOCK_CELLS": {"cuda": 64, "cpu": 64}},
            "b256": {"_BLOCK_CELLS": {"cuda": 256, "cpu": 256}},
            "g4k": {"_BLOCK_CELLS": {"cuda": 4096, "cpu": 4096}},
            "g16k": {"_BLOCK_CELLS": {"cuda": 16384, "cpu": 16384}},
            "gall": {"_BLOCK_CELLS": {"cuda": 1 << 30, "cpu": 1 << 30}, "_SLICE_BLOCK_DIM": 256},
            "t256": {"_SLICE_BLOCK_DIM": 256},
            "t512": {"_SLICE_BLOCK_DIM": 512},
            "gall512": {"_BLOCK_CELLS": {"cuda": 1 << 30, "cpu": 1 << 30}, "_SLICE_BLOCK_DIM": 512},
            "gall1024": {"_BLOCK_CELLS": {"cuda": 1 << 30, "cpu": 1 << 30}, "_SLICE_BLOCK_DIM": 1024},
            "coarse4": {"_COARSEST_SWEEPS_FRACTION": 0.0},
            "coarse8": {"_COARSEST_SWEEPS_MIN": 8},
            "held": {"_BLOCK_HELD_SWEEPS": True},
            "unheld": {"_BLOCK_HELD_SWEEPS": False},
            "noregtiles": {"_REGIONS_IN_TILES": False, "_COARSE_TILE_REGISTERS": None},
            "regtiles96": {"_COARSE_TILE_REGISTERS": None},
            "nomaptiles": {"mapping._TILED_CONVOLUTION": {"cuda": False, "cpu": False}},
            **{f"scatter{lanes}": {"_SCATTER_LANES": lanes} for lanes in (256, 1024, 2048, 8192)},
            "pts0": {"_PACKED_TILE_SMALL_BLOCKS": 0},
            **{f"pts{side}": {"_PACKED_TILE_SMALL": {"cuda": side, "cpu": None}} for side in (12, 20)},
            "pts16b06": {"_PACKED_TILE_SMALL_BLOCKS": 0.6}, "pts16b2": {"_PACKED_TILE_SMALL_BLOCKS": 2.0},
            "ptsb128": {"_PACKED_TILE_BLOCK_DIM": 128},
            "b256t": {"_BLOCK_CELLS": {"cuda": 256, "cpu": 256}, "_PACKED_TILE_MIN_COARSE_CELLS": 900},
            "rb1": {"_REDUCE_BLOCKS_PER_SM": 1}, "rb2": {"_REDUCE_BLOCKS_PER_SM": 2},
            "s18": {"_REGIONS_IN_TILES": False, "_COARSE_TILE_REGISTERS": None, "_SCATTER_LANES": 2048,
                    "mapping._TILED_CONVOLUTION": {"cuda": False, "cpu": False},
                    "_PACKED_TILE_SMALL_BLOCKS": 0},
            "s19": {"config": {"pre_smooth": 1, "post_smooth": 1, "coarse_pre_smooth": 2, "coarse_post_smooth": 2},
                    "_PACKED_TILE_MIN_CELLS": 128 * 128},
            "ptf0": {"_PACKED_TILE_FINEST_BLOCKS": 0.0},
            "gcr": {"config": {"acceleration": "gcr"}},
            "s11": {"config": {"pre_smooth": 1, "post_smooth": 1}},
            "s12": {"config": {"pre_smooth": 1, "post_smooth": 2}},
            "s21": {"config": {"pre_smooth": 2, "post_smooth": 1}},
            "s22": {"config": {"pre_smooth": 2, "post_smooth": 2}},
            "s3": {"config": {"pre_smooth": 3, "post_smooth": 3}},
            "cs2": {"config": {"coarse_pre_smooth": 2, "coarse_post_smooth": 2}},
            "cs3": {"config": {"coarse_pre_smooth": 3, "coarse_post_smooth": 3}},
            "cs1": {"config": {"coarse_pre_smooth": 1, "coarse_post_smooth": 1}},
            "cs12": {"config": {"coarse_pre_smooth": 1, "coarse_post_smooth": 2}},
            "cs21": {"config": {"coarse_pre_smooth": 2, "coarse_post_smooth": 1}},
            "s11cs12": {"config": {"pre_smooth": 1, "post_smooth": 1, "coarse_pre_smooth": 1, "coarse_post_smooth": 2}},
            "s11cs2": {"config": {"pre_smooth": 1, "post_smooth": 1, "coarse_pre_smooth": 2, "coarse_post_smooth": 2}},
            "cs2t": {"config": {"coarse_pre_smooth": 2, "coarse_post_smooth": 2},
                     "_PACKED_TILE_MIN_COARSE_CELLS": 50 * 50},
            "cs2c8": {"config": {"coarse_pre_smooth": 2, "coarse_post_smooth": 2}, "_COARSEST_SWEEPS_MIN": 8},
            "cs2tc8": {"config": {"coarse_pre_smooth": 2, "coarse_post_smooth": 2},
                       "_PACKED_TILE_MIN_COARSE_CELLS": 50 * 50, "_COARSEST_SWEEPS_MIN": 8},
            "t1": {"_PACKED_TILE_MIN_COARSE_CELLS": 50 * 50},
            "v11": {"config": {"pre_smooth": 1, "post_smooth": 1, "coarse_pre_smooth": 1, "coarse_post_smooth": 1},
                    "_PACKED_TILE_MIN_COARSE_CELLS": None, "_PACKED_TILE_MIN_CELLS": 128 * 128},
            "cs2p": {"config": {"coarse_pre_smooth": 2, "coarse_post_smooth": 2}, "_PACKED_TILE_MIN_COARSE_CELLS": None},
            "cs12t": {"config": {"coarse_pre_smooth": 1, "coarse_post_smooth": 2},
                      "_PACKED_TILE_MIN_COARSE_CELLS": 50 * 50},
            "unpacked": {"_PACKED_ROWS": {"cuda": False, "cpu": False}},
            "packed": {"_PACKED_ROWS": {"cuda": True, "cpu": True}},
            "split2": {"_ARMS_SPLIT_BLOCK": 2},
            "bits2": {"_ARMS_BITS_FROM": {"cuda": 2, "cpu": 2}, "_ARMS_SPLIT_BLOCK": 2},
            "nobits": {"_ARMS_BITS_FROM": {"cuda": 1 << 30, "cpu": 1 << 30}},
            "notiled": {"_ARMS_TILED_BLOCK": 1 << 30},
            "rhsrows0": {"_FUSED_RHS_ROWS": False},
            "map2": {"mapping._FUSED_CONVOLUTION": {"cuda": False, "cpu": False}},
            "uncapped": {"_ARMS_CAPPED_FROM": 1 << 62},
            "bits2notiled": {"_ARMS_BITS_FROM": {"cuda": 2, "cpu": 2}, "_ARMS_SPLIT_BLOCK": 2,
                             "_ARMS_TILED_BLOCK": 1 << 30},
            "nosplit": {"_ARMS_SPLIT_BLOCK": 1 << 30},
            "tiles0": {"_COARSE_TILE_LEVELS": {"cuda": 0, "cpu": 0}},
            "tiles1": {"_COARSE_TILE_LEVELS": {"cuda": 1, "cpu": 0}},
            "tiles2": {"_COARSE_TILE_LEVELS": {"cuda": 2, "cpu": 0}},
            "tr64": {"_COARSE_TILE_REGISTERS": 64}, "tr80": {"_COARSE_TILE_REGISTERS": 80},
            "tr64b128": {"_COARSE_TILE_REGISTERS": 64, "_COARSE_TILE_BLOCK_DIM": 128},
            "tr64b512": {"_COARSE_TILE_REGISTERS": 64, "_COARSE_TILE_BLOCK_DIM": 512},
            "tiles2r64": {"_COARSE_TILE_LEVELS": {"cuda": 2, "cpu": 0}, "_COARSE_TILE_REGISTERS": 64},
            "arms8": {"_ARMS_TILED_BLOCK": 8},
            "arms4": {"_ARMS_TILED_BLOCK": 4},
            "lanes1": {"_CUDA_CELLS_PER_THREAD": 1},
            "lanes2": {"_CUDA_CELLS_PER_THREAD": 2},
            "lanes4": {"_CUDA_CELLS_PER_THREAD": 4},
            "lanes8": {"_CUDA_CELLS_PER_THREAD": 8},
            "c2": {"_CYCLES_PER_CHECK": 2},
            "c3": {"_CYCLES_PER_CHECK": 3},
            "tol3": {"config": {"tolerance": 1e-3}},
            "tol9": {"config": {"tolerance": 1e-9}},
            "fused": {"_FUSED_PROLONG": True},
            "rb4": {"_REDUCE_BLOCKS_PER_SM": 4},
            "rb8": {"_REDUCE_BLOCKS_PER_SM": 8},
            "rb16": {"_REDUCE_BLOCKS_PER_SM": 16},
            "rbfull": {"_REDUCE_BLOCKS_PER_SM": 1 << 30},
            "ptile8": {"_PACKED_TILES": {"cuda": 8, "cpu": 0}},
            "ptile16": {"_PACKED_TILES": {"cuda": 16, "cpu": 0}},
            "ptile32": {"_PACKED_TILES": {"cuda": 32, "cpu": 0}},
            "ptile0": {"_PACKED_TILES": {"cuda": 0, "cpu": 0}},
            "cpusteps": {"_CPU_SLICE_VCYCLE": False},
            "cpusplit": {"_CPU_SLICE_VCYCLE": False, "_CPU_FUSED_STEPS": False},
            "cpuwarpnorms": {"_CPU_NATIVE_OFF_MASK": False},
            "cpuold": {"_CPU_SLICE_VCYCLE": False, "_CPU_FUSED_STEPS": False, "_CPU_NATIVE_OFF_MASK": False},
            "cpunorms0": {"_CPU_SLICE_NORMS": False},
            "ptile16t128": {"_PACKED_TILES": {"cuda": 16, "cpu": 0}, "_PACKED_TILE_BLOCK_DIM": 128},
            "ptile32t512": {"_PACKED_TILES": {"cuda": 32, "cpu": 0}, "_PACKED_TILE_BLOCK_DIM": 512},
            "ptile32m16k": {"_PACKED_TILES": {"cuda": 32, "cpu": 0}, "_PACKED_TILE_MIN_CELLS": 16384},
            "ptile32m64k": {"_PACKED_TILES": {"cuda": 32, "cpu": 0}, "_PACKED_TILE_MIN_CELLS": 65536},
            "ptile120": {"_PACKED_TILE_MIN_CELLS": 100 * 100},
            "ptile120m50": {"_PACKED_TILE_MIN_CELLS": 50 * 50},
            "grid": {"_GRID_VCYCLE": {"cuda": 1 << 40, "cpu": 0}, "config": {"pre_smooth": 1, "post_smooth": 1}},
            "bshared": {"_BLOCK_SHARED": True}, "bglobal": {"_BLOCK_SHARED": False},
            "tile": TILE, "tile_t512": {**TILE, "_TILE_BLOCK_DIM": 512},
            "tile_s3": {**TILE, "config": {"pre_smooth": 3, "post_smooth": 3}},
            "tile_t32": {**TILE, "_TILE": 32, "_TILE_BLOCK_DIM": 512}}


@contextlib.contextmanager
def apply_variant(label):
    """Inside the block the solver module's knobs are those of variant ``label``; yields the PoissonConfig fields
    the variant sets (pass them on to the config)."""
    import layered_safety.mapping as M
    import layered_safety.poisson as P

    knobs = dict(VARIANTS[label])
    config = knobs.pop("config", {})
    modules = {name: M if name.startswith("mapping.") else P for name in knobs}  # "mapping.X": a mapping knob
    attr = {name: name.removeprefix("mapping.") for name in knobs}
    saved = {name: getattr(modules[name], attr[name]) for name in knobs if hasattr(modules[name], attr[name])}
    for name, value in knobs.items():
        setattr(modules[name], attr[name], value)
    try:
        yield config
    finally:
        for name, value in saved.items():
            setattr(modules[name], attr[name], value)


def time_pipeline_graph(pipe):
    """``layered_safety.bench.frame_graph_timer`` of the tree under test; a "base" tree older than it gets the same
    timer here."""
    try:
        from layered_safety.bench import frame_graph_timer
    except ImportError:
        device = pipe.device
        start, end = wp.Event(device, enable_timing=True), wp.Event(device, enable_timing=True)
        replay = pipe._replay

        def timed_replay():
            device.stream.record_event(start)
            replay()
            device.stream.record_event(end)

        pipe._replay = timed_replay
        return lambda: wp.get_event_elapsed_time(start, end) * 1e-3
    return frame_graph_timer(pipe)


def run(label, size, K, frames, device):
    import layered_safety.poisson as P
    from layered_safety import MapConfig, PoissonConfig
    from layered_safety.bench import bench_clouds, device_name, frame_pose, stats_ms
    from layered_safety.footprint import Footprint
    from layered_safety.pipeline import PerceptionPipeline

    variant, cold = label.split(":")[0], label.endswith(":cold")
    with apply_variant("default" if variant == "base" else variant) as config:  # "base": an older tree, as it is
        cl = bench_clouds(20000, 4)
        p = PerceptionPipeline(MapConfig(size_cells=(size, size)), Footprint.go2(), PoissonConfig(num_theta=K, **config),
                               device=device)
        lat, cyc, gpu = [], [], []
        graph_seconds = time_pipeline_graph(p) if wp.get_device(device).is_cuda else None
        for k in range(frames):
            if cold:
                p.poisson.reset()
            s = time.perf_counter()
            _, f = p.update(cl[k % 4], frame_pose(k), 0.05 * (k + 1))
            wp.synchronize_device(device)
            if k >= min(5, frames // 2):
                lat.append(time.perf_counter() - s)
                cyc.append(f.diagnostics.cycles)
                if graph_seconds is not None:
                    gpu.append(graph_seconds())
        d = f.diagnostics
        return dict(grid=f"{size}x{size}x{K}", variant=label, device=device_name(wp.get_device(device)),
                    wall=stats_ms(lat), graph=stats_ms(gpu) if gpu else None, cycles_median=float(np.median(cyc)), converged=d.converged,
                    residual=d.residual, source=P.__file__)


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--one":  # subprocess mode: one record as JSON on stdout
        print("AB_JSON " + json.dumps(run(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]),
                                          sys.argv[6])))
        return
    device = os.environ.get("AB_DEVICE", "cuda:0")
    frames = int(os.environ.get("AB_FRAMES", "25"))
    known = {"120": (120, 18), "256": (256, 32), "512": (512, 64)}
    chosen_sizes = os.environ.get("AB_SIZES", "120,256")
    sizes = tuple(known[s] for s in ("120,256" if chosen_sizes == "all" else chosen_sizes).split(","))
    base = os.environ.get("AB_BASE")
    out = []
    for size, K in sizes:
        chosen = os.environ.get("AB_VARIANTS")
        labels = (chosen.split(",") if chosen else list(VARIANTS)) + (["base"] if base else [])
        for label in labels:
            try:
                if label.split(":")[0] == "base":
                    env = dict(os.environ, PYTHONPATH=base + os.pathsep + os.environ.get("PYTHONPATH", ""))
                    res = subprocess.run([sys.executable, __file__, "--one", label, str(size), str(K), str(frames),
                                          device], env=env, capture_output=True, text=True, timeout=300)
                    line = [ln for ln in res.stdout.splitlines() if ln.startswith("AB_JSON ")]
                    if not line:
                        raise RuntimeError(res.stderr[-400:])
                    rec = json.loads(line[-1][8:])
                else:
                    rec = run(label, size, K, frames, device)
                out.append(rec)
                graph = f"graph {rec['graph']['median_ms']:8.3f} ms  " if rec.get("graph") else ""
                print(f"{rec['grid']:12s} {label:10s} median {rec['wall']['median_ms']:8.3f} ms  p99 "
                      f"{rec['wall']['p99_ms']:8.3f} ms  {graph}cycles {rec['cycles_median']:4.1f}  converged "
                      f"{rec['converged']}  residual {rec['residual']:.1e}", flush=True)
            except Exception as exc:  # a variant that fails reports and the rest go on
                print(f"{size} {label} failed: {type(exc).__name__}: {str(exc)[:300]}", flush=True)
    with open(os.path.join(os.environ.get("OUT", "/tmp"), "ab.json"), "w") as fh:
        json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
