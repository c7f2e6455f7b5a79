"""V-cycles to tolerance of the Poisson multigrid, plain V-cycles against GCR acceleration (iteration counts, not
time: on CUDA every cycle is a fixed number of launches, so the count is what the frame time is made of).

    python benchmarks/bench_poisson_cycles.py --device cpu --json cycles.json
    python benchmarks/bench_poisson_cycles.py --scenes open --accel none --coarsest both

Scenes: the pipeline bench sequence (PerceptionPipeline, Go2 footprint, 20 k-point clouds of
``layered_safety.bench``; frame 0 cold, the rest warm) at 120 x 120 x 18 and 256 x 256 x 32, the
``benchmarks/bench_poisson.py`` box scene (cold, then one box moved by a cell: warm) and nine crowded 128 x 128
random maps of ``tests/test_poisson.py`` (cold; plain V-cycles need 11-29 there), and open maps (cold): an empty
window and one of three small boxes at sides whose coarsest level is large (100 -> 25, 120 -> 15, 200 -> 25 cells)
or small (160 -> 5), where the coarsest level's SOR sweeps decide the convergence (``--coarsest both`` runs them
with ``poisson.coarsest_sweeps``'s rule and with the former fixed 4), and windows with a Neumann border
(``PoissonConfig.border="neumann"``, cold) holding one central disc, one small off-centre disc or two discs, which
are nearly singular (the same ``--coarsest`` choice; "fixed4" also drops the Neumann border's own rule, "dirichlet"
only that, "all" runs the three), and the structured maps of ``tests/test_poisson.py`` (a corridor, a room, a
maze, clutter, half a window, a pocket; Go2 and a point robot; cold) at 100 x 100 and 120 x 120. ``--coarse-smooth``
runs each scene with the device's smoothing below the finest level and / or given counts (``1+2``: one pre- and
two post-smoothing sweeps; ``PoissonConfig.coarse_pre_smooth`` / ``coarse_post_smooth``), ``--smooth`` likewise on
the finest level (``PoissonConfig.pre_smooth`` / ``post_smooth``; the levels below keep the default 2 + 2 unless
``--coarse-smooth`` gives theirs). Counts are the diagnostics' ``cycles`` (a cold solve's full-multigrid start
counts as one). Launches per cycle on CUDA are printed from the level sizes (tile smoother above the block level,
one block V-cycle below).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import warp as wp

import layered_safety as ls
import layered_safety.poisson as P
from layered_safety.bench import bench_clouds, frame_pose
from layered_safety.pipeline import PerceptionPipeline

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
sys.path.insert(0, os.path.dirname(__file__))
from bench_poisson import scene  # noqa: E402
from test_poisson import RES, random_map, structured_maps  # noqa: E402


CUDA_SMS = 132
"""SMs of the CUDA device whose launches the script counts when the solve ran elsewhere (``--sms``; H100 and H200
SXM: 132): the small packed tiles depend on it (``poisson.tile_side``)."""


def cuda_launches_per_cycle(psf) -> int:
    """Launches of one V-cycle (or GCR iteration) plus the residual check on CUDA, counted from the levels and each
    level's own smoothing counts as ``_vcycle`` issues them there, whatever device ran the solve: a level above the
    block level by packed tiles (``_PACKED_TILES``, from ``_PACKED_TILE_MIN_CELLS`` cells a slice on the finest level
    and ``_PACKED_TILE_MIN_COARSE_CELLS`` below it, where its counts fit a tile of its side, ``poisson.tile_side``;
    on CUDA the solver's own levels) 2, else 2 a sweep (red, black) + a
    restriction and a prolongation; the tile smoother (``_TILE_SMOOTHER``, finest level only) 2; the block V-cycle 1;
    without a block level the coarsest level's sweeps 2 each; residual norms 1 (fused into the tile smoother's last
    launch where it runs, without GCR) and check_convergence 1; GCR 4 more."""
    n = 0
    # CUDA's block level (the first of at most _BLOCK_CELLS["cuda"] cells a slice)
    block = next((i for i, lev in enumerate(psf._levels) if lev.nx * lev.ny <= P._BLOCK_CELLS["cuda"]), None)
    bottom = len(psf._levels) - 1 if block is None else block
    for li, lev in enumerate(psf._levels[:bottom]):
        counts = psf._smoothing(li)
        if psf.device.is_cuda:  # (CUDA packs every per-cell level's rows)
            tiled = li in psf._tiled_levels
        else:  # the side CUDA would take (small tiles where tiles of the finest side leave its SMs idle)
            side = P.tile_side(li, lev.nx, lev.ny, psf.nworld * psf.config.num_theta, P._PACKED_TILES["cuda"],
                               P._PACKED_TILE_SMALL["cuda"] or 0, CUDA_SMS)
            tiled = psf._packed_tile_serves(li, side)
        smoother = li == 0 and P._TILE_SMOOTHER in ("cuda", "always")
        n += 2 if tiled or smoother else 2 * sum(counts) + 2
    n += 1 if block is not None else 2 * psf._coarsest_sweeps
    fused_norms = P._TILE_SMOOTHER in ("cuda", "always") and bottom > 0 and psf._gcr is None  # in its last launch
    n += (0 if fused_norms else 1) + 1
    return n + (4 if psf._gcr is not None else 0)


def pipeline(size, K, frames, cfg, device):
    clouds = bench_clouds(20000, 4)
    p = PerceptionPipeline(ls.MapConfig(size_cells=(size, size)), ls.Footprint.go2(), cfg, device=device)
    cycles, ok = [], True
    for k in range(frames):
        _, f = p.update(clouds[k % 4], frame_pose(k), 0.05 * (k + 1))
        d = f.diagnostics
        cycles.append(d.cycles)
        ok = ok and d.converged and not d.fallback
    return {"cold": cycles[0], "warm": cycles[1:], "ok": ok, "launches_per_cycle": cuda_launches_per_cycle(p.poisson)}


def box_scene(n, K, cfg, device):
    occ, moved = scene(n, 0)
    psf = ls.PoissonSafetyFunction(ls.MapConfig(size_cells=(n, n)), ls.Footprint.go2(), cfg, device=device)
    c = psf.solve(occ, (0.0, 0.0), t=0.0).diagnostics
    w = psf.solve(moved, (0.0, 0.0), t=0.1).diagnostics
    return {"cold": c.cycles, "warm": [w.cycles], "ok": c.converged and w.converged and not (c.fallback or w.fallback),
            "launches_per_cycle": cuda_launches_per_cycle(psf)}


def crowded(cfg, device):
    cycles, ok = [], True
    for blobs in (6, 12, 24):
        for seed in range(3):
            occ = random_map(np.random.default_rng(seed), 128, blobs)
            psf = ls.PoissonSafetyFunction(ls.MapConfig(size_cells=(128, 128), resolution=RES), ls.Footprint.go2(),
                                           cfg.replace(num_theta=4), device=device)
            d = psf.solve(occ, (0.0, 0.0)).diagnostics
            cycles.append(d.cycles)
            ok = ok and d.converged and not d.fallback
    return {"cold": cycles, "warm": [], "ok": ok, "launches_per_cycle": cuda_launches_per_cycle(psf)}


def cold_result(psf, d) -> dict:
    """The row of one cold solve (``psf``'s diagnostics ``d``), with its coarsest level's side and sweeps."""
    return {"cold": d.cycles, "warm": [], "ok": d.converged and not d.fallback,
            "launches_per_cycle": cuda_launches_per_cycle(psf), "coarsest_sweeps": psf._coarsest_sweeps,
            "coarsest_side": max(psf._levels[-1].nx, psf._levels[-1].ny)}


def open_map(n, boxes, K, cfg, device):
    """A cold solve of an n x n window (resolution 0.05 m) that is empty or holds three small boxes."""
    occ = np.zeros((n, n), np.float32)
    if boxes:
        for fy, fx, half in ((0.4, 0.3, 3), (0.6, 0.7, 4), (0.85, 0.5, 2)):
            cy, cx = int(fy * n), int(fx * n)
            occ[cy - half:cy + half, cx - half:cx + half] = 1.0
    psf = ls.PoissonSafetyFunction(ls.MapConfig(size_cells=(n, n)), ls.Footprint.go2(), cfg.replace(num_theta=K),
                                   device=device)
    return cold_result(psf, psf.solve(occ, (0.0, 0.0)).diagnostics)


def neumann_map(n, discs, cfg, device):
    """A cold solve of an n x n window (resolution 0.05 m) with a Neumann border around ``discs`` (x, y, r as
    fractions of the side and metres; a round point robot, so every slice is the same)."""
    mc = ls.MapConfig(size_cells=(n, n))
    xs = (np.arange(n) + 0.5) * mc.resolution
    X, Y = np.meshgrid(xs, xs)
    side = n * mc.resolution
    phi = np.min([np.hypot(X - fx * side, Y - fy * side) - r for fx, fy, r in discs], axis=0).astype(np.float32)
    psf = ls.PoissonSafetyFunction(mc, ls.Footprint.circle(0.0), cfg.replace(num_theta=2, border="neumann"),
                                   device=device)
    return cold_result(psf, psf.solve_clearance(phi, (0.0, 0.0)).diagnostics)


def structured(n, cfg, device):
    """Cold solves of ``tests/test_poisson.py``'s structured maps of an n x n window (a corridor, a room, a maze,
    1 % and 5 % clutter, half a window, a pocket), with the Go2 footprint and a point robot (14 solves)."""
    mc = ls.MapConfig(size_cells=(n, n), resolution=0.05)
    cold, ok, psf = [], True, None
    for foot in (ls.Footprint.go2(), ls.Footprint.circle(0.0)):
        psf = ls.PoissonSafetyFunction(mc, foot, cfg.replace(num_theta=4), device=device)
        for occ in structured_maps(n).values():
            d = psf.solve(occ, (0.0, 0.0)).diagnostics
            psf.reset()
            cold.append(d.cycles)
            ok = ok and d.converged and not d.fallback
    return {"cold": cold, "warm": [], "ok": ok, "launches_per_cycle": cuda_launches_per_cycle(psf)}


NEUMANN_DISCS = {"central disc": [(0.5, 0.5, 0.4)], "off-centre disc": [(0.25, 1 / 3, 0.2)],
                 "two discs": [(0.25, 1 / 3, 0.2), (0.8, 0.7, 0.3)]}

SCENES = {
    "pipeline": [("pipeline 120x120x18", 18, lambda c, a, d: pipeline(120, 18, a.frames, c, d)),
                 ("pipeline 256x256x32", 32, lambda c, a, d: pipeline(256, 32, a.frames, c, d))],
    "box": [("box scene 120x120x18", 18, lambda c, a, d: box_scene(120, 18, c, d)),
            ("box scene 256x256x32", 32, lambda c, a, d: box_scene(256, 32, c, d))],
    "crowded": [("crowded 128x128x4 (9 maps)", 4, lambda c, a, d: crowded(c, d))],
    "open": [(f"{'3 boxes' if b else 'empty'} {n}x{n}x4", 4, lambda c, a, d, n=n, b=b: open_map(n, b, 4, c, d))
             for n in (100, 120, 160, 200) for b in (False, True)],
    "structured": [(f"structured {n}x{n}x4 (14 maps)", 4, lambda c, a, d, n=n: structured(n, c, d)) for n in (100, 120)],
    "neumann": [(f"neumann {name} {n}x{n}x2", 2, lambda c, a, d, n=n, discs=discs: neumann_map(n, discs, c, d))
                for n in (100, 120, 128, 160) for name, discs in NEUMANN_DISCS.items()],
}


def main(argv=None) -> int:
    global CUDA_SMS
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu", help='Warp device (default "cpu")')
    parser.add_argument("--frames", type=int, default=12, help="pipeline frames per size (first one cold)")
    parser.add_argument("--sms", type=int, default=CUDA_SMS,
                        help=f"SMs of the CUDA device whose launches are counted, off CUDA (default {CUDA_SMS})")
    parser.add_argument("--json", default=None, help="write the results to this JSON file")
    parser.add_argument("--scenes", default=",".join(SCENES), help=f"comma list of {', '.join(SCENES)} (default all)")
    parser.add_argument("--accel", default="none,gcr", help="comma list of accelerations (default none,gcr)")
    parser.add_argument("--coarsest", choices=("rule", "fixed4", "dirichlet", "both", "all"), default="rule",
                        help="the coarsest level's SOR sweeps: poisson.coarsest_sweeps (rule), the former fixed 4, "
                             "the Dirichlet rule on a Neumann border too (dirichlet), rule and fixed4 (both), "
                             "all three")
    parser.add_argument("--smooth", default="device",
                        help='comma list of the smoothing sweeps on the finest level, "device" (the device\'s '
                             'default) or PRE+POST, e.g. "device,1+2" (PoissonConfig.pre_smooth / post_smooth)')
    parser.add_argument("--coarse-smooth", default="device",
                        help='comma list of the smoothing sweeps below the finest level, "device" (the device\'s '
                             'default) or PRE+POST, e.g. "device,1+1,1+2,2+2"')
    args = parser.parse_args(argv)
    CUDA_SMS = args.sms
    wp.config.quiet = True
    device = wp.get_device(args.device)
    rows = []
    fraction, neumann = P._COARSEST_SWEEPS_FRACTION, P._COARSEST_SWEEPS_NEUMANN_PER_CELL
    coarsest = {"both": ("rule", "fixed4"), "all": ("rule", "dirichlet", "fixed4")}.get(args.coarsest, (args.coarsest,))
    print(f"V-cycles to tolerance 1e-6 on {device}")
    print(f"{'scene':>28} {'accel':>5} {'coarsest':>8} {'finest':>6} {'coarse':>6} {'cold':>12} {'warm median (range)':>20} {'launches/cycle':>15} "
          f"{'ok':>5}")
    for acc in args.accel.split(","):
        for group in args.scenes.split(","):
            for name, num_theta, run in SCENES[group]:
                for rule, fine, smooth in ((r, f, m) for r in coarsest for f in args.smooth.split(",")
                                           for m in args.coarse_smooth.split(",")):
                    counts = {} if smooth == "device" else dict(zip(("coarse_pre_smooth", "coarse_post_smooth"),
                                                                    map(int, smooth.split("+"))))
                    if fine != "device":
                        counts.update(zip(("pre_smooth", "post_smooth"), map(int, fine.split("+"))))
                        if smooth == "device":  # (the levels below keep the default's 2 + 2, not the finest's)
                            counts.update(coarse_pre_smooth=2, coarse_post_smooth=2)
                    if rule == "fixed4":  # max(4, 0) sweeps, the Neumann border's too
                        P._COARSEST_SWEEPS_FRACTION, P._COARSEST_SWEEPS_NEUMANN_PER_CELL = 0.0, 0
                    elif rule == "dirichlet":  # (0: the Dirichlet rule)
                        P._COARSEST_SWEEPS_NEUMANN_PER_CELL = 0
                    try:
                        r = run(ls.PoissonConfig(num_theta=num_theta, acceleration=acc, **counts), args, device)
                    finally:
                        P._COARSEST_SWEEPS_FRACTION, P._COARSEST_SWEEPS_NEUMANN_PER_CELL = fraction, neumann
                    r.update(scene=name, acceleration=acc, coarsest=rule, smooth=fine, coarse_smooth=smooth)
                    rows.append(r)
                    cold = r["cold"] if isinstance(r["cold"], int) else f"{min(r['cold'])}-{max(r['cold'])}"
                    warm = f"{np.median(r['warm']):.0f} ({min(r['warm'])}-{max(r['warm'])})" if r["warm"] else "-"
                    print(f"{name:>28} {acc:>5} {rule:>8} {fine:>6} {smooth:>6} {cold:>12} {warm:>20} {r['launches_per_cycle']:>15} "
                          f"{str(r['ok']):>5}", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"device": str(device), "runs": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
