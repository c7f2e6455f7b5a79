"""Where the multigrid's V-cycles go: a NumPy replica of the solver's V-cycle on one frame of the bench sequence.

    python benchmarks/mg_replica.py [--size 120] [--slices 18] [--frames 3] [--cycles 10]

Runs the pipeline (CPU, Go2 footprint, 20 k-point clouds of ``layered_safety.bench``) for ``--frames`` frames, then
captures the next frame's warm start and right-hand side as its solve begins, rebuilds every level's rows in NumPy
(``tests/test_poisson.py``: ``reference_system`` for the finest level from phi, ``reference_level_matrix`` for the
coarse levels from the solver's stored arms) and runs the documented V-cycle on them (``reference_vcycle``, the
reference of ``test_vcycles_match_an_independent_numpy_multigrid``). It prints
- the replica's relative residual after each V-cycle from the warm start, beside the V-cycles the solver needed,
  and the same with level 1 solved exactly (the fewest V-cycles any coarse solve could give);
- what the warm start's residual is made of (its share on cut cells, on the largest 1000 rows, the error of h);
- the rate a V-cycle from h = 0 settles at, for several smoothing counts on the finest level (V(1,1), V(1,2),
  V(2,2); V(2,2) below it), and with level 1 solved exactly (a two-grid method: the rate the coarse-grid correction
  allows whatever the coarse solve).
The numbers of the twentieth session (benchmarks/RESULTS.md) came from its throwaway predecessor.
"""
from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np
import scipy.sparse.linalg as spla
import warp as wp

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from test_poisson import reference_level_matrix, reference_system, reference_vcycle  # noqa: E402

import layered_safety as ls  # noqa: E402
from layered_safety.bench import bench_clouds, frame_pose  # noqa: E402
from layered_safety.pipeline import PerceptionPipeline  # noqa: E402


def capture(size, K, frames):
    """(solver, its diagnostics of the captured frame, warm start h0 [K, n], rhs b [K, n]) of frame ``frames``."""
    clouds = bench_clouds(20000, 4)
    pipe = PerceptionPipeline(ls.MapConfig(size_cells=(size, size)), ls.Footprint.go2(), ls.PoissonConfig(num_theta=K),
                              device="cpu")
    for k in range(frames):
        pipe.update(clouds[k % 4], frame_pose(k), 0.05 * (k + 1))
    psf, snap = pipe.poisson, {}
    chunk = psf._solve_chunk

    def first_chunk(multigrid):
        if multigrid and "h0" not in snap:
            snap["h0"] = psf._u.numpy()[0].reshape(K, -1).copy()
            snap["b"] = psf._levels[0].rhs.numpy()[0].reshape(K, -1).copy()
        return chunk(multigrid)

    psf._solve_chunk = first_chunk
    _, field = pipe.update(clouds[frames % 4], frame_pose(frames), 0.05 * (frames + 1))
    psf._solve_chunk = chunk
    return psf, field.diagnostics, snap["h0"], snap["b"]


class Replica:
    """Every slice's levels as sparse rows, and V-cycles on them (all slices; the norms over all, as the solver's)."""

    def __init__(self, psf):
        cfg, levels = psf.config, psf._levels
        self.shapes = [(lev.ny, lev.nx) for lev in levels]
        self.dirichlet = psf._dirichlet.numpy()[0]
        self.mats = []
        for k in range(cfg.num_theta):
            d = bool(self.dirichlet[k])
            finest, _ = reference_system(levels[0].phi.numpy()[0, k], 0.0, 0.0, dirichlet=d, s_min=cfg.min_fraction)
            self.mats.append([finest] + [reference_level_matrix(lev.phi.numpy()[0, k], lev.arms.numpy()[0, k], d,
                                                                cfg.min_fraction) for lev in levels[1:]])
        last = levels[-1]
        self.coarsest = (psf._coarsest_sweeps, 2.0 / (1.0 + math.sin(math.pi / max(last.nx, last.ny))))
        self.coarse_counts = (cfg.coarse_pre_smooth, cfg.coarse_post_smooth)
        self.cut = np.stack([m[0].diagonal() != -4.0 for m in self.mats])  # pinned (+1) or not the plain -4 row

    def vcycle(self, h, b, fine_counts, two_grid=None):
        counts = [fine_counts] + [self.coarse_counts] * (len(self.shapes) - 1)
        out = []
        for k, mats in enumerate(self.mats):
            ghost = -1.0 if self.dirichlet[k] else 1.0
            if two_grid is None:
                out.append(reference_vcycle(mats, self.shapes, h[k], b[k], 0, counts, self.coarsest, ghost))
            else:
                out.append(reference_vcycle(mats[:2], self.shapes[:2], h[k], b[k], 0, counts, two_grid[k].solve, ghost))
        return np.stack(out)

    def residual(self, h, b):
        return np.stack([b[k] - mats[0] @ h[k] for k, mats in enumerate(self.mats)])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, default=120, help="window side, cells (default 120)")
    parser.add_argument("--slices", type=int, default=18, help="orientation slices (default 18)")
    parser.add_argument("--frames", type=int, default=3, help="frames before the captured one (default 3)")
    parser.add_argument("--cycles", type=int, default=10, help="V-cycles of each rate measurement (default 10)")
    args = parser.parse_args(argv)
    wp.config.quiet = True
    psf, diag, h0, b = capture(args.size, args.slices, args.frames)
    rep = Replica(psf)
    cfg = psf.config
    nb = np.linalg.norm(b)
    fine = (cfg.pre_smooth, cfg.post_smooth)
    print(f"{args.size} x {args.size} x {args.slices}, frame {args.frames} (warm), levels {rep.shapes}, smoothing "
          f"V{fine} on the finest level, V{rep.coarse_counts} below, {rep.coarsest[0]} coarsest sweeps")
    print(f"the solver: {diag.cycles} V-cycles to {diag.residual:.2e} (tolerance {cfg.tolerance:g})")
    r = rep.residual(h0, b)
    exact = np.stack([spla.spsolve(m[0].tocsc(), b[k]) for k, m in enumerate(rep.mats)])
    top = np.sort((r ** 2).ravel())[::-1]
    print(f"warm start: relative residual {np.linalg.norm(r) / nb:.3g}, {np.sum(r[rep.cut] ** 2) / top.sum():.2%} of "
          f"||r||^2 on the {rep.cut.mean():.1%} cut or pinned cells, {top[:1000].sum() / top.sum():.1%} on the largest "
          f"1000 rows; error of h {np.linalg.norm(exact - h0) / np.linalg.norm(exact):.2%} (l2)")
    h, hist = h0.copy(), []
    for _ in range(max(diag.cycles + 1, 2)):
        h = rep.vcycle(h, b, fine)
        hist.append(np.linalg.norm(rep.residual(h, b)) / nb)
    print("the replica from the warm start, after each V-cycle:", " ".join(f"{x:.1e}" for x in hist))
    lus = [spla.splu(m[1].tocsc()) for m in rep.mats]
    h, hist = h0.copy(), []
    for _ in range(max(diag.cycles + 1, 2)):
        h = rep.vcycle(h, b, fine, lus)
        hist.append(np.linalg.norm(rep.residual(h, b)) / nb)
    print("... with level 1 solved exactly (two-grid):", " ".join(f"{x:.1e}" for x in hist))
    for label, counts, two_grid in (("V(1,1)", (1, 1), None), ("V(1,2)", (1, 2), None), ("V(2,2)", (2, 2), None),
                                    ("two-grid V(1,1)", (1, 1), lus), ("two-grid V(1,2)", (1, 2), lus)):
        h, prev, rates = np.zeros_like(b), 1.0, []
        for _ in range(args.cycles):
            h = rep.vcycle(h, b, counts, two_grid)
            rel = np.linalg.norm(rep.residual(h, b)) / nb
            rates.append(rel / prev)
            prev = rel
        print(f"{label:>16} from h = 0: rate a cycle {' '.join(f'{x:.3f}' for x in rates)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
