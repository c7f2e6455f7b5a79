r"""The Poisson safety function h(x, y, theta) over the orientation-lifted domain (issue 3).

Paper section "Geometry-Aware Poisson Safety Function", eqs. (Safe Set), (Q Poisson), (extrapolation).
:class:`PoissonSafetyFunction` owns, per world, the lifted clearance, the solution, the previous
solution and dh/dt on one Warp device, and runs the fixed launch sequence

    lifting -> forcing -> solve (multigrid or SOR) -> dh/dt -> derivatives

over every world and slice at once (``_launch``: no host reads on CUDA, capturable as one graph).

Lifting
-------
Slices theta_k = k P / K (K = ``num_theta``; P = pi for footprints symmetric under a half turn, else
2 pi). The signed clearance of slice k at cell centre c is

    phi_k(c) = min_o [ sd_F(R(theta_k)^T (p_o - c)) - r_o ]          (metres)

over obstacle discs o: every occupied cell of the map is its circumscribed disc (r_o = res/sqrt 2, so a
point robot's obstacle cells are exactly the occupied cells), :meth:`solve_discs` takes analytic discs,
:meth:`solve_clearance` a user-supplied phi (e.g. an ESDF). For occupancy maps phi is clamped to
[-clamp_cells res, +clamp_cells res] (exact inside that band, which is all the discretisation below
reads: crossings and their normals lie within two cells of the boundary); only the boundary cells of the
occupied set are swept (enough for footprints star-shaped about the origin), occupied cells get at most
-res/sqrt 2, and the sweep's values come from a per-slice table of a boundary cell's contribution at every
lattice offset (computed once; each row cut to the entries inside the band). A cell is *free* when
phi > 0 and *obstacle* when phi <= 0.

Discrete system (what the tests rebuild with scipy.sparse)
---------------------------------------------------------
Unknowns: h at every cell centre of every slice; slices are independent (the x-y Laplacian only).
For cell i and each of its four arms a (-x, +x, -y, +y) take the arm length s_a in cells and the value
v_a at its end:

* neighbour j inside the window with the same phi sign (both > 0 or both <= 0): s_a = 1, v_a = h_j;
* neighbour j of the other sign: the boundary h = 0 sits at the linear zero crossing of phi,
  s_a = phi_i / (phi_i - phi_j) in [0, 1], v_a = 0 (Shortley-Weller);
* beyond the window edge, Dirichlet border: s_a = 1/2 (h = 0 half a cell outside), v_a = 0;
* beyond the window edge, Neumann border: s_a = 1 and the arm has no term (zero normal derivative).
  A Neumann slice without any sign change of phi is solved with the Dirichlet border instead.

With w_a = 2 / (s_a (s_a + s_opposite)) along each axis (w = 1 for a regular arm), the row of cell i,
scaled by res^2, is

    sum_a w_a (v_a - h_i) = b_i = res^2 f_i,      f_i = f_free if phi_i > 0 else f_obs,

except that a cell with an arm shorter than ``min_fraction``, or with phi exactly 0, is *pinned*:
h_i = 0, b_i = 0. This is the
Shortley-Weller discretisation: second order in the boundary position for a smooth phi. A binary
occupancy map cannot give more than first order, because its staircase boundary is itself a first-order
approximation of the obstacle. Forcing, per world and slice: ``forcing="constant"``: f_free =
``forcing_value`` < 0, f_obs = -forcing_value; ``forcing="flux"``: f_free = -dh0 P_free / A_free and
f_obs = +dh0 P_obs / A_obs (divergence theorem: the mean outward slope is dh0), with A = cell count x
res^2 and P the interface length, each sign change between neighbours along axis a counting res |n_a|
with n = grad phi / |grad phi| (central differences, mean of both cells), plus, with a Dirichlet border,
res per window-edge face of a cell of that region.

Solvers
-------
The relative residual ||b - A h||_2 / ||b||_2 of the scaled system, per world over all slices, is
checked after every V-cycle (or every ``check_every`` SOR sweeps); a world stops when it is at most
``tolerance``; a solve stops at ``max_sweeps`` (fine-level sweeps) or ``max_cycles``. At each check (the first
one's interval from the initial residual), the V-cycles that the last interval's residual reduction per cycle says
cannot reach the tolerance yet skip their check (``PoissonConfig.max_skipped_checks``; the norms are a pass over
the finest grid, ~1/6 of a V-cycle on the CPU: 6-7 checks a frame become 3-4 on the bench sequence, the same
V-cycles and h; 80 checks in 20 frames from the second check on, 63 from the first, 122 V-cycles either way).
``"sor"``: red-black SOR with omega = 2 / (1 + sin(pi / max(nx, ny))) unless given. ``"multigrid"``: V-cycles with
red-black Gauss-Seidel smoothing; coarse levels re-discretise the Shortley-Weller operator, 5-point rows whose arms
are measured on the finest phi (``kernels.poisson.coarse_arms``): a coarse cell of B x B finest cells is on
the side of their mean phi (pinned where one of them is), and each of its arms is cut at the mean distance
at which its B fine lines, walked on the piecewise-linear finest phi from its centre to the neighbour's,
first change side (regions apart on the finest level stay apart on every level), else a plain link (same
side) or the crossing of the two coarse phi. The coarse domains keep the fine ones' extent: 6-7 V-cycles a
frame on the bench sequence at 120 x 120 x 18 instead of 10-11 with the former rule (pin every coarse cell
whose children have mixed signs, which shrinks the coarse domains and leaves the smooth error of the pockets
between obstacles to the smoother: ~0.3 residual reduction a cycle), 5 instead of 29 on the crowded
128 x 128 test map (CPU, 2026-12-13). The residual is restricted by summing the four children (the coarse rows are scaled by
(2 res)^2), the correction is prolonged bilinearly (cell-centred 9/16, 3/16, 3/16, 1/16, mirrored
across the window border); the coarsest level gets 2 max(nx, ny) SOR sweeps when it is the only one, else about
half its side, 4 max(nx, ny) with a Neumann border (``coarsest_sweeps``). If two V-cycles in a row shrink the
residual by less than x0.7, the solve continues with SOR and the diagnostics say ``fallback``. With ``acceleration="gcr"`` each "cycle" is one
iteration of restarted GCR(4) with that V-cycle (from a zero guess) as right preconditioner: the update
minimises ||b - A h|| over the last four preconditioned directions, per world (the mildly non-symmetric
Shortley-Weller rows need no symmetry). It costs the V-cycle plus four launches; with the coarse arms it
saves about one cycle (5-6 instead of 6-7 on the bench sequence, 5 instead of 6 on crowded random maps, CPU,
2026-12-13; before them 8-9 instead of 10-29).
``converged`` is True only when every world met the tolerance.

Devices
-------
The same arithmetic runs in several kernel forms (one Shortley-Weller row from its arms,
``kernels.poisson.sw_row``; the arms from phi on the finest level, ``cut_cell_row``, stored on the coarse levels,
``arms_row``; or the row itself packed once a frame, after the forcing: the four neighbours' weights and W,
``pack_block_level`` / ``row_weights``, so that no pass rebuilds a cut cell's row):

* on CUDA the coarse end of the hierarchy, from the first level of at most ``_BLOCK_CELLS`` (1024) cells a slice
  down, is one *block V-cycle* per launch (``slice_vcycle_kernel``): one thread block per (world, slice) keeps all those
  levels in global scratch arrays (in the SM's cache at these sizes; their packed rows written there once a
  frame) and runs their smoothing, restriction and prolongation itself, its passes separated by block barriers. A ``_BLOCK_CELLS`` of at
  least the finest level's cells makes every V-cycle one launch, the residual norms and the full-multigrid
  start included; measured slower on an H100 (one block per slice leaves most of the GPU idle);
* on CUDA the larger levels are relaxed by one thread per cell, two launches per red-black sweep, with the
  restriction, prolongation and residual norms (a block reduction) as launches of their own; the sweeps and the
  restriction read the level's plain-cell mask and packed rows (``sweep_packed``, ``restrict_residual_packed``;
  ``_Level.packed``, ``_PACKED_ROWS``): a plain cell reads one byte and its five values. The residual norms that
  decide convergence are built from phi, independently of the packed rows. The *tile smoother*
  (``tile_smoother_kernel``, off by default, see ``_TILE_SMOOTHER``) does all the sweeps of a smoothing step of
  the finest level in one launch, each block relaxing a 16 x 16 tile with a halo of 2 sweeps + 1 cells, which
  gives exactly the global red-black sweeps; its pre-smoothing launch also restricts the residual, its
  post-smoothing one adds the prolonged correction first and accumulates the residual norms: 2 launches
  instead of 10 + 2 for the finest level (coarse levels have stored arms, which its tiles do not load);
* on CUDA the per-cell levels of at least ``_PACKED_TILE_MIN_CELLS`` cells a slice (100^2; the levels below the
  finest from ``_PACKED_TILE_MIN_COARSE_CELLS``, 50^2) are smoothed by *packed tiles* instead (``packed_tile_kernel``,
  ``_PACKED_TILES``): each block copies a 32 x 32 tile of u and b (smaller where tiles of 32 would give too few
  blocks an SM: ``_PACKED_TILE_FINEST_BLOCKS`` on the finest level, ``_PACKED_TILE_SMALL`` below it) with a
  halo of 2 sweeps + 1 cells into shared memory (plus the prolonged correction), relaxes it there on the level's
  mask and packed rows, writes its tile back and restricts its residual: a level's V-cycle is two launches (u -> u2
  -> u) instead of six, with the per-cell launches' bits;
* on the CPU, where Warp runs threads one after another, every level by one thread per slice (all sweeps of a
  smoothing step in one launch) or per row, on the same plain-cell masks and packed rows (packed only off the
  mask, ``pack_level_rows``), the sweeps, restriction, prolongation and the plain cells' residual norms as row
  loops in C++ (``wp.func_native``: Warp's array indexing tests and wraps every index of every access for
  negative indices, which costs more than a cell's arithmetic there; the snippets do the Warp functions'
  operations in the same order and are tested bit for bit against them), and so are the frame's element-wise
  passes where that paid (the plain-cell masks, the coarse phi, the warm start's shift, dh/dt, the packed
  derivatives: ``*_rows`` kernels, chosen by ``_cpu_rows``); no block V-cycle there. A whole V-cycle is one launch
  of a thread a slice through every level (``vcycle_slices_packed``, ``_CPU_SLICE_VCYCLE``: slices are independent,
  so a slice's levels stay in its core's cache through the cycle), each sweep one pass down the rows
  (``relax_slice_packed``), each slice's residual norms added at the end of its V-cycle (``_CPU_SLICE_NORMS``),
  and the norms take the cells off the mask in C++ too (``off_mask_residual_squares``).
* on CUDA, with ``_GRID_VCYCLE``, each V-cycle of the convergence loop is one persistent launch instead
  (``kernels.poisson.grid_vcycle_kernel``): one block of ``_SLICE_BLOCK_DIM`` threads an SM, every block resident,
  the per-level launches' passes (their per-cell functions, ``sweep_packed_at``, ``restrict_packed_at``,
  ``prolong_at``, and the block V-cycle's body for the block level's slices) separated by grid barriers, the finest
  level's norms' partials at its end: the same V-cycles bit for bit as the per-level launches (the norms add in
  another order). A barrier that cannot complete (the blocks not all resident) times out and switches the solve to
  its SOR fallback (``diagnostics.fallback``); that launch's norms say infinity, so only SOR's certify the solve.
* on CUDA the per-cell kernels issue every load a cell may need before their first branch (``sweep_packed``,
  ``restrict_residual_packed``, ``prolong_add``, ``residual_norms_cells``, and the block V-cycle's
  ``packed_relax`` / ``packed_residual``): a launch there is latency-bound, and a load that waits on
  another (the active flag, then the mask, then the neighbours) costs a round trip to L2 (8 / 16 % of a frame's
  graph at 120^2 / 256^2 on an H200, 2026-12-13).
* on CUDA the reductions over every cell (residual norms, region statistics) launch at most
  ``_REDUCE_BLOCKS_PER_SM`` blocks an SM, each thread adding its cells in a fixed order, and the kernels whose
  heavy path is rare (a cut cell's row beside plain cells) are built with a register cap
  (``kernels.poisson.CAPPED_REGISTERS``), so an SM holds enough threads to hide the plain cells' loads. Both
  devices smooth with V(1,2) on the finest level up to ``config.POST_SMOOTH_TWO_MAX_CELLS`` cells in all (V(1,1)
  beyond it, and everywhere until 2026-12-22) and V(2,2) below it
  (``PoissonConfig.pre_smooth`` / ``post_smooth`` / ``coarse_pre_smooth`` / ``coarse_post_smooth`` None; CUDA had
  V(1,1) everywhere until 2026-12-22, which took up to 23 V-cycles on structured maps on an H100, 28 on the CPU).

The convergence loop is a ``wp.capture_while`` on a device flag (checked on the host each V-cycle on the CPU).

Time
----
Each solve keeps the previous one: the warm start (scaled by f_new / f_old per region, since h is linear
in the forcing) and dh/dt = (h0 - h_-1) / (t0 - t_-1) use the previous solution on the same world cells (the rolling window moves by whole cells; cells that entered
the window start at 0 and get dh/dt = 0). With ``dhdt_time_constant`` tau > 0, dh/dt is low-passed with
alpha = 1 - exp(-dt / tau). The first frame has dh/dt = 0. A frame whose origin is not on the previous
frame's cell lattice resets the warm start and dh/dt (``lattice_reset`` in the diagnostics).
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import threading
import time
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import warp as wp

from layered_safety.kernels import field as kfield
from layered_safety.kernels import lifting as klift
from layered_safety.kernels import poisson as kpois

from ._device import resolve_device
from .config import MapConfig, PoissonConfig
from .errors import ConfigError, InputShapeError, SolverError, TimestampError
from .field import SafetyField, _QueryCache
from .footprint import Footprint

_SLOW_RATIO = 0.7
"""A V-cycle that shrinks the residual by less than this factor counts as slow ..."""
_SLOW_LIMIT = 2
"""... and this many slow cycles in a row switch the solve to SOR."""
_CYCLES_PER_CHECK = 1
"""V-cycles (each with its residual norms and check) per iteration of the convergence loop's
multigrid loop's ``capture_while``: more amortise the loop's conditional node over several cycles; the later ones
of an iteration sit in a ``capture_if`` on the loop's condition (convergence or an SOR fallback skips them)."""
_BLOCK_CELLS = {"cuda": 1024, "cpu": 0}
"""By device kind: the coarse end of the hierarchy, from the first level of at most this many cells per slice
down, runs as one block V-cycle per launch, one thread block per (world, slice). A value at least the finest
level's cells makes every V-cycle one launch; 0: none (every level by the per-level kernels). Off on the CPU since
its packed rows' C++ row loops (2026-12-13, 120 x 120 x 18, frames interleaved): 87.1 ms a frame with every level
by the slice kernels against 95.1 ms with the block V-cycle from 30 x 30 down (same cycles)."""
_GRID_VCYCLE = {"cuda": 0, "cpu": 0}
"""By device kind: the most cells of the finest level (all worlds) up to which each V-cycle of the convergence loop
is one persistent launch (``kernels.poisson.grid_vcycle_kernel``: the per-level launches' passes separated by grid
barriers, every block resident) instead of ~20 launches; 0: never. The same passes, so the same V-cycles bit for bit
(tested on the CPU, where it runs as one thread); its residual norms add the cells in another order (per block of its
launch), so their last bits differ, and a solve whose residual lands within that rounding of the tolerance may stop a
V-cycle apart. Only where every level smooths with the finest level's counts (see ``_make_grid_vcycle``): never
under the default counts (V(2,2) below a V(1,2) finest level)."""
_BLOCK_SHARED = True
"""The block V-cycle's u and b of every level in the block's shared memory (CUDA, where they fit
``kernels.poisson.BLOCK_SHARED_BYTES``) instead of global scratch (the packed rows stay there). H100, frame graph
against global scratch in one run: 0.976 vs 0.996 ms at 120 x 120 x 18 (2026-12-14 02:20 UTC; 0.973 vs 0.992 in the
tenth session), 3.306 vs 3.320 ms at 256 x 256 x 32, 17.37 vs 17.39 ms at 512 x 512 x 64; the same bits (tested)."""
_BLOCK_HELD_SWEEPS = True
"""The block V-cycle's levels of several sweeps in a row (the coarsest level's, ``coarsest_sweeps``, or any block
level's with ``pre_smooth`` / ``post_smooth`` >= 2) whose cells of one colour fit the block (not the grid V-cycle,
``_GRID_VCYCLE``, whose kernel keeps ``slice_smooth``), with each thread's two rows (W, weights, b) loaded once into
registers for all the sweeps (``kernels.poisson.slice_smooth_held``), so a pass reads only u; with the default
2 + 2 sweeps below the finest level that is every block level's smoothing too (at 120 x 120 x 18 the 30 x 30 level
and the 15 x 15 coarsest one). The same bits (``tests/test_poisson.py::test_held_coarsest_sweeps_give_the_same_bits``,
CUDA only: Warp runs a block as one thread on the CPU, where only a level of one cell a colour takes the held
form). Frame graphs (``benchmarks/ab_poisson_cuda.py``, 2026-12-22, each comparison in one call): NVIDIA H200 with
V(1,1) everywhere (only the coarsest level held; variant ``held`` against the rows read every pass) 0.879 / 0.882
against 0.918 / 0.915 ms warm and 0.939 against 0.988 ms cold at 120 x 120 x 18 (coarsest level 15 x 15, 8 sweeps),
2.679 / 2.673 against 2.675 / 2.678 ms at 256 x 256 x 32 (4 x 4, 4 sweeps: nothing to gain); H100 with the final
defaults (variant ``unheld``) 0.893 / 0.890 against 0.943 ms at 120 x 120 x 18, 2.722 / 2.723 against 2.772 ms at
256 x 256 x 32. Compiled for sm_90 it takes the whole 64-register bound (59 without)."""
_GRID_BLOCKS_PER_SM = 1
"""Blocks of ``_SLICE_BLOCK_DIM`` threads an SM of the grid V-cycle's launch: 1, the most an SM holds at the kernel's
64 registers a thread (more: blocks that wait for others to finish, so its barriers time out; a test does that)."""
_SLICE_BLOCK_DIM = 1024
"""Threads per block of the block V-cycle (``kernels.poisson.slice_vcycle_kernel``; its launch bound, so the compiler
keeps to 64 registers a thread; 256 would leave it its ~255). On an H100 (2026-12-13, benchmarks/RESULTS.md) 1024
threads with the levels in global scratch beat the former shared-memory kernel with 256: 3.85 -> 3.46 ms a frame
at 120 x 120 x 18, 13.11 -> 12.99 ms at 256 x 256 x 32 (same run). On the CPU (where Warp runs a block as one
thread) global scratch instead of shared memory is ~2 % slower (210 vs 206 ms a frame). On packed rows (fifth
session, H100, same run) 1024 / 512 / 256 threads make no difference: 1.807 / 1.786 / 1.801 ms a frame at 120^2,
6.91 / 6.85 / 6.86 ms at 256^2 (the kernel is 26 us a launch either way)."""
_BLOCK_DIM = 256
"""Threads per block of the reductions on CUDA (residual norms, region statistics, GCR's dot products)."""
_FUSED_PROLONG = False
"""On CUDA's per-cell levels, the prolongation of the coarse correction inside the first post-smoothing sweep
(``kernels.poisson.sweep_packed_corrected``: the same bits as ``prolong_add`` then ``sweep_packed``, one pass over
the level fewer a V-cycle). Opt-in: it loses (H200, 2026-12-13, frame graph with / without: 1.102 / 1.112 ms at
120 x 120 x 18, 3.78 / 3.43 ms at 256 x 256 x 32, 20.5 / 17.1 ms at 512 x 512 x 64). Each cell of the first half
sweep prolongs five values (90 registers against the plain sweep's 32): 419 us a launch at 512 x 512 x 64 against
125 + 192 us for the sweep and the prolongation it replaces."""
_REDUCE_BLOCKS_PER_SM = 4
"""On CUDA, blocks of ``_BLOCK_DIM`` threads per SM of the device that the reductions over every cell (residual
norms, region statistics) launch at most, in all: on a larger grid each thread adds several cells, so the block
reductions and the partial sums stay few (``_reduce_blocks``). The sums are the same bits every run on one card
model; their last bits depend on the count of SMs (the cells each thread adds). 4: what fits an SM at once under
the kernels' register cap (4 x 256 threads x 64 registers = 65536). H100, 2026-12-13, frame graph with 4 / 8 / 16 / one cell a
thread: 1.102 / 1.123 / 1.122 / 1.123 ms at 120 x 120 x 18, 3.868 / 3.894 / 3.951 / 4.287 ms at 256 x 256 x 32,
21.32 / 21.28 / 21.29 / 24.77 ms at 512 x 512 x 64 (before the register cap)."""
_SCATTER_LANES = 512
"""On CUDA, threads per (world, slice, box row) of the lifting's boundary sweep; each strides over the boundary
cells (their count is known on the device only). 512 since 2026-12-22 (2048 before); H100, frame graph, 2026-12-22,
512 / 2048 / 8192 in one call: 0.884 / 0.897-0.898 / 0.932 ms at 120 x 120 x 18, 2.708-2.714 / 2.724-2.725 ms at
256 x 256 x 32, 13.12 / 13.16-13.17 ms at 512 x 512 x 64; 256 / 1024 against 2048 in the next call: 0.886 / 0.885
against 0.895 ms, 2.738 / 2.711 against 2.722-2.724 ms, 13.16 / 13.15 against 13.16-13.17 ms."""
_ARMS_TILED_BLOCK = 16
"""On CUDA, coarse levels whose cells are at least this many finest cells a side get their arms from
``coarse_arms_tiled`` (a thread block a coarse cell sharing its 4 x block fine lines) instead of ``coarse_arms`` (a
thread a cell, which would walk 4 block^2 samples one after another on the few threads of the coarsest levels),
with ``_arms_tiled_threads(block)`` threads a block."""
_ARMS_TILED_THREADS = 128
"""The most threads a block of ``coarse_arms_tiled``: a thread a fine line (4 x block of them) up to this, several
lines a thread beyond (Warp builds the kernel's module once for each block size it is launched with)."""

_PACKED_ROWS = {"cuda": True, "cpu": True}
"""By device kind: levels relaxed by per-cell launches (CUDA) or by the CPU's slice kernels sweep and restrict on
rows packed once a frame (``_Level.packed``). On the CPU their sweeps are row loops in C++ (``sweep_slices_packed``;
rows packed only off the plain-cell mask, ``pack_level_rows``). Measured on the CPU (120 x 120 x 18, 2026-12-13):
the CUDA per-cell form 298 ms a frame against 152 ms; the CPU's Warp slice and row kernels taking packed rows for
the cells off the mask 129-135 against 120 ms (the per-cell pack cost 5.6 ms, the sweeps gained nothing); the C++
row loops: see benchmarks/RESULTS.md (sixth session)."""
_CPU_ROW_KERNELS = True
"""False: the CPU runs CUDA's per-cell kernels on the packed levels (``sweep_packed``, ``restrict_residual_packed``,
``pack_block_level``), so the tests can run the CUDA wiring on the CPU."""
_CPU_SLICE_VCYCLE = True
"""On the CPU (``_CPU_ROW_KERNELS``), each V-cycle one launch of a thread a slice through every level
(``vcycle_slices_packed``): a slice's levels stay in its core's cache through the cycle; False: a launch a step
(``_CPU_FUSED_STEPS``). The same values."""
_CPU_SLICE_NORMS = True
"""With ``_CPU_SLICE_VCYCLE``, each slice's residual norms added at the end of its V-cycle, while its finest level
is still in its core's cache, instead of a launch of their own (``residual_norms_slices``): the same bits, and the
same skipped checks (``PoissonConfig.max_skipped_checks``)."""
_CPU_FUSED_STEPS = True
"""On the CPU's packed levels (``_CPU_ROW_KERNELS``), each smoothing step and its restriction (or the prolongation
and the step after it) one launch of a thread a slice (``smooth_restrict_slices_packed``,
``prolong_smooth_slices_packed``), so a slice is restricted (or relaxed) while it is still in its core's cache;
False: three launches (sweeps, restriction, prolongation), the same values."""
_CPU_NATIVE_OFF_MASK = True
"""The CPU's residual norms take the cells off the plain-cell mask (their rows from phi) in C++
(``off_mask_residual_squares``, the Warp functions' operations in the same order: the same bits, tested) instead of
Warp code, which tests and wraps every index (120 x 120 x 18, bench map, 25 k of 259 k cells off the mask: 1.27 ms
a norms launch, 0.61 of it the plain cells)."""
_CUDA_CELLS_PER_THREAD = 4
"""On CUDA, cells of a row each thread of the element-wise kernels takes (strided, so a warp's loads stay
coalesced; ``_lanes``). 1: a thread a cell. More spread a thread's index arithmetic over more cells. H100,
2026-12-14 02:20 UTC, frame graph with 1 / 2 / 4 cells a thread in one run: 0.996 / 0.991 / 0.993 ms at
120 x 120 x 18, 3.320 / 3.266 / 3.253 ms at 256 x 256 x 32, 17.39 / 16.93 / 16.70 ms at 512 x 512 x 64 (-4 %);
the same bits (a test compares them)."""
_FUSED_RHS_ROWS = True
"""The finest level's packed rows (where it has them and its rows are not the CPU's C++ ones) written by the
right-hand side's launch (``kernels.poisson.assemble_rhs`` with ``pack``), from the loads it makes anyway, instead
of a ``pack_block_level`` launch of their own. The same rows."""

_ARMS_BITS_FROM = {"cuda": 4, "cpu": 4}
"""Coarse levels whose cells are at least this many finest cells a side find their arms' first changes of side in the
finest phi's sign bits (``kernels.poisson.sign_bits``, ``walk_line``); below it their walks load every sample
(``walk_samples``). Both give the same bits."""

_COARSE_TILE_LEVELS = {"cuda": 3, "cpu": 0}
"""By device kind: the first this many coarse levels (at most 3: cells of 2, 4 and 8 finest cells a side) get their
phi and arms, and the finest phi its sign bits, from one launch of coarse tiles
(``kernels.poisson.coarse_tiles_kernel``: a block a 32 x 32 tile of the finest phi in shared memory) instead of a
``coarsen_clearance`` and a coarse-arms launch a level and a ``sign_bits`` launch; the same values bit for bit
(tested). 0: the per-level launches. H100, 2026-12-22, frame graph against 0 in one run: 0.899 / 0.899 against
0.913 / 0.909 ms at 120 x 120 x 18, 2.752 / 2.750 against 2.811 / 2.817 ms at 256 x 256 x 32, 13.40 against
13.48 / 13.49 ms at 512 x 512 x 64 (its launch 494 us there, the nine it replaces ~540). Off on the CPU (not
measured there): its levels are C++ row loops, and Warp runs a tile kernel's block as one thread."""
_COARSE_TILE_BLOCK_DIM = 256
"""Threads a block of the coarse tiles (``_COARSE_TILE_LEVELS``)."""
_REGIONS_IN_TILES = True
"""Where the coarse tiles run (``_COARSE_TILE_LEVELS``), each of their blocks also adds its tile's region statistics
(``kernels.poisson.coarse_tiles_kernel`` with ``regions``: ``region_terms`` on the tile in shared memory), and
``reduce_region_stats`` sums the tiles' partials, instead of a ``measure_regions_cells`` pass over the finest phi
(CUDA; the CPU's row kernel ``measure_regions`` where it runs the tiles, in tests). The same statistics up to the
order of their float32 sums (tested against the row kernel), so the forcing and h may differ in their last bits.
The default since 2026-12-22, under the tiles' register cap of 80 (``_COARSE_TILE_REGISTERS``; uncapped, sm_90
takes 96 with the statistics and 80 without). H100, frame graph against the ``measure_regions_cells`` pass in one
run: 0.889 against 0.897 / 0.898 ms warm and 0.958 against 0.960 / 0.959 ms cold at 120 x 120 x 18, 2.715 against
2.724 / 2.725 ms at 256 x 256 x 32, 13.12 against 13.16 / 13.17 ms at 512 x 512 x 64 (``measure_regions_cells`` took
196 us at 512^2 in an H200 profile); uncapped (96 registers) it lost: 0.900, 2.745 and 13.26 ms. The profile
charges the statistics' work to the lifting then (``bench._STAGE_OF_KERNEL``)."""
_COARSE_TILE_REGISTERS = 80
"""``cuda_max_registers`` of the coarse tiles' kernel (None: the compiler's choice, 96 with the region statistics
and 80 without on sm_90; see ``_REGIONS_IN_TILES``)."""

_ARMS_SPLIT_BLOCK = 4
"""On CUDA, coarse levels below ``_ARMS_TILED_BLOCK`` whose cells are at least this many finest cells a side get their
arms from ``coarse_arms_split`` (a thread an arm) instead of ``coarse_arms`` (a thread a cell)."""
_ARMS_CAPPED_FROM = 1 << 20
"""On CUDA, ``coarse_arms`` / ``coarse_arms_split`` launches of at least this many threads take their twins built
under the register cap (``kernels.poisson.coarse_arms_capped``, ``coarse_arms_split_capped``; the same bits): for
one world, the 512 x 512 x 64 grid's levels 1-3 (the count is of threads, so several worlds of a smaller grid take
them too). One launch inside a graph, uncapped / capped at 64 registers, us: H200,
2026-12-22, 512 x 512 x 64, levels 1-3 (4.2 M, 4.2 M, 1 M threads) 314.9 / 222.0, 206.7 / 142.1, 86.9 / 65.1;
256 x 256 x 32 (524 k, 524 k, 131 k threads) 57.3 / 49.4, 47.2 / 41.8, 31.9 / 30.9, but on an H100 57.3 / 54.0,
47.2 / 47.6, 31.8 / 31.0, and its frame graph 3.015-3.019 ms uncapped against 3.020-3.027 capped there (five
alternations, 40 frames each); 120 x 120 x 18 (65 k, 65 k, 16 k threads; H200) 10.8 / 14.0, 11.5 / 15.3,
16.1 / 18.6. H100 frame graph at 512 x 512 x 64: 14.79-14.80 ms with the capped twins, 14.96 ms without."""
_NO_LOCK = contextlib.nullcontext()
_CPU_TILE_LOCK = threading.Lock()
"""Tile kernels (block V-cycle, tile smoother) never run on two CPU threads at once (``cpu_threads``): two at once
crashed the process here (a segmentation fault inside the block V-cycle; Warp's CPU tile storage is apparently not
per thread)."""
_PACKED_TILES = {"cuda": 32, "cpu": 0}
"""By device kind: the side (cells, even) of the tiles of ``kernels.poisson.packed_tile_kernel``, which smooths a
per-cell level on its packed rows with the restriction (pre-smoothing) or the prolongation (post-smoothing) fused
in, one launch each (two a level a V-cycle instead of six at V(1,1)), on the levels of at least
``_PACKED_TILE_MIN_CELLS`` cells a slice; 0: the per-cell launches everywhere. The same bits (tested). H100,
2026-12-14 ~02:45 UTC, frame graph, per-cell launches / tiles of 32 on every per-cell level / tiles of 32 from
128 x 128 cells a slice, one run: 0.989 / 1.006 / 0.983 ms at 120 x 120 x 18 (its levels are below 128^2: no
tiles), 3.278 / 3.148 / 3.132 ms at 256 x 256 x 32, 16.70 / 15.22 ms / (from 256^2) 15.23 ms at 512 x 512 x 64
(-9 %; the finest level from 100^2 cells since 2026-12-22, see ``_PACKED_TILE_MIN_CELLS``). Tiles of 16 lost
everywhere (1.165 / 5.20 / 31.5 ms with the kernel's first form), 512 threads a block
too; loading two cells a thread before storing either spilled under the register cap and lost (3.69 ms at
256^2). CPU (tests): only with ``_CPU_ROW_KERNELS`` False (the CUDA kernels' wiring on the CPU)."""
_PACKED_TILE_SMALL = {"cuda": 16, "cpu": None}
"""By device kind: the largest side (cells, even; None: no small tiles) of the packed tiles on a level below the
finest whose launch would have fewer than ``_PACKED_TILE_SMALL_BLOCKS`` blocks an SM with ``_PACKED_TILES``'s side;
such a level takes the largest even side from this one down to half of it that divides its sides (this one where
none does): 120 x 120 x 18's 60 x 60 level (72 blocks of 32 x 32 on 132 SMs) tiles of 12 (450 blocks), 256 x 256 x
32's 64 x 64 level (128 blocks) tiles of 16 (512). Smaller tiles relax more halo cells for each tile cell ((16 +
10)^2 / 16^2 = 2.6 at 2 + 2 sweeps, 1.7 for 32), so they pay only where the larger ones leave SMs idle. The default
since 2026-12-22; H100, frame graph in one run against tiles of 32 there, each variant with one fixed small side
(before the side was searched for): 0.805 (tiles of 12 on the 60^2 level) /
0.817-0.819 (16) / 0.820 (20) against 0.865-0.868 ms warm and 0.877 (16) against 0.930 ms cold at 120 x 120 x 18;
2.640-2.644 (16) / 2.671 (20) / 2.767 (12, which does not divide 64) against 2.694-2.699 ms warm and 3.104 against
3.182 ms cold at 256 x 256 x 32; at 512 x 512 x 64 no level has so few blocks (with the threshold at 2 blocks an SM,
its 64^2 level's 256 blocks in tiles of 16: 13.05 against 13.00 / 13.01 ms). H200, tiles of 10 / 12 / 16 / 20 / 30
/ 32 on every level below the finest at 120 x 120 x 18: 0.856 / 0.800 / 0.808 / 0.805 / 0.841 / 0.853-0.855 ms,
and tiles of 16 there lost at 256 x 256 x 32 (2.834 against 2.651-2.655 ms: its 128^2 level has 512 blocks of 32)
and 512 x 512 x 64 (15.00 against 12.84 ms)."""
_PACKED_TILE_SMALL_BLOCKS = 1.0
"""Blocks an SM below which a level below the finest takes ``_PACKED_TILE_SMALL``'s tiles (see there; the CPU counts
one SM)."""
_PACKED_TILE_BLOCK_DIM = 256
"""Threads per block of ``packed_tile_kernel``."""
_PACKED_TILE_MIN_CELLS = 100 * 100
"""Packed tiles (``_PACKED_TILES``) on the finest level only from this many cells a slice (128^2 until 2026-12-22):
below it a tile launch has too few blocks to hide its passes' latency. At 120 x 120 x 18 with V(1,1) the per-cell
launches were as fast or faster (see ``_PACKED_TILES``); with the V(1,2) of 2026-12-22 (``PoissonConfig.post_smooth``)
the tiles' second post-smoothing sweep costs less than two per-cell launches: H100, frame graph, one call, 0.739 ms
(tiles of 24, ``_PACKED_TILE_FINEST_BLOCKS``) / 0.754 (30) / 0.763 (32) against 0.761 ms by per-cell launches (6
V-cycles each). The levels below the finest, with their 2 + 2 sweeps, have their own threshold."""
_PACKED_TILE_FINEST_BLOCKS = 3.0
"""Blocks an SM below which the finest level's packed tiles take a smaller side: the largest even one from
``_PACKED_TILES``'s down to three quarters of it that divides the level's sides and gives at least this many blocks
an SM (``_PACKED_TILES``' side where none does): 120 x 120 x 18's tiles of 32 (288 blocks on 132 SMs, the last row and
column of tiles 24 wide) become 24 (450). H100, frame graph, one call, V(1,2) on the finest level: 0.739 ms with
tiles of 24 against 0.754 (30: 288 blocks) and 0.763 ms (32); with V(1,1): 0.798-0.803 (24) against 0.816 (32),
0.813 (30), 0.855 (20), 0.871 ms (16), so smaller sides than three quarters lose. 256 x 256 x 32 and larger keep 32
(2048 blocks)."""
_PACKED_TILE_MIN_COARSE_CELLS = 50 * 50
"""The same threshold for the levels below the finest (None: ``_PACKED_TILE_MIN_CELLS``): from 50^2 cells a slice
(120 x 120's 60 x 60 level, 256 x 256's 64 x 64), where the default 2 + 2 sweeps below the finest level
(``PoissonConfig.coarse_pre_smooth``) make a tile's second sweep cheap. H100, 2026-12-22, frame graph with these
tiles / with the per-cell launches on those levels (2 + 2 either way): 0.892 / 0.922 ms warm and 0.960 / 0.988 ms
cold at 120 x 120 x 18, 2.721 / 2.748 ms at 256 x 256 x 32, 13.16 / 13.20 ms at 512 x 512 x 64 (2026-12-14, 2 + 2:
0.981 against 1.011 ms at 120^2)."""
_TILE = 16
"""Side of the tile smoother's tiles, cells (each block relaxes a (tile + 4 sweeps + 2)^2 region)."""
_TILE_BLOCK_DIM = 256
"""Threads per block of the tile smoother (0: one per cell of its (tile + 4 sweeps + 2)^2 region, at most 512:
the kernel needs 128 registers a thread, and a block has 65536)."""
_TILE_SHARED_BYTES = 48 * 1024
"""The tile smoother is used only where its shared memory (``tile_shared_bytes``) fits this."""
_TILE_SMOOTHER = "never"
"""Where the finest level (when it is above the block level) is smoothed by ``kernels.poisson.tile_smoother_kernel``
(see ``_vcycle``): "cuda" (CUDA devices), "always" (also the CPU: tests) or "never". Off by default: on an H100
(2026-12-13, benchmarks/RESULTS.md) the per-cell sweep launches were faster (4.7 vs 7.4 ms a frame at
120 x 120 x 18, 13.7 vs 35.5 ms at 256 x 256 x 32), measured before the plain-cell fast path of
``cut_cell_row`` removed most of the tile kernel's divisions and before it served only the finest level; not
re-measured since."""
_COARSEST_SWEEPS_PER_CELL = 2
"""SOR sweeps of a single-level solve's only level per cell of its larger side."""
_COARSEST_SWEEPS_MIN = 4
_COARSEST_SWEEPS_FRACTION = 0.5
"""In a V-cycle of two or more levels the coarsest level (side n cells, the larger) gets
max(``_COARSEST_SWEEPS_MIN``, ceil(``_COARSEST_SWEEPS_FRACTION`` n)) SOR sweeps, at most 2 n, with a Dirichlet
border (a Neumann one: ``_COARSEST_SWEEPS_NEUMANN_PER_CELL``); on CUDA they are passes of the block V-cycle one
after another, or two launches each where the coarsest level is above the block level (more than ``_BLOCK_CELLS``
cells). The count grows with the coarsest side: a grid side with a large odd factor (150 = 2 x 75, 250 = 2 x 125)
keeps a coarsest level of 75^2 or 125^2 cells and 38 or 63 sweeps a V-cycle (76-126 launches on CUDA; 300-500
with a Neumann border), still fewer than the SOR fallback the former 4 sweeps led to, but the solve's largest
cost; sides of the form m 2^k with a small m (120, 128, 160, 256, 512) keep it small. Optimal SOR shrinks the
smooth error by about 1 - 2 pi / n a sweep, so n / 2 sweeps cut it ~20x, enough for the coarse-grid correction;
a fixed count does not scale with the coarsest level, which stays large where the grid's side has an odd factor (120 -> 15, 100 -> 25, 200 -> 25:
coarsening stops at odd counts). Measured 2026-12-22, cold solves to 1e-6 (``benchmarks/bench_poisson_cycles.py
--scenes open --coarsest both``), V-cycles with this rule against the former fixed 4: on the CPU an empty window
5 against 17 at 120 x 120, 6 and 5 against the SOR fallback at 100 x 100 and 200 x 200, three small boxes 7
against 9 / 7 / 13 at 100 / 120 / 200; on an H100 the same (6 against 18 empty at 120 x 120; boxes 7 / 8 / 8
against 10 / 8 / 13); 160 x 160 (coarsest 5 x 5, 4 sweeps either way) 5 and 7-8. Crowded maps and the bench
sequence are unchanged (warm 8, crowded 8-10 on the H100), the bench's cold frames need 8 instead of 9; the H100
frame graph at 120 x 120 x 18 costs 4.5 % more warm (0.939-0.941 against 0.897-0.901 ms: four more sweeps a
V-cycle inside the block V-cycle) and 3 % less cold (1.013 against 1.043 ms). (2026-12-13, the bench sequence at
120 x 120 x 18 under V(2,2): 6-7 V-cycles with 4 sweeps, 6 with 8 or 16.)"""


_COARSEST_SWEEPS_NEUMANN_PER_CELL = 4
"""A Neumann window border's coarsest level (``PoissonConfig.border="neumann"``) in a hierarchy of two or more
levels gets this many SOR sweeps per cell of its side (every slice: also those that fall back to Dirichlet for want
of an obstacle boundary; a single-level solve keeps 2 n): with only a few obstacles' Dirichlet boundaries in a box
of zero normal derivative the system is nearly singular, and its smoothest mode is the coarsest level's to solve.
Measured 2026-12-22 on the CPU (cold solves to 1e-6, one disc in the window, off-centre or central, or two; 100-160
cells a side, ``benchmarks/bench_poisson_cycles.py --scenes neumann --coarsest all``): 6-10 V-cycles with 4 n
sweeps, with the Dirichlet rule 7-27 or the SOR fallback, with the former fixed 4 up to 27 or the fallback (a
throwaway run with 2 n and n sweeps: 6-17 and 7-35). Not yet measured on a GPU, where each sweep is two passes of
the block V-cycle (~0.6 us each on an H100)."""


def coarsest_sweeps(n: int, levels: int, neumann: bool = False) -> int:
    """SOR sweeps of the coarsest level, side ``n`` cells (the larger), in a hierarchy of ``levels`` levels (see
    ``_COARSEST_SWEEPS_MIN``); ``neumann``: the window border is Neumann (``_COARSEST_SWEEPS_NEUMANN_PER_CELL``)."""
    full = _COARSEST_SWEEPS_PER_CELL * n
    if levels == 1:
        return full
    if neumann and _COARSEST_SWEEPS_NEUMANN_PER_CELL:  # (0: the Dirichlet rule, for comparisons)
        return _COARSEST_SWEEPS_NEUMANN_PER_CELL * n
    return min(full, max(_COARSEST_SWEEPS_MIN, math.ceil(_COARSEST_SWEEPS_FRACTION * n)))


_SKIP_MIN_RATE = 2.0
"""Skipped checks (``PoissonConfig.max_skipped_checks``) only after an interval whose V-cycles shrank every active
world's residual at least this much each (a slower solve checks every cycle: the SOR fallback watches it)."""
_GCR_RESTART = 4
"""Stored search directions of ``acceleration="gcr"`` (GCR(m) restarts after m iterations; measured on the crowded
128 x 128 maps: m = 2, 4, 8, 16 need 8-9, 7-8, 7-8, 7 iterations)."""


def _cell_level(lev, no_packed: tuple):
    """``lev``'s arrays as a ``kernels.poisson.CellLevel`` (the kernels that walk several levels); ``no_packed``
    (rows, diag) stands in for packed rows it does not have."""
    st = kpois.CellLevel()
    st.u, st.rhs, st.regular = lev.u, lev.rhs, lev.regular
    st.rows, st.diag = lev.packed if lev.packed is not None else no_packed
    return st


def _reduce_blocks(device, cells: int, groups: int) -> int:
    """Blocks per group (world, or world and slice) of a reduction over ``cells`` cells a group on ``device``: one
    cell a thread where that fits in ``_REDUCE_BLOCKS_PER_SM`` blocks an SM in all, else that many blocks (at least
    one a group), each thread adding several cells."""
    full = -(-cells // _BLOCK_DIM)
    budget = _REDUCE_BLOCKS_PER_SM * max(device.sm_count, 1)
    return max(1, min(full, budget // max(groups, 1)))


@dataclass
class _Level:
    nx: int
    ny: int
    resolution: float
    phi: wp.array
    u: wp.array
    rhs: wp.array
    omega: float
    regular: wp.array = None
    u2: wp.array = None  # second buffer: the tile smoother's (finest level) or the packed tiles' (_tiled_levels)
    arms: wp.array = None  # coarse levels: the stored arms of their rows (kernels.poisson.coarse_arms)
    arms_flat: wp.array = None  # CUDA: the same memory as floats [w, k, iy, 4 ix + arm] (coarse_arms_split)
    packed: tuple | None = None  # per-cell levels (_PACKED_ROWS): (rows, W) packed once a frame (kpois.sweep_packed)


def _arms_tiled_threads(block: int) -> int:
    """Threads a block of ``coarse_arms_tiled`` for coarse cells of ``block`` finest cells a side: one a fine line,
    whole warps, at most ``_ARMS_TILED_THREADS``."""
    return min(_ARMS_TILED_THREADS, max(32, 4 * block))


def tile_side(li: int, nx: int, ny: int, slices: int, side: int, small: int, sms: int) -> int:
    """The side of the packed tiles of level ``li`` (nx x ny cells, ``slices`` slices of all worlds; 0: none) for
    tiles of ``side`` and small tiles up to ``small`` (0: none) on a device of ``sms`` SMs. The finest level: ``side``,
    or where its launch would have fewer than ``_PACKED_TILE_FINEST_BLOCKS`` blocks an SM the largest even side from
    ``side`` down to three quarters of it that divides nx and ny and gives that many (``side`` where none does).
    Below the finest level: ``side``, but where a launch of ``side`` tiles would have fewer than
    ``_PACKED_TILE_SMALL_BLOCKS`` blocks an SM, the largest even side from ``small`` down to half of it that divides
    nx and ny (``small`` where none does)."""
    def blocks(s):
        return slices * -(-ny // s) * -(-nx // s)

    if not side:
        return side
    if li == 0:
        least = _PACKED_TILE_FINEST_BLOCKS * sms
        if blocks(side) >= least:
            return side
        return next((s for s in range(side, -(-3 * side // 4) - 1, -2)  # (down to ceil(3/4 side))
                     if nx % s == 0 and ny % s == 0 and blocks(s) >= least), side)
    if not small or blocks(side) >= _PACKED_TILE_SMALL_BLOCKS * sms:
        return side
    return next((s for s in range(small, small // 2 - 1, -2) if nx % s == 0 and ny % s == 0), small)


def tile_shared_bytes(sweeps: int, tile: int) -> int:
    """Shared memory of one block of the tile smoother, bytes (an upper bound of what Warp allocates: u, b
    (float64) and phi (float32) over the (tile + 4 sweeps + 2)^2 region plus a slot, the tile's residuals,
    alignment)."""
    return 20 * ((tile + 4 * sweeps + 2) ** 2 + 1) + 8 * (tile * tile + 1) + 128


class PoissonSafetyFunction:
    """h(x, y, theta) from occupancy maps for ``nworld`` robots or simulated worlds at once.

    Args:
        map_config: the grid (``size_cells``, ``resolution``); None: ``MapConfig()``.
        footprint: the robot's :class:`~layered_safety.Footprint` (``Footprint.circle(0)`` for a point robot).
        config: solver parameters; None: ``PoissonConfig()``. ``self.config`` is it with the device's smoothing
            sweeps filled in where it leaves them None (``PoissonConfig.smoothing_for``).
        device: Warp device of every buffer and launch (None: Warp's current device).
        nworld: worlds per launch (1 for one robot; :meth:`update_batch` serves more).
        use_graph: capture the launch sequence as a CUDA graph (None: on CUDA devices only).
        cpu_threads: on the CPU device, run the solve (V-cycles, SOR sweeps, norms, the cold start) on this many
            threads, each on its own range of slices (slices are independent; Warp's CPU kernels run one thread
            each and release the GIL): 1 (default) runs everything on the calling thread, "auto" one per core.
            The sweeps are the same; the residual norms are summed per thread (so they may differ in the last bits,
            and a solve at the edge of the tolerance may stop a cycle apart). GCR acceleration runs on one thread
            (its dot products span slices).
    """

    def __init__(self, map_config: MapConfig | None, footprint: Footprint, config: PoissonConfig | None = None,
                 device=None, nworld: int = 1, use_graph: bool | None = None, cpu_threads: int | str = 1):
        self.map_config = map_config if map_config is not None else MapConfig()
        if not isinstance(footprint, Footprint):
            raise ConfigError(f"footprint must be a layered_safety.Footprint, got {type(footprint).__name__}")
        self.footprint = footprint
        self.config = config if config is not None else PoissonConfig()
        if not isinstance(self.map_config, MapConfig) or not isinstance(self.config, PoissonConfig):
            raise ConfigError("map_config must be a MapConfig and config a PoissonConfig")
        if int(nworld) != nworld or nworld < 1:
            raise InputShapeError(f"nworld must be a positive integer, got {nworld!r}")
        self.device = resolve_device(device)
        self.nworld = int(nworld)
        # The smoothing sweeps a config leaves to the device (None) are fixed here: config is what this solver runs.
        cells = self.nworld * self.config.num_theta * self.map_config.nx * self.map_config.ny
        self.config = self.config.smoothing_for(self.device.is_cuda, cells)
        self.use_graph = self.device.is_cuda if use_graph is None else bool(use_graph and self.device.is_cuda)
        cfg, mc, dev, n = self.config, self.map_config, self.device, self.nworld
        nx, ny, res, K = mc.nx, mc.ny, mc.resolution, cfg.num_theta
        self.period = cfg.theta_period if cfg.theta_period is not None else (
            math.pi if footprint.symmetric_half_turn else 2.0 * math.pi)
        self.thetas = np.arange(K) * self.period / K
        self.clamp_value = cfg.clamp_cells * res

        # Footprint rotated into every slice, and the box each boundary cell sweeps.
        nv = len(footprint.vertices)
        rot = np.stack([footprint.rotated_vertices(th) for th in self.thetas]).astype(np.float32)
        reach = footprint.radius + res / math.sqrt(2.0) + self.clamp_value + res
        bbox = np.stack([rot[:, :, 0].min(1) - reach, rot[:, :, 0].max(1) + reach,
                         rot[:, :, 1].min(1) - reach, rot[:, :, 1].max(1) + reach], axis=1).astype(np.float32)
        self._num_vertices = nv
        self._verts = wp.array(rot, dtype=wp.vec2, device=dev)
        # The boundary sweep's values, once: an occupied cell's contribution at every lattice offset p - c
        # (cells) its box can reach, per slice (kernels/lifting.footprint_table), and per table row the columns
        # below the clamp; the offsets span every slice's box.
        lo = np.ceil(bbox[:, [0, 2]].min(0) / res).astype(int)  # (x, y)
        hi = np.floor(bbox[:, [1, 3]].max(0) / res).astype(int)
        self._table_origin = wp.vec2i(int(lo[0]), int(lo[1]))
        table = wp.zeros((K, int(hi[1] - lo[1] + 1), int(hi[0] - lo[0] + 1)), dtype=float, device=dev)
        wp.launch(klift.footprint_table, dim=table.shape, device=dev,
                  inputs=[res, self.clamp_value, nv, footprint.radius, self._verts, self._table_origin],
                  outputs=[table])
        below = table.numpy() < self.clamp_value
        spans = np.stack([np.where(below.any(2), below.argmax(2), 1),
                          np.where(below.any(2), below.shape[2] - 1 - below[:, :, ::-1].argmax(2), 0)], axis=2)
        self._table = table
        self._table_spans = wp.array(spans.astype(np.int32), dtype=wp.vec2i, device=dev)
        # On CUDA the boundary sweep runs one thread per (boundary cell, slice, table row): enough threads for the
        # GPU, and fewer atomics in a row per thread.
        self._split_rows = dev.is_cuda
        self._plain_min = not dev.is_cuda  # the boundary sweep's C++ minima (CPU: no concurrent threads)
        self._scatter_lanes = None  # lanes of the boundary sweep (None: see _launch; tests set a few)

        # Per-frame inputs.
        self._graphs: dict[tuple, object] = {}
        self._occ_src = None
        # Solver knobs kept off the public config (tests and tuning experiments set them): fallback criterion,
        # smoother relaxation, coarse-correction scale, full-multigrid start of cold solves.
        self._slow_ratio, self._slow_limit = _SLOW_RATIO, _SLOW_LIMIT
        self._smooth_omega = 1.0
        self._correction_scale = 1.0
        self._use_fmg = True
        self._cold_start = True
        self._occ = wp.zeros((n, ny, nx), dtype=float, device=dev)
        self._boundary_count = wp.zeros(n, dtype=int, device=dev)
        self._boundary_cells = wp.zeros((n, nx * ny), dtype=wp.vec2i, device=dev)
        self._disc_capacity = 0
        self._disc_count = wp.zeros(n, dtype=int, device=dev)
        self._discs = None
        self._disc_radii = None
        self._ensure_discs(16)
        # A frame's per-world scalars, one row a world (columns: kernels.poisson.FRAME_*), staged in one copy from a
        # pinned host buffer (each frame ends with a synchronisation, so the buffer is free again by the next).
        self._frame = wp.zeros((n, kpois.FRAME_COLUMNS), dtype=wp.float64, device=dev)
        self._frame_host = wp.zeros((n, kpois.FRAME_COLUMNS), dtype=wp.float64, device="cpu", pinned=dev.is_cuda)

        # Multigrid hierarchy; level 0 holds phi and the solution.
        self._levels: list[_Level] = []
        lx, ly, lres = nx, ny, res
        while True:
            shape = (n, K, ly, lx)
            omega = cfg.omega if (cfg.omega is not None and not self._levels) else 2.0 / (1.0 + math.sin(math.pi / max(lx, ly)))
            self._levels.append(_Level(lx, ly, lres, wp.zeros(shape, dtype=float, device=dev),
                                       wp.zeros(shape, dtype=wp.float64, device=dev),
                                       wp.zeros(shape, dtype=wp.float64, device=dev), omega))
            if lx % 2 or ly % 2 or lx // 2 < cfg.min_coarse_cells or ly // 2 < cfg.min_coarse_cells:
                break
            lx, ly, lres = lx // 2, ly // 2, 2.0 * lres
        for lev in self._levels:
            lev.regular = wp.zeros((n, K, lev.ny, lev.nx), dtype=wp.uint8, device=dev)
        for lev in self._levels[1:]:
            lev.arms = wp.zeros((n, K, lev.ny, lev.nx), dtype=wp.vec4, device=dev)
            if dev.is_cuda:  # a view of the same memory (lev.arms owns it)
                lev.arms_flat = wp.array(ptr=lev.arms.ptr, dtype=float, shape=(n, K, lev.ny, 4 * lev.nx), device=dev)
        self._no_arms = wp.zeros((1, 1, 1, 1), dtype=wp.vec4, device=dev)  # the finest level's (not read)
        # The finest phi's sides as bits along rows and columns, for the coarse arms' walks (kernels.poisson.sign_bits).
        words = -(-max(nx, ny) // kpois.SIGN_WORD_BITS)
        self._sign_bits = wp.zeros((n, K, words, ny + nx), dtype=wp.uint32, device=dev)
        # The first coarse levels' phi and arms, and the sign bits, by coarse tiles (see _COARSE_TILE_LEVELS). Their
        # bits are of the tiles' words (a word past a line's end stays 0 from here).
        self._coarse_tiles = min(_COARSE_TILE_LEVELS["cuda" if dev.is_cuda else "cpu"], len(self._levels) - 1)
        self._coarse_tiles_scratch = None
        self._regions_in_tiles = bool(self._coarse_tiles and _REGIONS_IN_TILES)  # their region statistics too
        if self._coarse_tiles:  # the kernel exists from here on
            kpois.coarse_tiles_kernel(self._coarse_tiles, _COARSE_TILE_REGISTERS, self._regions_in_tiles)
            # the CPU's region (CUDA's is in shared memory)
            cells = 1 if dev.is_cuda else kpois.coarse_tiles_cells(self._coarse_tiles)
            self._coarse_tiles_scratch = wp.zeros(cells, dtype=float, device=dev)
        top = self._levels[0]
        self._phi, self._u = top.phi, top.u
        self._coarsest_sweeps = coarsest_sweeps(max(self._levels[-1].nx, self._levels[-1].ny), len(self._levels),
                                                cfg.border == "neumann")
        # The block V-cycle serves the levels from the first one of at most _BLOCK_CELLS cells down (None: the
        # coarsest level is larger and is relaxed by the per-level kernels).
        limit = _BLOCK_CELLS["cuda" if dev.is_cuda else "cpu"]
        self._block_level = next((i for i, lev in enumerate(self._levels) if lev.nx * lev.ny <= limit), None)
        # Levels above the block level are smoothed by per-cell launches (two per sweep; the CPU: one thread per
        # slice); the finest may be smoothed by the tile smoother instead (below).
        self._cpu_rows = not dev.is_cuda and _CPU_ROW_KERNELS  # the CPU's row forms of the packed kernels
        self._tile_smoother = _TILE_SMOOTHER == "always" or (_TILE_SMOOTHER == "cuda" and dev.is_cuda)
        if tile_shared_bytes(max(cfg.pre_smooth, cfg.post_smooth), _TILE) > _TILE_SHARED_BYTES:
            self._tile_smoother = False  # too many sweeps for one block's shared memory: per-cell sweeps
        # The tile smoother serves the finest level only (its tiles take the arms from phi; coarse levels have
        # stored arms), and only where the finest level is not in the block V-cycle.
        last_smoothed = len(self._levels) - 1 if self._block_level is None else self._block_level
        self._tile_smoother = self._tile_smoother and last_smoothed > 0
        if self._tile_smoother:  # the kernels exist from here on (they load at their first, uncaptured launch)
            kpois.tile_smoother_kernel(cfg.pre_smooth, _TILE)
            kpois.tile_smoother_kernel(cfg.post_smooth, _TILE)
            self._levels[0].u2 = wp.zeros((n, K, ny, nx), dtype=wp.float64, device=dev)
        # The finest level's post-smoothing launch accumulates the residual norms of a V-cycle too (per-tile
        # partials, added in a fixed order by reduce_norms).
        self._fused_norms = self._tile_smoother
        tiles0 = -(-ny // _TILE) * -(-nx // _TILE)
        self._tile_norm_parts = wp.zeros((n, K * tiles0, 2), dtype=wp.float64, device=dev)
        self._block_kernel = None
        self._block_scratch = None
        if self._block_level is not None:
            b = self._levels[self._block_level]
            nlev = len(self._levels) - self._block_level
            cells = sum(lev.nx * lev.ny for lev in self._levels[self._block_level:])
            self._slice_block_dim = _SLICE_BLOCK_DIM  # the kernel's launch bound: launches use this one
            self._block_kernel = kpois.slice_vcycle_kernel(b.nx, b.ny, nlev, self._slice_block_dim, _BLOCK_SHARED,
                                                             _BLOCK_HELD_SWEEPS)
            self._block_scratch = (wp.zeros((n, K, cells), dtype=wp.vec4d, device=dev),
                                   wp.zeros((n, K, cells), dtype=wp.float64, device=dev),
                                   wp.zeros((n, K, cells), dtype=wp.float64, device=dev),
                                   wp.zeros((n, K, cells), dtype=wp.float64, device=dev))
            # A block level that is the finest: each V-cycle is one launch, which writes the norms' per-slice
            # partial sums too (added in a fixed order by reduce_norms).
            self._fused_norms = self._fused_norms or self._block_level == 0
            self._slice_norm_parts = wp.zeros((n, K, 2), dtype=wp.float64, device=dev)
        # The levels relaxed by per-cell launches (CUDA) or slice kernels (CPU) get their rows packed once a frame
        # (pack_block_level; the CPU's pack_level_rows, only off the plain-cell mask) beside their plain-cell masks,
        # for their sweeps and restriction (sweep_packed, restrict_residual_packed; the CPU's sweep_slices_packed,
        # restrict_residual_packed_rows): no pass rebuilds a cut-cell row from phi or arms (the finest level not
        # under the tile smoother, which reads phi). The residual norms that certify convergence stay on the rows
        # built from phi (residual_norms_cells, residual_norms_slices), so packed rows change how fast a solve
        # converges, never what counts as converged.
        if _PACKED_ROWS["cuda" if dev.is_cuda else "cpu"]:
            per_cell = self._levels if self._block_level is None else self._levels[:self._block_level]
            for li, lev in enumerate(per_cell):
                if li > 0 or not self._tile_smoother:
                    lev.packed = (wp.zeros((n, K, lev.nx * lev.ny), dtype=wp.vec4d, device=dev),
                                  wp.zeros((n, K, lev.nx * lev.ny), dtype=wp.float64, device=dev))
        # Per-cell levels on packed rows smoothed by packed tiles (see _PACKED_TILES) ping-pong between u and u2.
        kind = "cuda" if dev.is_cuda else "cpu"
        self._packed_tile = _PACKED_TILES[kind] if not self._cpu_rows else 0
        self._packed_tile_small = (_PACKED_TILE_SMALL[kind] or 0) if self._packed_tile else 0
        if self._packed_tile_small % 2:
            raise ValueError(f"poisson._PACKED_TILE_SMALL: the tile side must be even, got {self._packed_tile_small}")
        if self._packed_tile % 2:  # (a tile's red-black colours and its 2 x 2 restriction need whole coarse cells)
            raise ValueError(f"poisson._PACKED_TILES: the tile side must be even, got {self._packed_tile}")
        self._packed_tile_scratch = None
        self._tiled_levels = set()
        self._tile_sides = {}  # level -> side of its packed tiles (the levels of _tiled_levels)
        self._row_levels = None  # the CPU's levels as kernels.poisson.CellLevel structs (_slice_vcycle)
        self._no_packed = (wp.zeros((1, 1, 1), dtype=wp.vec4d, device=dev), wp.zeros((1, 1, 1), dtype=wp.float64,
                                                                                      device=dev))
        if self._packed_tile:
            # (a level whose sweeps need a tile region larger than shared memory keeps its per-cell launches)
            sides = {li: self._tile_side(li) for li, lev in enumerate(self._levels[:-1]) if lev.packed is not None}
            self._tile_sides = {li: side for li, side in sides.items() if self._packed_tile_serves(li, side)}
            self._tiled_levels = set(self._tile_sides)
            if not self._tiled_levels:
                self._packed_tile = 0
        if self._tiled_levels:
            for li in self._tiled_levels:
                lev = self._levels[li]
                if lev.u2 is None:
                    lev.u2 = wp.zeros((n, K, lev.ny, lev.nx), dtype=wp.float64, device=dev)
            steps = {(sw, self._tile_sides[li]) for li in self._tiled_levels for sw in self._smoothing(li)}
            for sweeps, side in steps:  # the kernels exist from here on
                kpois.packed_tile_kernel(sweeps, side)
            cells = max(kpois.packed_tile_cells(sw, side) for sw, side in steps)
            self._packed_tile_scratch = wp.zeros(1 if dev.is_cuda else 3 * cells, dtype=wp.float64, device=dev)
        # The CPU's V-cycle a slice at a time adds each slice's norms at its end.
        self._fused_norms = self._fused_norms or self._slice_norms
        shape = (n, K, ny, nx)
        self._u_prev = wp.zeros(shape, dtype=wp.float64, device=dev)
        self._dhdt = wp.zeros(shape, dtype=wp.float64, device=dev)
        self._dhdt_prev = wp.zeros(shape, dtype=wp.float64, device=dev)
        self._field = wp.zeros(shape, dtype=kfield.vec8, device=dev)
        self._stats = wp.zeros((n, K, 6), dtype=float, device=dev)
        # Per-block partial sums of the region statistics (CUDA), summed in a fixed order (reduce_region_stats).
        self._region_blocks = _reduce_blocks(dev, nx * ny, n * K)
        self._region_parts = wp.zeros(n * K * self._region_blocks * 6 if dev.is_cuda else 1, dtype=float, device=dev)
        # ... or the coarse tiles' partials, one a tile (_REGIONS_IN_TILES)
        self._tile_count = -(-ny // kpois.SIGN_WORD_BITS) * -(-nx // kpois.SIGN_WORD_BITS)
        self._tile_region_parts = wp.zeros(n * K * self._tile_count * 6 if self._regions_in_tiles else 1, dtype=float,
                                           device=dev)
        self._forcing = wp.zeros((n, K, 2), dtype=wp.float64, device=dev)
        self._forcing_prev = wp.zeros((n, K, 2), dtype=wp.float64, device=dev)
        self._dirichlet = wp.zeros((n, K), dtype=int, device=dev)
        self._r2 = wp.zeros(n, dtype=wp.float64, device=dev)
        # Per-block partial sums of the residual norms (CUDA), added in a fixed order (reduce_norms).
        self._norm_parts = wp.zeros((n, _reduce_blocks(dev, K * ny * nx, n) if dev.is_cuda else 1, 2),
                                    dtype=wp.float64, device=dev)
        self._b2 = wp.zeros(n, dtype=wp.float64, device=dev)
        # The CPU: the finest level's cells off its plain-cell mask, listed once a frame (list_off_mask) for the
        # residual norms, which take those cells' rows from phi, and for the level's packed rows (pack_listed_rows).
        self._off_cells = wp.zeros((n, K, ny * nx) if not dev.is_cuda else (n, K, 1), dtype=int, device=dev)
        self._off_count = wp.zeros((n, K), dtype=int, device=dev)
        self._rel = wp.zeros(n, dtype=wp.float64, device=dev)
        self._active = wp.zeros(n, dtype=int, device=dev)
        self._state = wp.zeros(8, dtype=int, device=dev)
        # V-cycles left whose residual norms and check are skipped (check_convergence), and a flag that is always 0
        # (the initial residual is never skipped, whatever an interrupted solve left in _skip).
        self._skip = wp.zeros(1, dtype=int, device=dev)
        self._no_skip = wp.zeros(1, dtype=int, device=dev)
        # Host copies of the solve's diagnostics, filled by asynchronous copies right after a frame's launch (the
        # frame's one synchronisation covers them), so reading a field's diagnostics costs no device round trip.
        pinned = dev.is_cuda
        self._diag_host = (wp.zeros(8, dtype=int, device="cpu", pinned=pinned),
                           wp.zeros(n, dtype=wp.float64, device="cpu", pinned=pinned),
                           wp.zeros(n, dtype=int, device="cpu", pinned=pinned))
        self._mode = wp.zeros(1, dtype=int, device=dev)
        self._gcr = None
        if cfg.solver == "multigrid" and cfg.acceleration == "gcr":
            self._init_gcr()
            self._fused_norms = False  # a GCR step ends with its own iterate: the norms are a launch of their own
        self._unused4 = wp.zeros((1, 1, 1, 1), dtype=wp.float64, device=dev)  # for outputs a launch does not write
        self._grid = None  # (the cpu_threads shards, copies of this solver, run the per-level path)
        # Every slice's h, dh/dt and field (a cpu_threads shard's derivatives read its neighbours' slices) and the
        # first slice of this solver's (a shard's k0).
        self._all_slices, self._k0 = (self._u, self._dhdt, self._field), 0
        self._shards, self._pool = self._make_shards(cpu_threads)
        self._grid = None if self._shards else self._make_grid_vcycle()
        self._graph_failed = False
        self._query_cache = _QueryCache(dev)

        # Host-side state per world.
        self._t_prev = np.full(n, -np.inf)
        self._has_prev_host = np.zeros(n, dtype=bool)
        self._origin_prev = np.zeros((n, 2))
        self._lattice_reset = np.zeros(n, dtype=bool)
        self._generation = 0
        self._last_seconds = 0.0

    def _make_grid_vcycle(self) -> dict | None:
        """The grid V-cycle's kernel and arrays where ``_GRID_VCYCLE`` selects it (else None): the levels above the
        block level per-cell and packed (at most ``kernels.poisson.GRID_LEVELS``), multigrid without GCR, no tile
        smoother, no ``cpu_threads`` shards, every level smoothed with the finest level's counts (the kernel takes one
        pair: not the default of either device, V(2,2) below a V(1,2) finest level; give ``pre_smooth`` /
        ``post_smooth`` to smooth every level alike)."""
        dev, cfg, bl = self.device, self.config, self._block_level
        limit = _GRID_VCYCLE["cuda" if dev.is_cuda else "cpu"]
        top = self._levels[0]
        if not (limit and self.nworld * cfg.num_theta * top.nx * top.ny <= limit and cfg.solver == "multigrid"
                and self._gcr is None and not self._tile_smoother and bl is not None and 0 < bl <= kpois.GRID_LEVELS
                and self._smoothing(0) == self._smoothing(1)
                and all(lev.packed is not None for lev in self._levels[:bl])):
            return None
        # the block level's rows are in the block scratch (not read from here)
        structs = [_cell_level(lev, self._block_scratch[:2]) for lev in self._levels[:bl + 1]]
        structs += [structs[-1]] * (kpois.GRID_LEVELS + 1 - len(structs))  # L[bl] .. L4: the block level
        blocks = dev.sm_count * _GRID_BLOCKS_PER_SM if dev.is_cuda else 1  # every block resident (grid_barrier)
        b = self._levels[bl]
        return {"kernel": kpois.grid_vcycle_kernel(b.nx, b.ny, len(self._levels) - bl, self._slice_block_dim,
                                                   _BLOCK_SHARED),
                "blocks": blocks, "levels": structs, "counter": wp.zeros(2, dtype=int, device=dev),
                "parts": wp.zeros((self.nworld, blocks, 2), dtype=wp.float64, device=dev)}

    def _grid_vcycle(self, li: int = 0, prolong_first: bool = False, norms: bool = True) -> None:
        """One V-cycle of every level from ``li`` down (with ``prolong_first``, after ``_prolong(li)``) and, with
        ``norms``, the finest level's residual norms' partials (``_grid["parts"]``, unless skipped) in one launch
        (``kernels.poisson.grid_vcycle_kernel``)."""
        g, cfg, top = self._grid, self.config, self._levels[0]
        wp.launch_tiled(g["kernel"], dim=(g["blocks"],), block_dim=self._slice_block_dim, device=self.device,
                        inputs=[li, int(prolong_first), self._block_level, cfg.pre_smooth, cfg.post_smooth,
                                self._coarsest_sweeps, wp.float64(self._smooth_omega),
                                wp.float64(self._levels[-1].omega), wp.float64(self._correction_scale), int(norms),
                                wp.float64(cfg.min_fraction), top.phi, self._dirichlet, self._active, self._skip,
                                *g["levels"], *self._block_scratch, kpois.GRID_BARRIER_TIMEOUT_NS],
                        outputs=[g["counter"], self._state, g["parts"]])

    # ------------------------------------------------------------------ CPU threads
    def _make_shards(self, cpu_threads):
        """Views of this solver on disjoint slice ranges, one per CPU thread (None on CUDA, with one thread or
        with GCR). A shard shares every buffer with its parent through array views of its slices, except the
        residual accumulators (per shard, summed by ``_norms``)."""
        if cpu_threads == "auto":
            cpu_threads = os.cpu_count() or 1
        if isinstance(cpu_threads, bool) or not isinstance(cpu_threads, (int, np.integer)) or cpu_threads < 1:
            raise ConfigError(f"cpu_threads must be a positive integer or 'auto', got {cpu_threads!r}")
        K = self.config.num_theta
        threads = min(int(cpu_threads), K)
        if self.device.is_cuda or threads == 1 or self._gcr is not None:
            return None, None
        # Each shard's norms go to its own accumulators, which _on_shards_norms adds: in the shards' V-cycles where the
        # CPU's V-cycle a slice at a time computes them, else by _norms after the V-cycle.
        self._fused_norms = self._slice_norms
        # No shard runs the coarse tiles: Warp's CPU tile kernels keep their shared storage behind one static pointer
        # (not thread-local), so two threads in tile kernels at once corrupt each other's.
        self._coarse_tiles, self._coarse_tiles_scratch = 0, None
        self._regions_in_tiles, self._tile_region_parts = False, None
        bounds = np.linspace(0, K, threads + 1).round().astype(int)
        shards = []
        for k0, k1 in zip(bounds[:-1], bounds[1:]):
            sh = copy.copy(self)
            sh.config = self.config.replace(num_theta=int(k1 - k0))
            sh._levels = [_Level(lev.nx, lev.ny, lev.resolution, lev.phi[:, k0:k1], lev.u[:, k0:k1],
                                 lev.rhs[:, k0:k1], lev.omega,
                                 lev.regular[:, k0:k1], None if lev.u2 is None else lev.u2[:, k0:k1],
                                 None if lev.arms is None else lev.arms[:, k0:k1],
                                 packed=None if lev.packed is None else tuple(a[:, k0:k1] for a in lev.packed))
                          for lev in self._levels]
            sh._dirichlet = self._dirichlet[:, k0:k1]
            sh._off_cells, sh._off_count = self._off_cells[:, k0:k1], self._off_count[:, k0:k1]
            if self._block_scratch is not None:
                sh._block_scratch = tuple(a[:, k0:k1] for a in self._block_scratch)
                sh._slice_norm_parts = self._slice_norm_parts[:, k0:k1]
            sh._verts, sh._table, sh._table_spans = self._verts[k0:k1], self._table[k0:k1], self._table_spans[k0:k1]
            sh._phi, sh._u = sh._levels[0].phi, sh._levels[0].u
            for name in ("_stats", "_forcing", "_forcing_prev", "_u_prev", "_dhdt", "_dhdt_prev", "_sign_bits"):
                setattr(sh, name, getattr(self, name)[:, k0:k1])
            sh._r2 = wp.zeros(self.nworld, dtype=wp.float64, device=self.device)
            sh._b2 = wp.zeros(self.nworld, dtype=wp.float64, device=self.device)
            sh._shards = None
            sh._k0 = int(k0)
            shards.append(sh)
        # Load every module the threads launch from now, on this thread (loading is not for concurrent callers).
        wp.load_module(kpois, device=self.device)
        if self._block_kernel is not None:
            wp.load_module(self._block_kernel.module, device=self.device)
        if self._tile_smoother:
            for sweeps in {self.config.pre_smooth, self.config.post_smooth}:
                wp.load_module(kpois.tile_smoother_kernel(sweeps, _TILE).module, device=self.device)
        pool = ThreadPoolExecutor(max_workers=len(shards), thread_name_prefix="poisson-slices")
        weakref.finalize(self, pool.shutdown, False)  # the threads go with the solver
        return shards, pool

    def _on_shards_norms(self, method: str, *args) -> None:
        """``_on_shards(method, *args)`` for a method that accumulates the residual norms into each shard's own
        ``_r2`` / ``_b2`` (zeroed first), then their sums added into this solver's."""
        for sh in self._shards:
            sh._r2.zero_()
            sh._b2.zero_()
        self._on_shards(method, *args)
        self._r2.assign(self._r2.numpy() + sum(sh._r2.numpy() for sh in self._shards))
        self._b2.assign(self._b2.numpy() + sum(sh._b2.numpy() for sh in self._shards))

    def _on_shards(self, method: str, *args) -> None:
        """Run ``method(*args)`` of every shard, one per thread, and wait (an exception is raised here)."""
        for f in [self._pool.submit(getattr(sh, method), *args) for sh in self._shards]:
            f.result()

    # ------------------------------------------------------------------ public API
    @property
    def num_levels(self) -> int:
        """Multigrid levels (1: the grid cannot be coarsened and multigrid is plain SOR)."""
        return len(self._levels)

    def update(self, occupancy_map) -> SafetyField:
        """Solve for the map of one robot (``nworld == 1``) from an :class:`~layered_safety.OccupancyMap`."""
        self._require_single("update")
        for name in ("occupancy", "origin_cells", "resolution", "t"):
            if not hasattr(occupancy_map, name):
                raise InputShapeError(f"occupancy_map: expected an OccupancyMap, got {type(occupancy_map).__name__}")
        return self.update_batch(occupancy_map.occupancy, [occupancy_map.origin_cells], occupancy_map.t,
                                 occupancy_map.resolution)[0]

    def update_batch(self, occupancy, origin_cells, t, resolution: float | None = None) -> list[SafetyField]:
        """Solve every world at once.

        Args:
            occupancy: (nworld, ny, nx) (or (ny, nx) for one world) occupancy, NumPy or Warp, > 0.5 occupied,
                indexed [world, iy, ix] (e.g. ``OccupancyMapper.occupancy_batch``).
            origin_cells: (nworld, 2) integer (ix, iy) lattice indices of each window's lower-left corner
                (``OccupancyMapper.origin_cells``).
            t: one timestamp for all worlds or ``nworld`` of them, seconds, past the previous solve's.
            resolution: metres per cell (must match ``map_config.resolution``; None: that).
        """
        res = self._check_resolution(resolution)
        oc = np.asarray(origin_cells, dtype=np.float64).reshape(-1, 2) if np.ndim(origin_cells) else None
        if oc is None or oc.shape != (self.nworld, 2) or not np.all(np.isfinite(oc)) or np.any(oc != np.round(oc)):
            raise InputShapeError(f"origin_cells: expected ({self.nworld}, 2) integers, got {origin_cells!r}")
        times = self._check_times(t)
        occ = self._check_occupancy(occupancy)
        self._stage_occupancy(occ)
        return self._run("occupancy", oc * res, times)

    def solve(self, occupancy, origin, resolution: float | None = None, t: float = 0.0) -> SafetyField:
        """Solve for one world from a (ny, nx) occupancy grid (bool or numbers > 0.5, [iy, ix], NumPy or Warp).

        Args:
            occupancy: (ny, nx) occupancy indexed [iy, ix].
            origin: world (x, y) of the lower-left corner of cell [0, 0], metres.
            resolution: metres per cell (must match ``map_config.resolution``; None: that).
            t: timestamp, seconds (must advance past the previous solve's).
        """
        self._require_single("solve")
        res = self._check_resolution(resolution)
        org = self._check_origin(origin)
        times = self._check_times(t)
        occ = self._check_occupancy(occupancy)
        del res
        self._stage_occupancy(occ)
        return self._run("occupancy", org[None], times)[0]

    def solve_discs(self, centers, radii, origin, resolution: float | None = None, t: float = 0.0) -> SafetyField:
        """Exact lifting of analytic discs (e.g. balls): phi = min_b sd_F(R^T (p_b - c)) - r_b.

        Args:
            centers: (B, 2) disc centres, world metres (B may be 0: nothing to collide with).
            radii: (B,) radii, metres, >= 0.
            origin: world (x, y) of the window's lower-left corner, metres.
        """
        self._require_single("solve_discs")
        self._check_resolution(resolution)
        org = self._check_origin(origin)
        times = self._check_times(t)
        c = np.asarray(centers, dtype=np.float64)
        r = np.asarray(radii, dtype=np.float64)
        if c.size == 0:
            c = c.reshape(0, 2)
        if c.ndim != 2 or c.shape[1] != 2 or r.shape != (len(c),):
            raise InputShapeError(f"solve_discs: expected centers (B, 2) and radii (B,), got {c.shape} and {r.shape}")
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(r)) and np.all(r >= 0)):
            raise InputShapeError("solve_discs: centers must be finite and radii finite and >= 0")
        self._ensure_discs(len(c))
        cap = self._disc_capacity
        buf = np.zeros((1, cap, 2), dtype=np.float32)
        buf[0, :len(c)] = c - org
        rad = np.zeros((1, cap), dtype=np.float32)
        rad[0, :len(c)] = r
        self._discs.assign(buf)
        self._disc_radii.assign(rad)
        self._disc_count.assign(np.array([len(c)], dtype=np.int32))
        return self._run("discs", org[None], times)[0]

    def solve_clearance(self, clearance, origin, resolution: float | None = None, t: float = 0.0) -> SafetyField:
        """Solve from a user-supplied signed clearance phi (metres, > 0 free): (K, ny, nx) per slice or (ny, nx)
        for every slice (e.g. an ESDF with a point robot)."""
        self._require_single("solve_clearance")
        self._check_resolution(resolution)
        org = self._check_origin(origin)
        times = self._check_times(t)
        phi = np.asarray(clearance.numpy() if isinstance(clearance, wp.array) else clearance, dtype=np.float32)
        K, ny, nx = self.config.num_theta, self.map_config.ny, self.map_config.nx
        if phi.shape == (ny, nx):
            phi = np.broadcast_to(phi, (K, ny, nx))
        if phi.shape != (K, ny, nx):
            raise InputShapeError(f"clearance: expected ({ny}, {nx}) or ({K}, {ny}, {nx}), got {phi.shape}")
        if not np.all(np.isfinite(phi)):
            raise InputShapeError("clearance: must be finite")
        self._phi.assign(np.ascontiguousarray(phi[None]))
        return self._run("clearance", org[None], times)[0]

    def reset(self) -> None:
        """Forget the previous solution: the next solve starts cold with dh/dt = 0."""
        self._has_prev_host[:] = False
        self._t_prev[:] = -np.inf
        self._generation += 1

    # ------------------------------------------------------------------ validation and staging
    def _require_single(self, name: str) -> None:
        if self.nworld != 1:
            raise InputShapeError(f"{name}() serves one world; this instance has nworld={self.nworld}: use update_batch()")

    def _check_resolution(self, resolution) -> float:
        res = self.map_config.resolution
        if resolution is None:
            return res
        if not (isinstance(resolution, (int, float, np.floating)) and math.isfinite(resolution)
                and abs(resolution - res) <= 1e-9 * res):
            raise InputShapeError(f"resolution: this instance was built for {res} m cells, got {resolution!r}")
        return res

    def _check_origin(self, origin) -> np.ndarray:
        org = np.asarray(origin, dtype=np.float64)
        if org.shape != (2,) or not np.all(np.isfinite(org)):
            raise InputShapeError(f"origin: expected a finite world (x, y), metres, got {origin!r}")
        return org

    def _check_times(self, t) -> np.ndarray:
        try:
            times = np.broadcast_to(np.asarray(t, dtype=np.float64), (self.nworld,)).copy()
        except (ValueError, TypeError):
            raise TimestampError(f"t: expected one timestamp or {self.nworld}, got {t!r}") from None
        if not np.all(np.isfinite(times)):
            raise TimestampError(f"t must be finite seconds, got {t!r}")
        back = self._has_prev_host & (times <= self._t_prev)
        if np.any(back):
            w = int(np.argmax(back))
            raise TimestampError(f"t must advance past the previous solve: world {w} got t={times[w]!r} "
                                 f"after t={self._t_prev[w]!r}")
        return times

    def _check_occupancy(self, occupancy):
        n, ny, nx = self.nworld, self.map_config.ny, self.map_config.nx
        if isinstance(occupancy, wp.array):
            shape = tuple(occupancy.shape)
            if shape == (ny, nx):
                shape = (1, ny, nx)
            if shape != (n, ny, nx):
                raise InputShapeError(f"occupancy: expected ({n}, {ny}, {nx}) or ({ny}, {nx}), got {tuple(occupancy.shape)}")
            if occupancy.dtype != wp.float32:
                arr = occupancy.numpy().astype(np.float32)
                if not np.all(np.isfinite(arr)):
                    raise InputShapeError("occupancy: must be finite")
                return arr.reshape(n, ny, nx)
            return occupancy
        arr = np.asarray(occupancy)
        if arr.shape == (ny, nx):
            arr = arr[None]
        if arr.shape != (n, ny, nx):
            raise InputShapeError(f"occupancy: expected ({n}, {ny}, {nx}) or ({ny}, {nx}), got {np.shape(occupancy)}")
        if arr.dtype == bool:
            arr = arr.astype(np.float32)
        elif arr.dtype.kind in "iuf":
            arr = arr.astype(np.float32)
            if not np.all(np.isfinite(arr)):
                raise InputShapeError("occupancy: must be finite (NaN/inf found)")
        else:
            raise InputShapeError(f"occupancy: expected a bool or numeric array, got dtype {arr.dtype}")
        return arr

    def _stage_occupancy(self, occ) -> None:
        """A contiguous float32 Warp grid on this device (e.g. the mapper's M_hat) is copied inside the launch
        sequence, so a graph can hold mapping and Poisson together (graphs are keyed by its address); anything
        else is copied now."""
        self._occ_src = None
        if isinstance(occ, wp.array):
            if occ.device == self.device and occ.dtype == wp.float32 and occ.is_contiguous:
                self._occ_src = occ.reshape(self._occ.shape)
            else:
                wp.copy(self._occ, (occ if occ.is_contiguous else wp.clone(occ)).reshape(self._occ.shape))
        else:
            self._occ.assign(np.ascontiguousarray(occ))

    def _ensure_discs(self, needed: int) -> None:
        if needed <= self._disc_capacity:
            return
        cap = max(16, 1 << int(math.ceil(math.log2(max(needed, 1)))))
        self._discs = wp.zeros((self.nworld, cap), dtype=wp.vec2, device=self.device)
        self._disc_radii = wp.zeros((self.nworld, cap), dtype=float, device=self.device)
        self._disc_capacity = cap
        for key in [k for k in getattr(self, "_graphs", {}) if k[0] == "discs"]:
            self._graphs.pop(key)

    # ------------------------------------------------------------------ running
    def _run(self, source: str, origins: np.ndarray, times: np.ndarray) -> list[SafetyField]:
        """Stage the per-world scalars (shift, warm start, dt), launch, and wrap the results."""
        n, res, cfg = self.nworld, self.map_config.resolution, self.config
        t_start = time.perf_counter()
        frame = self._frame_host.numpy()
        frame[:] = 0.0
        shift = frame[:, kpois.FRAME_SHIFT_X:kpois.FRAME_SHIFT_Y + 1]
        warm, has_prev = frame[:, kpois.FRAME_WARM], frame[:, kpois.FRAME_HAS_PREV]
        dt, alpha = frame[:, kpois.FRAME_DT], frame[:, kpois.FRAME_ALPHA]
        dt[:] = 1.0
        alpha[:] = 1.0
        lattice_reset = np.zeros(n, dtype=bool)
        for w in range(n):
            if not self._has_prev_host[w]:
                continue
            delta = (origins[w] - self._origin_prev[w]) / res
            whole = np.round(delta)
            if np.any(np.abs(delta - whole) > 1e-4):
                lattice_reset[w] = True
                continue
            shift[w] = whole
            has_prev[w] = 1.0
            warm[w] = float(cfg.warm_start)
            dt[w] = times[w] - self._t_prev[w]
            tau = cfg.dhdt_time_constant
            if tau:
                alpha[w] = -math.expm1(-dt[w] / tau)
        wp.copy(self._frame, self._frame_host)
        self._cold_start = not np.any(warm) and self._use_fmg
        try:
            self._execute(source)
            for host, dev_array in zip(self._diag_host, (self._state, self._rel, self._active)):
                wp.copy(host, dev_array)
        finally:  # also after a failed launch: no copy from the pinned buffers may still be in flight
            wp.synchronize_device(self.device)
        self._last_seconds = time.perf_counter() - t_start
        self._generation += 1
        self._t_prev = times.copy()
        self._has_prev_host[:] = True
        self._origin_prev = origins.copy()
        self._lattice_reset = lattice_reset
        return [SafetyField._from_owner(self, w, (float(origins[w, 0]), float(origins[w, 1])), float(times[w]))
                for w in range(n)]

    def _execute(self, source: str) -> None:
        if not self.use_graph or self._graph_failed:
            self._launch(source)
            return
        key = (source, self._cold_start, 0 if self._occ_src is None or source != "occupancy" else self._occ_src.ptr)
        graph = self._graphs.get(key)
        if graph is None:
            self._launch(source)  # compile every kernel before capture
            try:
                with wp.ScopedCapture(device=self.device) as capture:
                    self._launch(source)
                self._graphs[key] = capture.graph
            except Exception:  # conditional graph nodes need CUDA >= 12.4; run uncaptured instead
                self._graph_failed = True
            return
        wp.capture_launch(graph)

    def _launch(self, source: str) -> None:
        """The fixed launch sequence of one frame: lifting -> forcing -> solve -> dh/dt -> derivatives.

        No host reads on CUDA (the CPU reads the boundary-cell count to size one launch), so the whole
        sequence, including the convergence loop (``wp.capture_while``), can be captured as one graph.
        """
        cfg, mc, dev, n = self.config, self.map_config, self.device, self.nworld
        K, nx, ny, res = cfg.num_theta, mc.nx, mc.ny, mc.resolution
        grid = (n, K, ny, nx)
        count = 0
        if source == "occupancy":
            if self._occ_src is not None:
                wp.copy(self._occ, self._occ_src)
            self._boundary_count.zero_()
            wp.launch(klift.compact_boundary, dim=(n, ny, nx), device=dev, inputs=[self._occ],
                      outputs=[self._boundary_count, self._boundary_cells])
            # CUDA: the count stays on the device, so a fixed number of lanes strides over the boundary cells;
            # the CPU reads it and runs one thread per boundary cell.
            if self._scatter_lanes:
                count = self._scatter_lanes
            elif dev.is_cuda:
                count = min(nx * ny, _SCATTER_LANES)
            else:
                count = int(self._boundary_count.numpy().max(initial=0))
        elif source == "discs":
            wp.launch(klift.lift_discs, dim=grid, device=dev,
                      inputs=[res, self._num_vertices, self.footprint.radius, self._verts, self._disc_count,
                              self._discs, self._disc_radii], outputs=[self._phi])

        # Lifting (per slice), forcing and right-hand side.
        self._stats.zero_()  # the CPU's row kernel adds into it (CUDA's reduce_region_stats overwrites it)
        wp.copy(self._forcing_prev, self._forcing)
        self._per_slices("_lift_slices", source, count)
        wp.launch(kpois.compute_forcing, dim=(n, K), device=dev,
                  inputs=[int(cfg.forcing == "flux"), cfg.dh0, cfg.forcing_value, int(cfg.border == "dirichlet"),
                          self._stats], outputs=[self._forcing, self._dirichlet])
        # Initial guess: the previous solution on the same world cells.
        wp.copy(self._u_prev, self._u)
        wp.copy(self._dhdt_prev, self._dhdt)
        self._per_slices("_rhs_slices")

        # Solve: a cold multigrid solve starts with one full-multigrid pass (coarsest solve, then a V-cycle on
        # each finer level from the prolonged coarser solution).
        fmg = cfg.solver == "multigrid" and self._cold_start and len(self._levels) > 1
        self._r2.zero_()
        self._b2.zero_()
        if fmg:
            self._active.fill_(1)
            self._full_multigrid()
        if not (fmg and self._fused_norms):
            self._norms()
        wp.launch(kpois.start_solve, dim=1, device=dev,
                  inputs=[int(cfg.solver == "multigrid"), (cfg.pre_smooth + cfg.post_smooth) if fmg else 0, int(fmg),
                          self._r2, self._b2, wp.float64(cfg.tolerance)],
                  outputs=[self._state, self._rel, self._active, self._mode, self._skip])
        if self._gcr is not None:
            self._gcr_cycles0 = int(fmg)
            self._krylov_start()
        # Two loops, each on one int: V-cycles (or GCR iterations) while the multigrid goes on (``_mode``), then SOR
        # sweeps while the solve goes on (``_state[0]``: the "sor" solver, or the multigrid's fallback; no iteration
        # after a converged multigrid). One conditional node an iteration: a ``capture_if`` between the two bodies
        # inside one loop cost 9.3 us an iteration on an H100, fifth session (benchmarks/bench_graph_conditionals.py).
        wp.capture_while(self._mode, self._solve_chunk, multigrid=True)
        wp.capture_while(self._state[:1], self._solve_chunk, multigrid=False)

        # dh/dt, then the packed derivatives (these read neighbouring slices: each shard reads every slice of dh/dt
        # once all are written, and writes its own).
        self._per_slices("_dhdt_slices")
        self._per_slices("_derivative_slices")

    # The per-slice parts of a frame (run by each CPU thread on its own slices with ``cpu_threads``).
    def _per_slices(self, method: str, *args) -> None:
        if self._shards:
            self._on_shards(method, *args)
        else:
            getattr(self, method)(*args)

    def _lift_slices(self, source: str, count: int) -> None:
        """Clearance (occupancy: initial value and the boundary sweep over ``count`` lanes), the coarse levels'
        phi and stored arms, plain-cell masks (CPU) and the region statistics."""
        cfg, mc, dev, n = self.config, self.map_config, self.device, self.nworld
        K, nx, ny, res = cfg.num_theta, mc.nx, mc.ny, mc.resolution
        phi = self._levels[0].phi
        if source == "occupancy":
            lanes = self._lanes(nx)
            wp.launch(klift.init_clearance, dim=(n, K, ny, lanes), device=dev,
                      inputs=[lanes, res, self.clamp_value, self._occ], outputs=[phi])
            if count > 0:
                self._scatter(count)
        bound = self.clamp_value if source == "occupancy" else math.inf  # |phi| <= the clamp from the lifting only
        bits, bits_from = self._sign_bits, _ARMS_BITS_FROM["cuda" if dev.is_cuda else "cpu"]
        tiles = self._coarse_tiles
        walks_bits = len(self._levels) > 1 and bits_from <= 2 << (len(self._levels) - 2)  # a coarse level walks them
        if tiles:  # levels 1..tiles (and the bits) by coarse tiles; a level past them is given for none (not read)
            outs = [a for lev in (self._levels[min(li, tiles)] for li in (1, 2, 3)) for a in (lev.phi, lev.arms)]
            wp.launch_tiled(kpois.coarse_tiles_kernel(tiles, _COARSE_TILE_REGISTERS, self._regions_in_tiles),
                            dim=(n, K, self._tile_count), block_dim=_COARSE_TILE_BLOCK_DIM, device=dev,
                            inputs=[bound, phi, int(walks_bits), self._coarse_tiles_scratch, res],
                            outputs=[self._tile_region_parts, bits, *outs])
        elif walks_bits:
            if self._cpu_rows:  # C++ slices
                wp.launch(kpois.sign_bits_slices, dim=(n, K), device=dev, inputs=[phi], outputs=[bits])
            else:
                wp.launch(kpois.sign_bits, dim=bits.shape, device=dev, inputs=[phi], outputs=[bits])
        for li, (fine, coarse) in enumerate(zip(self._levels[:-1], self._levels[1:])):
            if li < tiles:
                continue
            if self._cpu_rows:  # C++ rows
                wp.launch(kpois.coarsen_clearance_rows, dim=(n, K, coarse.ny), device=dev, inputs=[fine.phi],
                          outputs=[coarse.phi])
            else:
                wp.launch(kpois.coarsen_clearance, dim=(n, K, coarse.ny, coarse.nx), device=dev, inputs=[fine.phi],
                          outputs=[coarse.phi])
            block = 2 << li  # finest cells a side of a coarse cell
            inputs = [block, bound, phi, bits, bits_from, coarse.phi]
            if dev.is_cuda and block >= _ARMS_TILED_BLOCK:
                wp.launch_tiled(kpois.coarse_arms_tiled, dim=(n, K, coarse.ny * coarse.nx),
                                block_dim=_arms_tiled_threads(block), device=dev, inputs=inputs,
                                outputs=[coarse.arms])
            elif dev.is_cuda and block >= _ARMS_SPLIT_BLOCK:
                dim = (n, K, coarse.ny, 4 * coarse.nx)
                capped = math.prod(dim) >= _ARMS_CAPPED_FROM
                kernel = kpois.coarse_arms_split_capped if capped else kpois.coarse_arms_split
                wp.launch(kernel, dim=dim, device=dev, inputs=inputs, outputs=[coarse.arms_flat])
            elif dev.is_cuda:
                dim = (n, K, coarse.ny, coarse.nx)
                kernel = kpois.coarse_arms_capped if math.prod(dim) >= _ARMS_CAPPED_FROM else kpois.coarse_arms
                wp.launch(kernel, dim=dim, device=dev, inputs=inputs, outputs=[coarse.arms])
            else:
                wp.launch(kpois.coarse_arms_rows, dim=(n, K, coarse.ny), device=dev, inputs=inputs,
                          outputs=[coarse.arms])
        for lev in self._levels:  # plain-cell masks: the CPU's row and slice kernels, CUDA's packed levels
            if self._cpu_rows:  # C++ rows
                wp.launch(kpois.mark_regular_rows, dim=(n, K, lev.ny), device=dev, inputs=[lev.phi, *self._arms(lev)],
                          outputs=[lev.regular])
            elif not dev.is_cuda or lev.packed is not None:
                lanes = self._lanes(lev.nx)
                wp.launch(kpois.mark_regular, dim=(n, K, lev.ny, lanes), device=dev,
                          inputs=[lanes, lev.phi, *self._arms(lev)], outputs=[lev.regular])
        if not dev.is_cuda:
            wp.launch(kpois.list_off_mask, dim=(n, K), device=dev, inputs=[self._levels[0].regular],
                      outputs=[self._off_cells, self._off_count])
        if self._regions_in_tiles:  # the tiles' partials (never in the shards, which run no tiles)
            wp.launch_tiled(kpois.reduce_region_stats, dim=(n, K), block_dim=_BLOCK_DIM, device=dev,
                            inputs=[K, self._tile_count, self._tile_region_parts], outputs=[self._stats.flatten()])
        elif dev.is_cuda:
            blocks = self._region_blocks
            wp.launch_tiled(kpois.measure_regions_cells, dim=(n, K, blocks), block_dim=_BLOCK_DIM,
                            device=dev, inputs=[res, blocks, phi], outputs=[self._region_parts])
            wp.launch_tiled(kpois.reduce_region_stats, dim=(n, K), block_dim=_BLOCK_DIM, device=dev,
                            inputs=[K, blocks, self._region_parts], outputs=[self._stats.flatten()])
        else:
            wp.launch(kpois.measure_regions, dim=(n, K, ny), device=dev, inputs=[res, phi], outputs=[self._stats])

    def _rhs_slices(self) -> None:
        """Right-hand side, the initial guess (the previous solution shifted, rescaled per region) and the block
        V-cycle's rows (after the forcing: the border's rows depend on its Dirichlet flag)."""
        cfg, dev, n = self.config, self.device, self.nworld
        top = self._levels[0]
        lanes = self._lanes(top.nx)
        grid = (n, cfg.num_theta, top.ny, lanes)
        # The finest level's packed rows from the right-hand side's launch (its loads), where a launch of
        # pack_block_level would write them.
        fused = _FUSED_RHS_ROWS and top.packed is not None and self._block_level != 0 and not self._cpu_rows
        wp.launch(kpois.assemble_rhs, dim=grid, device=dev,
                  inputs=[lanes, self.map_config.resolution, wp.float64(cfg.min_fraction), top.phi, self._forcing,
                          self._dirichlet, top.regular, int(fused)],
                  outputs=[top.rhs, *(top.packed if fused else self._no_packed)])
        if self._cpu_rows:  # C++ rows
            wp.launch(kpois.shift_initial_guess_rows, dim=grid[:3], device=dev,
                      inputs=[self._u_prev, top.phi, self._forcing, self._forcing_prev, self._frame], outputs=[top.u])
        else:
            wp.launch(kpois.shift_initial_guess, dim=grid, device=dev,
                      inputs=[lanes, self._u_prev, top.phi, self._forcing, self._forcing_prev, self._frame],
                      outputs=[top.u])
        # Packed rows: the per-cell levels' own (sweep_packed), the block V-cycle's levels' into its scratch.
        offset = 0
        for li, lev in enumerate(self._levels):
            in_block = self._block_level is not None and li >= self._block_level
            if (lev.packed is None and not in_block) or (li == 0 and fused):
                continue
            if not in_block and self._cpu_rows and li == 0:  # the cells list_off_mask listed
                wp.launch(kpois.pack_listed_rows, dim=(n, cfg.num_theta), device=dev,
                          inputs=[wp.float64(cfg.min_fraction), lev.phi, *self._arms(lev), self._dirichlet,
                                  self._off_cells, self._off_count], outputs=list(lev.packed))
            elif not in_block and self._cpu_rows:
                wp.launch(kpois.pack_level_rows, dim=(n, cfg.num_theta, lev.ny), device=dev,
                          inputs=[wp.float64(cfg.min_fraction), lev.phi, *self._arms(lev), self._dirichlet,
                                  lev.regular], outputs=list(lev.packed))
            else:
                wp.launch(kpois.pack_block_level, dim=(n, cfg.num_theta, lev.ny, lev.nx), device=dev,
                          inputs=[offset if in_block else 0, wp.float64(cfg.min_fraction), lev.phi,
                                  *self._arms(lev), self._dirichlet, int(not in_block), lev.regular],
                          outputs=list(self._block_scratch[:2] if in_block else lev.packed))
            offset += lev.nx * lev.ny if in_block else 0

    def _dhdt_slices(self) -> None:
        top = self._levels[0]
        if self._cpu_rows:  # C++ rows
            wp.launch(kpois.time_derivative_rows, dim=(self.nworld, self.config.num_theta, top.ny),
                      device=self.device, inputs=[top.u, self._u_prev, self._dhdt_prev, self._frame],
                      outputs=[self._dhdt])
            return
        lanes = self._lanes(top.nx)
        wp.launch(kpois.time_derivative, dim=(self.nworld, self.config.num_theta, top.ny, lanes), device=self.device,
                  inputs=[lanes, top.u, self._u_prev, self._dhdt_prev, self._frame],
                  outputs=[self._dhdt])

    def _derivative_slices(self) -> None:
        u, dhdt, field = self._all_slices
        ny, nx = u.shape[2], u.shape[3]
        if self._cpu_rows:  # C++ rows
            wp.launch(kfield.derivatives_rows, dim=(self.nworld, self.config.num_theta, ny), device=self.device,
                      inputs=[self._k0, self.map_config.resolution, self.period / u.shape[1],
                              self.config.gradient_stencil, u, dhdt], outputs=[field])
            return
        lanes = self._lanes(nx)
        wp.launch(kfield.derivatives, dim=(self.nworld, self.config.num_theta, ny, lanes), device=self.device,
                  inputs=[self._k0, lanes, self.map_config.resolution, self.period / u.shape[1],
                          self.config.gradient_stencil, u, dhdt], outputs=[field])

    def _scatter(self, count: int) -> None:
        """The lifting's boundary sweep (``kernels.lifting.scatter_boundary``) over ``count`` lanes."""
        n, K = self.nworld, self.config.num_theta
        rows = self._table.shape[1] if self._split_rows else 1
        wp.launch(klift.scatter_boundary, dim=(n, K, count, rows), device=self.device,
                  inputs=[self.clamp_value, self._table, self._table_spans, self._table_origin, self._boundary_count,
                          self._boundary_cells, int(self._split_rows), int(self._plain_min), count],
                  outputs=[self._levels[0].phi])

    def _full_multigrid(self) -> None:
        """Initial guess of a cold solve: b restricted down to the block level (or the coarsest), one V-cycle
        there from zero (the block V-cycle: its own coarser levels get no nested start, measured to cost at most one
        more V-cycle on cold frames), then on each finer level the prolonged coarser solution improved by one
        V-cycle. When the block level is the finest, all of it is one launch of the block V-cycle (its ``fmg``
        mode: the nested start on every level)."""
        if self._shards:
            if self._fused_norms:  # (the finest level's V-cycle gives the norms)
                self._on_shards_norms("_full_multigrid")
            else:
                self._on_shards("_full_multigrid")
            return
        if self._block_level == 0:  # all of it inside the block V-cycle
            self._block_vcycle(0, norms=self._fused_norms, fmg=True)
            return
        bottom = len(self._levels) - 1 if self._block_level is None else self._block_level
        for fine, coarse in zip(self._levels[:bottom], self._levels[1:bottom + 1]):
            fine.u.zero_()  # with u = 0 the restricted residual is the restricted right-hand side
            self._restrict(fine, coarse)
        if bottom == 0:
            self._levels[0].u.zero_()
        self._vcycle(bottom, norms=bottom == 0 and self._fused_norms)
        for li in range(bottom - 1, -1, -1):
            if self._grid is not None:  # the prolongation and the V-cycle in one launch
                self._grid_vcycle(li, prolong_first=True, norms=False)
                continue
            self._prolong(li)
            self._vcycle(li, norms=li == 0 and self._fused_norms)

    def _lanes(self, nx: int) -> int:
        """Threads per row of the element-wise kernels: a thread a cell on CUDA (``_CUDA_CELLS_PER_THREAD``), a
        thread a row on the CPU (Warp's cost per CPU thread is several times a cell's: 3.0 vs 0.66 ms for a
        120 x 120 x 18 pass, measured)."""
        return -(-nx // _CUDA_CELLS_PER_THREAD) if self.device.is_cuda else 1

    def _arms(self, lev: _Level) -> tuple:
        """(arms, use_arms) of a level for the kernels (``kernels.poisson.stencil``)."""
        return (self._no_arms, 0) if lev.arms is None else (lev.arms, 1)

    def _restrict(self, fine, coarse, u=None) -> None:
        """Residual of ``fine`` (its solution ``u``, default ``fine.u``) restricted to ``coarse.rhs``
        (``coarse.u`` = 0). Thread per cell on CUDA, per row on the CPU (where threads run in sequence and cost
        more than cells)."""
        n, K, dev = self.nworld, self.config.num_theta, self.device
        s_min = wp.float64(self.config.min_fraction)
        u = fine.u if u is None else u
        if fine.packed is not None and self._cpu_rows:
            wp.launch(kpois.restrict_residual_packed_rows, dim=(n, K, coarse.ny), device=dev,
                      inputs=[fine.regular, *fine.packed, u, fine.rhs], outputs=[coarse.rhs, coarse.u])
        elif fine.packed is not None:
            wp.launch(kpois.restrict_residual_packed, dim=(n, K, coarse.ny, coarse.nx), device=dev,
                      inputs=[fine.regular, *fine.packed, u, fine.rhs], outputs=[coarse.rhs, coarse.u])
        elif dev.is_cuda:
            wp.launch(kpois.restrict_residual, dim=(n, K, coarse.ny, coarse.nx), device=dev,
                      inputs=[s_min, fine.phi, *self._arms(fine), u, fine.rhs, self._dirichlet, fine.regular],
                      outputs=[coarse.rhs, coarse.u])
        else:
            wp.launch(kpois.restrict_residual_rows, dim=(n, K, coarse.ny), device=dev,
                      inputs=[s_min, fine.phi, *self._arms(fine), u, fine.rhs, self._dirichlet, fine.regular],
                      outputs=[coarse.rhs, coarse.u])

    def _prolong(self, li: int) -> None:
        lev, coarse, n, K, dev = self._levels[li], self._levels[li + 1], self.nworld, self.config.num_theta, self.device
        wp.launch(kpois.prolong_add if dev.is_cuda else kpois.prolong_add_rows,
                  dim=(n, K, lev.ny, lev.nx) if dev.is_cuda else (n, K, lev.ny), device=dev,
                  inputs=[wp.float64(self._correction_scale), coarse.u, self._dirichlet, self._active],
                  outputs=[lev.u])

    def _solve_chunk(self, multigrid: bool) -> None:
        """The body of a convergence loop (``multigrid``: the V-cycle loop, else the SOR loop): ``_CYCLES_PER_CHECK``
        times a V-cycle (or an SOR chunk), the residual norms and the check (which does nothing once the loop has
        ended, and ends it with every world inactive, so the chunk's later cycles leave h as it is: the kernels that
        write it return at once for an inactive world)."""
        self._solve_step(multigrid)
        for _ in range(_CYCLES_PER_CHECK - 1):  # a chunk's later V-cycles only while the multigrid goes on
            if multigrid:
                wp.capture_if(self._mode, on_true=self._solve_step, multigrid=True)
            else:
                self._solve_step(False)

    def _solve_step(self, multigrid: bool) -> None:
        cfg = self.config
        if not multigrid:
            self._sor_chunk()
        elif self._gcr is None:
            self._vcycle_top()
        else:
            self._gcr_step()
        # CUDA: the norms' partials are added by the check's own launch (``reduce_check_convergence``), as are the
        # grid V-cycle's (which computes them itself)
        grid = multigrid and self._grid is not None
        fused_check = (self.device.is_cuda and not self._fused_norms) or grid
        if not self._fused_norms and not grid:
            self._norms(self._skip, reduce=not fused_check)
        inputs = [wp.float64(cfg.tolerance),
                  cfg.pre_smooth + cfg.post_smooth if len(self._levels) > 1 else self._coarsest_sweeps,
                  cfg.check_every, cfg.max_sweeps, cfg.max_cycles, wp.float64(self._slow_ratio), self._slow_limit,
                  self._max_skip, wp.float64(_SKIP_MIN_RATE), self._r2, self._b2]
        outputs = [self._state, self._rel, self._active, self._mode, self._skip]
        if fused_check:
            wp.launch_tiled(kpois.reduce_check_convergence, dim=(1,), block_dim=_BLOCK_DIM, device=self.device,
                            inputs=[self._grid["parts"] if grid else self._norm_parts, *inputs], outputs=outputs)
        else:
            wp.launch(kpois.check_convergence, dim=1, device=self.device, inputs=inputs, outputs=outputs)

    def _smoothing(self, li: int) -> tuple[int, int]:
        """(pre, post) smoothing sweeps of level ``li``: ``pre_smooth`` / ``post_smooth`` on the finest level,
        ``coarse_pre_smooth`` / ``coarse_post_smooth`` below it."""
        cfg = self.config
        return (cfg.pre_smooth, cfg.post_smooth) if li == 0 else (cfg.coarse_pre_smooth, cfg.coarse_post_smooth)

    def _tile_side(self, li: int) -> int:
        """The side of the packed tiles that would smooth level ``li`` (0: none; ``tile_side`` with this solver's
        tiles, worlds and SMs, the CPU counting one); whether they do is ``_packed_tile_serves``."""
        lev = self._levels[li]
        sms = max(self.device.sm_count, 1) if self.device.is_cuda else 1
        return tile_side(li, lev.nx, lev.ny, self.nworld * self.config.num_theta, self._packed_tile,
                         self._packed_tile_small, sms)

    def _packed_tile_serves(self, li: int, tile: int) -> bool:
        """Whether packed tiles of ``tile`` cells a side (0: none) smooth level ``li`` where its rows are packed (see
        ``_PACKED_TILES``): from ``_PACKED_TILE_MIN_CELLS`` cells a slice on the finest level and
        ``_PACKED_TILE_MIN_COARSE_CELLS`` below it, where each of its smoothing steps' sweeps fits a tile's shared
        memory (else the level keeps its per-cell launches)."""
        lev = self._levels[li]
        least = _PACKED_TILE_MIN_CELLS
        if li and _PACKED_TILE_MIN_COARSE_CELLS is not None:
            least = _PACKED_TILE_MIN_COARSE_CELLS
        return bool(tile) and lev.nx * lev.ny >= least and all(
            kpois.packed_tile_fits(sw, tile, _PACKED_TILE_BLOCK_DIM) for sw in self._smoothing(li))

    def _slice_vcycle_from(self, li: int) -> bool:
        """Whether the CPU's V-cycle from level ``li`` down is ``_slice_vcycle``'s one launch (``_CPU_SLICE_VCYCLE``:
        the row kernels, every level from ``li`` packed)."""
        return self._cpu_rows and _CPU_SLICE_VCYCLE and all(lev.packed is not None for lev in self._levels[li:])

    @property
    def _slice_vcycles(self) -> bool:
        """Whether the CPU's V-cycles from the finest level are ``_slice_vcycle``'s one launch."""
        return self._slice_vcycle_from(0)

    @property
    def _slice_norms(self) -> bool:
        """Whether those launches add the residual norms too (``_CPU_SLICE_NORMS``)."""
        return _CPU_SLICE_NORMS and self._slice_vcycles

    @property
    def _max_skip(self) -> int:
        """V-cycles whose check ``check_convergence`` may skip in a row: 0 where the norms are fused into a V-cycle
        that always computes them (nothing to skip; the CPU's V-cycle a slice at a time skips them as their own
        launch would) or under GCR (its iterations read the norms)."""
        if self.config.solver != "multigrid" or self._gcr is not None or (self._fused_norms and not self._slice_norms):
            return 0
        return self.config.max_skipped_checks

    def _norms(self, skip=None, reduce: bool = True) -> None:
        """Accumulate ||b - A u||^2 and ||b||^2 per world into ``_r2``/``_b2``, which ``start_solve`` and
        ``check_convergence`` read and zero again; nothing while ``skip[0]`` > 0 (default: never skipped). CUDA,
        ``reduce`` False: only the per-block partials into ``_norm_parts`` (``reduce_check_convergence`` adds them)."""
        skip = self._no_skip if skip is None else skip
        if self._shards:
            self._on_shards_norms("_norms", skip)
            return
        top, n, K, dev = self._levels[0], self.nworld, self.config.num_theta, self.device
        s_min = wp.float64(self.config.min_fraction)
        if dev.is_cuda:
            wp.launch_tiled(kpois.residual_norms_cells, dim=(n, self._norm_parts.shape[1]), block_dim=_BLOCK_DIM,
                            device=dev, inputs=[s_min, top.phi, top.u, top.rhs, self._dirichlet, skip],
                            outputs=[self._norm_parts])
            if not reduce:
                return
            wp.launch_tiled(kpois.reduce_norms, dim=(n,), block_dim=_BLOCK_DIM, device=dev,
                            inputs=[self._norm_parts, skip], outputs=[self._r2, self._b2])
        else:
            wp.launch(kpois.residual_norms_slices, dim=(n, K), device=dev,
                      inputs=[s_min, top.phi, top.u, top.rhs, self._dirichlet, top.regular, self._off_cells,
                              self._off_count, skip, int(_CPU_NATIVE_OFF_MASK)], outputs=[self._r2, self._b2])

    def _fused_prolong(self, level: _Level) -> bool:
        """Whether ``level``'s prolongation runs inside its first post-smoothing sweep (``sweep_packed_corrected``:
        CUDA's per-cell levels on packed rows, where ``_FUSED_PROLONG`` says so)."""
        return _FUSED_PROLONG and level.packed is not None and not self._cpu_rows

    def _relax(self, level: _Level | None, sweeps: int, omega: float, correction: _Level | None = None) -> None:
        """``sweeps`` red-black SOR sweeps of ``level`` (None: the finest) with relaxation ``omega``; with
        ``correction`` (the next coarser level, ``_fused_prolong``) the first sweep adds its prolonged u first, as
        ``_prolong`` would."""
        level = self._levels[0] if level is None else level
        n, K, dev = self.nworld, self.config.num_theta, self.device
        dim = (n, K, level.ny, (level.nx + 1) // 2)
        s_min = wp.float64(self.config.min_fraction)
        om = wp.float64(omega)
        if sweeps <= 0:
            return
        if correction is not None:
            for color in (0, 1):
                wp.launch(kpois.sweep_packed_corrected, dim=dim, device=dev,
                          inputs=[color, om, wp.float64(self._correction_scale), correction.u, self._dirichlet,
                                  level.regular, *level.packed, level.rhs, self._active], outputs=[level.u])
            sweeps -= 1
            if sweeps == 0:
                return
        if level.packed is not None and self._cpu_rows:  # a thread a slice, rows in C++
            wp.launch(kpois.sweep_slices_packed, dim=(n, K), device=dev,
                      inputs=[sweeps, om, level.regular, *level.packed, level.rhs, self._active],
                      outputs=[level.u])
            return
        if level.packed is not None:  # one thread a cell on its packed rows, two launches a sweep
            for _ in range(sweeps):
                for color in (0, 1):
                    wp.launch(kpois.sweep_packed, dim=dim, device=dev,
                              inputs=[color, om, level.regular, *level.packed, level.rhs, self._active],
                              outputs=[level.u])
            return
        # CPU: one thread per slice (threads run in sequence anyway, launches cost more than cells); CUDA: one
        # thread per cell, two launches per sweep.
        if not dev.is_cuda:
            wp.launch(kpois.sweep_slices, dim=(n, K), device=dev,
                      inputs=[sweeps, om, s_min, level.phi, *self._arms(level), level.rhs, self._dirichlet,
                              self._active, level.regular],
                      outputs=[level.u])
            return
        for _ in range(sweeps):
            for color in (0, 1):
                wp.launch(kpois.sweep, dim=dim, device=dev,
                          inputs=[color, om, s_min, level.phi, *self._arms(level), level.rhs, self._dirichlet,
                                  self._active],
                          outputs=[level.u])

    def _sor_chunk(self) -> None:
        top = self._levels[0]
        if self._shards:
            self._on_shards("_relax", None, self.config.check_every, top.omega)
        else:
            self._relax(top, self.config.check_every, top.omega)
        if self._fused_norms:  # the V-cycle branch accumulates them itself
            self._norms()

    def _vcycle_top(self) -> None:
        if self._shards:
            if self._fused_norms:
                self._on_shards_norms("_vcycle", 0, True, self._skip)
            else:
                self._on_shards("_vcycle", 0)
            return
        if self._grid is not None:
            self._grid_vcycle()
            return
        self._vcycle(0, norms=self._fused_norms, skip=self._skip)

    def _vcycle(self, li: int, norms: bool = False, skip=None) -> None:
        """One V-cycle from level ``li`` down; with ``norms`` (level 0, under the tile smoother, when level 0 is the
        block level, the CPU's V-cycle a slice at a time) its launches also accumulate the residual norms
        (``_fused_norms``); ``skip``: the skipped checks' counter that the CPU's V-cycle a slice at a time follows
        (default: never skipped)."""
        cfg = self.config
        lev = self._levels[li]
        pre, post = self._smoothing(li)
        if li == self._block_level:
            self._block_vcycle(li, norms)
            return
        if li == len(self._levels) - 1:
            self._relax(lev, self._coarsest_sweeps, lev.omega)
            return
        coarse = self._levels[li + 1]
        if self._tile_smoother and li == 0:  # u -> u2 (pre-smoothed, residual restricted) -> u (+ correction, smoothed)
            self._smooth_tiles(lev, pre, lev.u, lev.u2, None, coarse=coarse)
            self._vcycle(li + 1)
            self._smooth_tiles(lev, post, lev.u2, lev.u, coarse.u, norms=norms)
            return
        if self._slice_vcycle_from(li):
            self._slice_vcycle(li, norms, skip)  # the whole V-cycle a slice at a time
            return
        if self._cpu_rows and lev.packed is not None and _CPU_FUSED_STEPS:  # each step a slice at a time
            n, K, dev, om = self.nworld, cfg.num_theta, self.device, wp.float64(self._smooth_omega)
            wp.launch(kpois.smooth_restrict_slices_packed, dim=(n, K), device=dev,
                      inputs=[pre, om, lev.regular, *lev.packed, lev.rhs, self._active],
                      outputs=[lev.u, coarse.rhs, coarse.u])
            self._vcycle(li + 1)
            wp.launch(kpois.prolong_smooth_slices_packed, dim=(n, K), device=dev,
                      inputs=[wp.float64(self._correction_scale), coarse.u, self._dirichlet, post, om,
                              lev.regular, *lev.packed, lev.rhs, self._active], outputs=[lev.u])
            return
        if li in self._tiled_levels:  # u -> u2 (smoothed, restricted) -> u (+ correction, smoothed)
            self._packed_tiles(li, pre, lev.u, lev.u2, restrict=True)
            self._vcycle(li + 1)
            self._packed_tiles(li, post, lev.u2, lev.u, restrict=False)
            return
        self._relax(lev, pre, self._smooth_omega)
        self._restrict(lev, coarse)
        self._vcycle(li + 1)
        if self._fused_prolong(lev) and post > 0:  # the prolongation inside the first sweep
            self._relax(lev, post, self._smooth_omega, correction=coarse)
            return
        self._prolong(li)
        self._relax(lev, post, self._smooth_omega)

    def _slice_vcycle(self, li: int, norms: bool = False, skip=None) -> None:
        """One V-cycle from level ``li`` down in one launch of a thread a slice (``kernels.poisson.vcycle_slices_packed``;
        the CPU's packed levels): the values of the per-level launches; with ``norms`` (``li`` 0) the residual norms
        added into ``_r2`` / ``_b2`` too, as ``_norms(skip)`` adds them."""
        if norms and li != 0:  # (the kernel pairs level li's u with the finest level's phi and off-mask list)
            raise ValueError(f"_slice_vcycle: the residual norms are the finest level's, not level {li}'s")
        cfg, last = self.config, self._levels[-1]
        key = tuple(id(lev.u) for lev in self._levels)  # GCR swaps in its own finest level for its V-cycle
        if self._row_levels is None or self._row_levels[0] != key:
            # (a level above li without packed rows is never read: dummies)
            structs = [_cell_level(lev, self._no_packed) for lev in self._levels]
            self._row_levels = (key, wp.array(structs, dtype=kpois.CellLevel, device=self.device))
        wp.launch(kpois.vcycle_slices_packed, dim=(self.nworld, cfg.num_theta), device=self.device,
                  inputs=[li, *self._smoothing(0), *self._smoothing(1), self._coarsest_sweeps,
                          wp.float64(self._smooth_omega),
                          wp.float64(last.omega), wp.float64(self._correction_scale), self._row_levels[1],
                          self._dirichlet, self._active, int(norms), wp.float64(cfg.min_fraction),
                          self._levels[0].phi, self._off_cells, self._off_count, int(_CPU_NATIVE_OFF_MASK),
                          self._no_skip if skip is None else skip],
                  outputs=[self._r2, self._b2])

    def _packed_tiles(self, li: int, sweeps: int, u_in, u_out, restrict: bool) -> None:
        """``u_out`` = ``sweeps`` red-black sweeps of ``u_in`` on level ``li``'s packed rows, in one launch
        (``kernels.poisson.packed_tile_kernel``, tiles of ``_tile_sides[li]``): with ``restrict`` the residual
        restricted to the level below too (as ``_relax`` then ``_restrict``), else the correction of the level below
        prolonged first (as ``_prolong`` then ``_relax``). The same values as those launches."""
        lev, coarse = self._levels[li], self._levels[li + 1]
        n, K, side = self.nworld, self.config.num_theta, self._tile_sides[li]
        tiles = -(-lev.ny // side) * -(-lev.nx // side)
        if not self.device.is_cuda and self._packed_tile_scratch.shape[0] < 3 * kpois.packed_tile_cells(sweeps, side):
            raise SolverError(f"packed tiles: the CPU's scratch was sized for fewer than {sweeps} sweeps")
        with self._tile_launch_guard():
            wp.launch_tiled(kpois.packed_tile_kernel(sweeps, side), dim=(n, K, tiles),
                            block_dim=_PACKED_TILE_BLOCK_DIM, device=self.device,
                            inputs=[wp.float64(self._smooth_omega), int(not restrict),
                                    wp.float64(self._correction_scale), int(restrict), lev.regular, *lev.packed,
                                    lev.rhs, self._dirichlet, self._active, coarse.u, u_in,
                                    self._packed_tile_scratch],
                            outputs=[u_out, coarse.rhs if restrict else self._unused4,
                                     coarse.u if restrict else self._unused4])

    def _smooth_tiles(self, lev: _Level, sweeps: int, u_in, u_out, correction, coarse: _Level | None = None,
                      norms: bool = False) -> None:
        """``u_out`` = ``sweeps`` red-black sweeps of ``u_in`` (+ the prolonged ``correction``), the same values as
        ``_relax`` (after ``_prolong``) gives, in one launch (``kernels.poisson.tile_smoother_kernel``); the same
        launch restricts the residual to ``coarse`` (as ``_restrict``) or, with ``norms``, accumulates the
        residual norms (as ``_norms``)."""
        n, K, cfg = self.nworld, self.config.num_theta, self.config
        tiles = -(-lev.ny // _TILE) * -(-lev.nx // _TILE)
        block = _TILE_BLOCK_DIM or min(512, -(-(_TILE + 4 * sweeps + 2) ** 2 // 32) * 32)
        mode = 1 if coarse is not None else (2 if norms else 0)
        with self._tile_launch_guard():
            wp.launch_tiled(kpois.tile_smoother_kernel(sweeps, _TILE), dim=(n, K, tiles), block_dim=block,
                            device=self.device,
                            inputs=[wp.float64(self._smooth_omega), wp.float64(cfg.min_fraction),
                                    int(correction is not None), wp.float64(self._correction_scale), lev.phi,
                                    lev.rhs, self._dirichlet, self._active,
                                    u_in if correction is None else correction, u_in, mode],
                            outputs=[u_out, self._unused4 if coarse is None else coarse.rhs,
                                     self._unused4 if coarse is None else coarse.u, self._tile_norm_parts])
            if mode == 2:
                wp.launch_tiled(kpois.reduce_norms, dim=(n,), block_dim=_BLOCK_DIM, device=self.device,
                                inputs=[self._tile_norm_parts, self._no_skip], outputs=[self._r2, self._b2])

    def _block_vcycle(self, li: int, norms: bool = False, fmg: bool = False) -> None:
        """One V-cycle over levels ``li`` (the block level) to the coarsest, one launch (see ``_BLOCK_CELLS``); with
        ``norms`` the launch also accumulates the residual norms of level ``li``, with ``fmg`` it is the
        full-multigrid start from 0 instead (``_full_multigrid``; ``li`` = 0 only)."""
        cfg, lev, last = self.config, self._levels[li], self._levels[-1]
        with self._tile_launch_guard():
            wp.launch_tiled(self._block_kernel, dim=(self.nworld, cfg.num_theta), block_dim=self._slice_block_dim,
                            device=self.device,
                            inputs=[1, int(fmg), *self._smoothing(li), *self._smoothing(li + 1), self._coarsest_sweeps,
                                    wp.float64(self._smooth_omega), wp.float64(last.omega),
                                    wp.float64(self._correction_scale), int(norms), lev.rhs, self._dirichlet, self._active, *self._block_scratch],
                            outputs=[lev.u, self._slice_norm_parts])
            if norms:
                wp.launch_tiled(kpois.reduce_norms, dim=(self.nworld,), block_dim=_BLOCK_DIM, device=self.device,
                                inputs=[self._slice_norm_parts, self._no_skip], outputs=[self._r2, self._b2])

    def _tile_launch_guard(self):
        """Around a tile kernel's launch: the CPU tile lock (see ``_CPU_TILE_LOCK``), nothing on CUDA."""
        return _NO_LOCK if self.device.is_cuda else _CPU_TILE_LOCK

    # ------------------------------------------------------------------ GCR acceleration
    def _init_gcr(self) -> None:
        """Buffers of GCR(m) (see kernels/poisson.py): the residual r, the preconditioned z, q = A z, m stored
        directions P and A P, and per world m + 2 dot products. The preconditioner is a V-cycle on a copy of the
        finest level whose solution is z and right-hand side r (phi, plain-cell mask and the coarse levels shared)."""
        n, K, dev, top = self.nworld, self.config.num_theta, self.device, self._levels[0]
        m = _GCR_RESTART
        shape = (n, K, top.ny, top.nx)
        z = wp.zeros(shape, dtype=wp.float64, device=dev)
        r = wp.zeros(shape, dtype=wp.float64, device=dev)
        dots = wp.zeros((n, m + 2), dtype=wp.float64, device=dev)
        self._gcr = {
            "m": m, "r": r, "z": z, "q": wp.zeros(shape, dtype=wp.float64, device=dev),
            "p": wp.zeros((m * n, K, top.ny, top.nx), dtype=wp.float64, device=dev),
            "ap": wp.zeros((m * n, K, top.ny, top.nx), dtype=wp.float64, device=dev),
            "dots": dots, "dots_flat": dots.reshape(n * (m + 2)),
            # u2 (the tile smoother's scratch within one V-cycle) is shared with the finest level.
            "level": _Level(top.nx, top.ny, top.resolution, top.phi, z, r, top.omega, top.regular, top.u2,
                            packed=top.packed),
        }
        self._gcr_cycles0 = 0

    def _krylov_start(self) -> None:
        """r = b - A x of the initial guess, z = 0 (one launch)."""
        g, top, n, K, dev = self._gcr, self._levels[0], self.nworld, self.config.num_theta, self.device
        args = dict(device=dev, inputs=[wp.float64(self.config.min_fraction), top.phi, top.u, top.rhs,
                                        self._dirichlet, top.regular, self._active], outputs=[g["r"], g["z"]])
        if dev.is_cuda:
            wp.launch(kpois.krylov_start_cells, dim=(n, K, top.ny, top.nx), **args)
        else:
            wp.launch(kpois.krylov_start_rows, dim=(n, K, top.ny), **args)

    def _precondition(self) -> None:
        """z = M r: one V-cycle from z = 0 on the finest level's copy (``_vcycle`` reads ``self._levels[0]``, so
        the copy stands in for it while the launches are issued; on CUDA they are captured with its buffers)."""
        top = self._levels[0]
        self._levels[0] = self._gcr["level"]
        try:
            self._vcycle(0)
        finally:
            self._levels[0] = top

    def _gcr_step(self) -> None:
        """One GCR iteration on x = the finest level's solution: a V-cycle and four launches (dot products zeroed,
        q = A z with the projections, orthogonalisation with two norms, update)."""
        g, top, n, K, dev = self._gcr, self._levels[0], self.nworld, self.config.num_theta, self.device
        m, c0, s_min = g["m"], self._gcr_cycles0, wp.float64(self.config.min_fraction)
        self._precondition()
        g["dots"].zero_()
        if dev.is_cuda:
            cells = K * top.ny * top.nx
            padded = -(-cells // _BLOCK_DIM) * _BLOCK_DIM
            wp.launch(kpois.gcr_apply_cells, dim=(n, padded), block_dim=_BLOCK_DIM, device=dev,
                      inputs=[s_min, m, c0, self._state, top.phi, g["z"], g["ap"], self._dirichlet, top.regular,
                              self._active], outputs=[g["q"], g["dots_flat"]])
            wp.launch(kpois.gcr_orthogonalize_cells, dim=(n, padded), block_dim=_BLOCK_DIM, device=dev,
                      inputs=[m, c0, self._state, g["z"], g["q"], g["r"], self._active, g["dots"]],
                      outputs=[g["p"], g["ap"], g["dots_flat"]])
            wp.launch(kpois.gcr_update_cells, dim=(n, K, top.ny, top.nx), device=dev,
                      inputs=[m, c0, self._state, g["dots"], self._active],
                      outputs=[top.u, g["r"], g["p"], g["ap"], g["z"]])
            return
        rows = (n, K, top.ny)
        wp.launch(kpois.gcr_apply_rows, dim=rows, device=dev,
                  inputs=[s_min, m, c0, self._state, top.phi, g["z"], g["ap"], self._dirichlet, top.regular,
                          self._active], outputs=[g["q"], g["dots"]])
        wp.launch(kpois.gcr_orthogonalize_rows, dim=rows, device=dev,
                  inputs=[m, c0, self._state, g["z"], g["q"], g["r"], self._active],
                  outputs=[g["p"], g["ap"], g["dots"]])
        wp.launch(kpois.gcr_update_rows, dim=rows, device=dev, inputs=[m, c0, self._state, g["dots"], self._active],
                  outputs=[top.u, g["r"], g["p"], g["ap"], g["z"]])

    # ------------------------------------------------------------------ diagnostics (read lazily by SafetyField)
    def _read_diagnostics(self, w: int) -> dict:
        state, rel, active = (a.numpy() for a in self._diag_host)
        return {
            "solver": self.config.solver,
            "sweeps": int(state[2]),
            "cycles": int(state[3]),
            "residual": float(rel[w]),
            "converged": bool(active[w] == 0 and rel[w] <= self.config.tolerance),
            "fallback": bool(state[4]),
            "seconds": self._last_seconds,
            "lattice_reset": bool(self._lattice_reset[w]),
            "levels": len(self._levels),
            "checks": int(state[7]),
        }
