"""`layered-safety bench` with one of ab_poisson_cuda.py's solver variants applied (its module knobs; variants
that change PoissonConfig fields are refused: the bench builds its own configs).

    python benchmarks/bench_variant.py sweeps --device cuda:0 --sizes 120x120x18 --no-baselines --json out.json
"""
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))


def main():
    from ab_poisson_cuda import apply_variant
    from layered_safety.cli import main as cli_main

    with apply_variant(sys.argv[1]) as config:
        if config:
            raise SystemExit(f"variant {sys.argv[1]!r} changes PoissonConfig fields ({config}); not supported here")
        return cli_main(["bench"] + sys.argv[2:])


if __name__ == "__main__":
    sys.exit(main())
