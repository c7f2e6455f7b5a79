"""The README's latency chart (docs/latency.png) from the recorded runs in benchmarks/data/.

    python benchmarks/plot_latency.py [OUT.png]

CPU (this repository's 2-core machine): `layered-safety bench` records of the first session and of the fifth
(the coarse-arms multigrid and the footprint table; its 120 x 120 x 18, 20 k-point point is the rerun of that
size, the first run of it having been disturbed by other work on the machine) and of the sixth (the row loops in
C++; its 120 x 120 x 18 points from the second run of that size alone, `..._s6_bench_120.json`). H100 80GB HBM3: the second
session's A/B ("session start": the code at 5c3bc17, the first session's solver), the fifth session's bench
(commit 5b15a76), the sixth's (commit 97a343a, 20 k points) and the seventh's; H200: the seventh session's
load-first kernels and the eighth session's final code; H100 the tenth and twelfth sessions' benches and the fifteenth's at its start (968fcbb), H200 the fifteenth's
final code (f9b3e28), H100 the eighteenth's, nineteenth's and twentieth's final code, the eighteenth's and twentieth's CPU benches at 120 x 120 x 18 (on slower VMs than the earlier sessions'); the seventh and
twelfth sessions' CPU benches at 120 x 120 x 18 (the twelfth's on one thread and with ``cpu_threads=2``). See
benchmarks/RESULTS.md.
"""
import json
import os
import sys

from layered_safety.bench import plot_latency

DATA = os.path.join(os.path.dirname(__file__), "data")


def load(name):
    return json.load(open(os.path.join(DATA, name)))


def pipeline(name, label=None):
    """The pipeline records of the bench run ``name`` (``label``: their solver's name in the chart)."""
    recs = [r for r in load(name)["records"] if r["stage"] == "pipeline"]
    return [dict(r, solver=label) for r in recs] if label else recs


def replaced(name, rerun):
    """The pipeline records of ``name`` but those of the sizes and point counts that ``rerun`` ran again."""
    return [r for r in pipeline(name)
            if not any((q["nx"], q["num_points"]) == (r["nx"], r["num_points"]) for q in rerun)]


def records():
    recs = pipeline("cpu_2026-12-13_bench.json")
    rerun = pipeline("cpu_2026-12-13_s5_bench_120_rerun.json")
    recs += [dict(r, solver="multigrid, fifth session")
             for r in replaced("cpu_2026-12-13_s5_bench.json", rerun) + rerun]
    rerun6 = pipeline("cpu_2026-12-13_s6_bench_120.json")
    recs += [dict(r, solver="multigrid, sixth session")
             for r in replaced("cpu_2026-12-13_s6_bench.json", rerun6) + rerun6]
    for name, label in (("h100_2026-12-13_s6_bench.json", "sixth session"),
                        ("h100_2026-12-13_s7_bench.json", "seventh session"),
                        ("h200_2026-12-13_s7_loads_bench.json", "seventh session, load-first kernels"),
                        ("h200_2026-12-13_s8_bench.json", "eighth session (V(1,1), strided reductions)"),
                        ("h100_2026-12-14_s10_bench.json", "tenth session"),
                        ("h100_2026-12-14_s12_bench.json", "twelfth session"),
                        ("h100_2026-12-22_s15_bench_start.json", "fifteenth session start"),
                        ("h200_2026-12-22_s15_bench_final.json", "fifteenth session (slice views)"),
                        ("h100_2026-12-22_s18_bench_final.json", "eighteenth session (held coarsest sweeps)"),
                        ("h100_2026-12-22_s19_bench_final.json", "nineteenth session (small coarse tiles)"),
                        ("h100_2026-12-22_s20_bench_final.json", "twentieth session (V(1,2) on the finest level)"),
                        ("cpu_2026-12-14_s12_bench_120_t1.json", "twelfth session"),
                        ("cpu_2026-12-14_s12_bench_120_t2.json", "twelfth session, cpu_threads=2"),
                        ("cpu_2026-12-22_s15_bench_120_t1.json", "fifteenth session, a slower VM"),
                        ("cpu_2026-12-22_s15_bench_120_t2.json", "fifteenth session, a slower VM, cpu_threads=2"),
                        ("cpu_2026-12-22_s20_bench_120_t1.json", "twentieth session"),
                        ("cpu_2026-12-22_s20_bench_120_t2.json", "twentieth session, cpu_threads=2"),
                        ("cpu_2026-12-13_s7_bench_120_t2.json", "seventh session, cpu_threads=2"),
                        ("h100_2026-12-13_s5_bench.json", "fifth session")):
        recs += pipeline(name, "multigrid, " + label)
    for r in load("h100_2026-12-13_ab_poisson.json"):
        if r["variant"] == "base":
            nx, ny, k = map(int, r["grid"].split("x"))
            recs.append({"stage": "pipeline", "device": r["device"], "solver": "multigrid, session start 5c3bc17",
                         "num_points": 20000, "nx": nx, "ny": ny, "num_theta": k, "wall": r["wall"]})
    return recs


if __name__ == "__main__":
    plot_latency(records(), sys.argv[1] if len(sys.argv) > 1 else "docs/latency.png")
