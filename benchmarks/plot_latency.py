"""The README's latency chart (docs/latency.png) from the recorded runs in benchmarks/data/.

    python benchmarks/plot_latency.py [OUT.png]

CPU: `layered-safety bench` records (first session; fourth session: "coarse arms", the multigrid whose coarse rows
are measured on the finest phi); H100: the A/B run of ab_poisson_cuda.py (its per-cell-sweep variant is
the solver's default now, "base" the code at the session's start) and the bench run of the same call, made
while the tile smoother was the CUDA default (see benchmarks/RESULTS.md).
"""
import json
import os
import sys

from layered_safety.bench import plot_latency

DATA = os.path.join(os.path.dirname(__file__), "data")
AB_SERIES = {"sweeps": "multigrid", "base": "multigrid, session start 5c3bc17"}


def records():
    recs = [r for r in json.load(open(os.path.join(DATA, "cpu_2026-12-13_bench.json")))["records"]
            if r["stage"] == "pipeline"]
    recs += [dict(r, solver="multigrid, coarse arms") for r in
             json.load(open(os.path.join(DATA, "cpu_2026-12-13_s4_bench.json")))["records"] if r["stage"] == "pipeline"]
    for r in json.load(open(os.path.join(DATA, "h100_2026-12-13_bench_tile_smoother.json")))["records"]:
        if r["stage"] == "pipeline":
            recs.append(dict(r, solver="multigrid, tile smoother"))
    for r in json.load(open(os.path.join(DATA, "h100_2026-12-13_ab_poisson.json"))):
        if r["variant"] in AB_SERIES:
            nx, ny, k = map(int, r["grid"].split("x"))
            recs.append({"stage": "pipeline", "device": r["device"], "solver": AB_SERIES[r["variant"]],
                         "num_points": 20000, "nx": nx, "ny": ny, "num_theta": k, "wall": r["wall"]})
    return recs


if __name__ == "__main__":
    plot_latency(records(), sys.argv[1] if len(sys.argv) > 1 else "docs/latency.png")
