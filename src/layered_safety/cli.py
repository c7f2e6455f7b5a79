"""The ``layered-safety`` console script: one command, one subcommand per job.

    layered-safety demo     one closed-loop trial (MuJoCo robot, simulated LiDAR, the safety filter) and its outcome
    layered-safety eval     the paper's Pareto evaluation of the filter modes on a scenario
    layered-safety view     serve a web viewer of a live or recorded trial
    layered-safety bench    latency of the perception stages, CPU and CUDA, with baselines (table + JSON)
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _cmd_view(args: argparse.Namespace) -> int:
    from .errors import LayeredSafetyError
    from .viewer.app import serve

    scenario = getattr(args, "scenario_file", None) or getattr(args, "scenario", None) or "one-ball-slow"
    try:
        return serve(scenario=scenario,
                     mode=getattr(args, "mode", None) or "multistage", host=getattr(args, "host", "127.0.0.1"),
                     port=getattr(args, "port", 8080), replay=getattr(args, "replay", None), device=args.device,
                     seed=getattr(args, "seed", 0), duration=getattr(args, "duration", None),
                     kinematic=getattr(args, "kinematic", False), record=getattr(args, "record", None))
    except (LayeredSafetyError, FileNotFoundError) as exc:  # no viser, unknown scenario or mode, bad replay file
        print(f"layered-safety view: {exc}", file=sys.stderr)
        return 2


def _cmd_demo(args: argparse.Namespace) -> int:
    if args.view:
        return _cmd_view(args)
    from .errors import LayeredSafetyError
    from .sim.evaluate import ideal_effort, trial_metrics
    from .sim.groundtruth import PsfGroundTruth
    from .sim.scenario import load_scenario, load_sim_config
    from .sim.trial import Trial

    t0 = time.perf_counter()
    try:
        scenario = load_scenario(args.scenario_file or args.scenario)
        sim = load_sim_config(scenario.platform)
        trial = Trial(scenario, args.mode, seed=args.seed, trial_index=0, device=args.device, sim_config=sim)
    except LayeredSafetyError as exc:
        print(f"layered-safety demo: {exc}", file=sys.stderr)
        return 2
    print(f"layered-safety demo: {scenario.name} ({scenario.platform}), mode {args.mode}, seed {args.seed}, "
          f"device {trial.filter.device}")
    print(f"  {scenario.description}")
    log = trial.run()
    t_loop = time.perf_counter()
    from .sim.groundtruth import ClearanceGroundTruth
    from .sim.metrics import effort

    clear = ClearanceGroundTruth(sim.footprint).h0(log.gt_pose, log.gt_obstacles, log.obstacle_radii)
    outcome = "success: no contact" if not log.contact else f"FAILURE: contact at t = {log.contact_time:.2f} s"
    print(f"  outcome: {outcome} ({len(log.t) * log.control_dt:.2f} s simulated, {len(log.t)} commands at "
          f"{sim.realtime_hz:.0f} Hz, {100 * float(np.mean(log.certified)):.0f} % certified)")
    h_seen = float(np.nanmin(log.h)) if np.isfinite(log.h).any() else float("nan")
    print(f"  min h (the filter's perceived field at the pose): {h_seen:.3f}; min exact clearance "
          f"{float(clear.min()):.3f} m")
    j = effort(log.command, log.mu_d, sim.effort_weights, log.control_dt)
    print(f"  effort J = {j:.4f} (integral of (nu - mu_d)^T R (nu - mu_d) dt over the commands sent)")
    if args.metrics:
        m = trial_metrics(log, sim, PsfGroundTruth.for_platform(scenario.platform, device=args.device),
                          ideal_effort(scenario, args.seed, 0, sim)["j_ideal"])
        print(f"  robustness (min ground-truth h0) {m['robustness']:.3f}; J_ideal {m['j_ideal']:.4f}, optimality "
              f"J_ideal / J {m['optimality']:.3f} (higher is better)")
    layers = ", ".join(f"{k} {1e3 * v:.2f} ms" for k, v in log.timings.items())
    print(f"  mean time per run of each layer (perception: per LiDAR frame): {layers}")
    t_end = time.perf_counter()
    print(f"  wall time: {t_end - t0:.1f} s (closed loop incl. first kernel compile {t_loop - t0:.1f} s)")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from .errors import LayeredSafetyError
    from .sim.evaluate import evaluate

    if bool(args.scenario) == bool(args.scenario_file):
        print("layered-safety eval: give exactly one of --scenario NAME or --scenario-file FILE", file=sys.stderr)
        return 2
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    try:
        res = evaluate(args.scenario_file or args.scenario, modes=modes, trials=args.trials, seed=args.seed,
                       jobs=args.jobs, device=args.device, out=args.out, record=args.record)
    except LayeredSafetyError as exc:
        print(f"layered-safety eval: {exc}", file=sys.stderr)
        return 2
    from .sim.evaluate import table_markdown

    print(table_markdown([res]), end="")
    print(f"wrote {args.out}/results.json, table.md, pareto.png, timings.json")
    return 0


def _cpu_threads(value: str):
    if value == "auto":
        return value
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f'expected a positive integer or "auto", got {value!r}')
    return n


def _sizes(value: str):
    """--sizes: comma-separated NXxNYxK problem sizes, each a positive integer."""
    sizes = []
    for item in value.split(","):
        parts = item.strip().lower().split("x")
        try:
            size = tuple(int(v) for v in parts)
        except ValueError:
            size = ()
        if len(size) != 3 or min(size) < 1:
            raise argparse.ArgumentTypeError(f"expected comma-separated NXxNYxK sizes such as 120x120x18, got {item!r}")
        sizes.append(size)
    return sizes


def _counts(value: str):
    """--points: comma-separated positive cloud sizes."""
    try:
        counts = [int(v) for v in value.split(",")]
    except ValueError:
        counts = []
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive point counts, got {value!r}")
    return counts


def _cmd_bench(args: argparse.Namespace) -> int:
    from . import bench

    sizes, points = args.sizes, args.points
    result = bench.run_all(devices=args.device, sizes=sizes, points=points, frames=args.frames,
                           baselines=not args.no_baselines, solvers=args.solver.split(","),
                           log=lambda line: print(line, flush=True),
                           cpu_threads=args.cpu_threads)
    print()
    print("\n".join(f"# {r['device']}: warp {r['warp']}, {r['date']}" for r in result["runs"]))
    print(bench.format_table(result["records"]))
    for r in result.get("skipped", []):
        print(f"{r['stage']} skipped: {r['reason']}")
    for r in result["records"]:
        if r["stage"] == "poisson-baselines":
            print(f"poisson baselines (CPU) {r['nx']}x{r['ny']}x{r['num_theta']}: spsolve {r['spsolve_ms']:.1f} ms, "
                  f"pyamg {r['pyamg_ms'] if r['pyamg_ms'] is None else round(r['pyamg_ms'], 1)} ms")
    if args.json:
        bench.write_json(args.json, result)
        print(f"wrote {args.json}")
    if args.plot:
        bench.plot_latency(result["records"], args.plot)
        print(f"wrote {args.plot}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="layered-safety", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="one closed-loop trial (MuJoCo robot, simulated LiDAR, the safety filter)",
                          description="Run one closed-loop trial headless and print its outcome: success, "
                          "robustness (min ground-truth h0), effort and optimality, per-layer timings.")
    demo.add_argument("--device", default=None, help='Warp device, e.g. "cpu" or "cuda:0" (default: Warp\'s current)')
    demo.add_argument("--scenario", default="one-ball-slow",
                      help="shipped scenario: one-ball-slow, one-ball-fast, two-ball, three-ball, humanoid, walk")
    demo.add_argument("--scenario-file", default=None, metavar="FILE", help="a scenario TOML file instead")
    demo.add_argument("--mode", default="multistage",
                      help="filter mode: none, predictive, realtime, multistage, state_constrained_mpc")
    demo.add_argument("--seed", type=int, default=0, help="randomisation seed of the trial")
    demo.add_argument("--metrics", action="store_true",
                      help="also compute the evaluation metrics: ground-truth robustness and J_ideal (slower)")
    demo.add_argument("--view", action="store_true", help="show the demo live in the web viewer (needs viser)")
    demo.set_defaults(func=_cmd_demo)
    ev = sub.add_parser("eval", help="the paper's Pareto evaluation: many trials per mode, table and plot",
                        description="Run --trials randomised trials of every mode on one scenario and write "
                        "results.json, table.md (the paper's table layout), pareto.png and timings.json to --out.")
    ev.add_argument("--scenario", default=None, help="shipped scenario name")
    ev.add_argument("--scenario-file", default=None, metavar="FILE", help="a scenario TOML file instead")
    ev.add_argument("--modes", default="none,predictive,realtime,multistage,state_constrained_mpc",
                    help="comma-separated filter modes (default: all five)")
    ev.add_argument("--trials", type=int, default=30, help="trials per mode (default 30)")
    ev.add_argument("--seed", type=int, default=0, help="randomisation seed: trial k uses default_rng([seed, k])")
    ev.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    ev.add_argument("--out", default="eval-out", metavar="DIR", help="output folder (default eval-out)")
    ev.add_argument("--record", default=None, metavar="DIR", help="also write per-trial logs (npz + json) here")
    ev.add_argument("--device", default=None, help='Warp device, e.g. "cpu" or "cuda:0" (default: Warp\'s current)')
    ev.set_defaults(func=_cmd_eval)
    view = sub.add_parser("view", help="serve a web viewer of a live trial or a recorded one (needs viser)",
                          description="Serve the viser web viewer: the robot, obstacles, LiDAR cloud, occupancy, "
                          "confidence and h heat maps with the h = 0 contour, the MPC plan and the commands. "
                          "Open the printed address in a browser.")
    view.add_argument("--scenario", default="one-ball-slow", help="scenario name or TOML file (default one-ball-slow)")
    view.add_argument("--mode", default="multistage",
                      help="filter mode: none, predictive, realtime, multistage, state_constrained_mpc")
    view.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    view.add_argument("--port", type=int, default=8080, help="TCP port (default 8080)")
    view.add_argument("--replay", default=None, metavar="FILE", help="play back a trial log (from eval --record)")
    view.add_argument("--device", default=None, help='Warp device, e.g. "cpu" or "cuda:0" (default: Warp\'s current)')
    view.add_argument("--seed", type=int, default=0, help="random seed of the live trial")
    view.add_argument("--kinematic", action="store_true",
                      help="live trial without MuJoCo: obstacles on straight lines, a single-integrator robot")
    view.add_argument("--duration", type=float, default=None, metavar="S",
                      help="stop serving after S seconds (default: until Ctrl-C)")
    view.add_argument("--record", default=None, metavar="FILE",
                      help="instead of serving, run the live trial to its end and write every frame to FILE "
                      "(a replay with the cloud, map and field, for --replay FILE)")
    view.set_defaults(func=_cmd_view)
    bench = sub.add_parser("bench", help="time mapping, the Poisson stage and the whole pipeline (table + JSON)",
                           description="Per-stage and end-to-end latency (median, p99) of the perception pipeline "
                           "on the CPU and on CUDA (one captured graph per frame), scipy spsolve and pyamg on the "
                           "same Poisson system, and on CUDA each stage's fraction of its memory-bandwidth floor.")
    bench.add_argument("--device", action="append", default=None,
                       help='Warp device, repeatable (default: "cpu" and "cuda:0" where present)')
    bench.add_argument("--sizes", default="120x120x18,256x256x32,512x512x64", type=_sizes,
                       help="comma-separated NXxNYxK problem sizes (default: the issue's three)")
    bench.add_argument("--points", default="20000,200000", type=_counts,
                       help="comma-separated cloud sizes (default 20000,200000)")
    bench.add_argument("--frames", type=int, default=50, help="timed frames per case on CUDA (CPU: a tenth)")
    bench.add_argument("--solver", default="multigrid", help='comma-separated Poisson solvers: "multigrid", "sor"')
    bench.add_argument("--no-baselines", action="store_true", help="skip the scipy/pyamg Poisson baselines")
    bench.add_argument("--cpu-threads", default=1, type=_cpu_threads, metavar="N",
                       help='CPU device: threads of the Poisson solve (a number or "auto"; default 1)')
    bench.add_argument("--json", default=None, metavar="FILE", help="also write every record to this JSON file")
    bench.add_argument("--plot", default=None, metavar="PNG",
                       help="also draw the latency-vs-size chart (like docs/latency.png) into this file")
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # the CLI prints its own summary; keep Warp's start-up banner out
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
