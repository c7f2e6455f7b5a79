"""CUDA: what a grid-wide barrier inside one persistent launch costs, against a kernel launch of a CUDA graph.

The solver's frame at 120 x 120 x 18 is ~170 dependent launches of a few microseconds each, most of it the launch's
own latency. A persistent kernel (every block resident, a software barrier between the passes) would replace each
launch by a barrier. This measures, on the card, per pass:

* ``graph``: a kernel node of a captured graph that does one pass (read a neighbour, write a cell) over n cells;
* ``barrier``: the same pass inside one launch of ``blocks`` x ``block_dim`` threads (grid-stride), the passes
  separated by the grid V-cycle's grid barrier (``kernels.poisson.grid_barrier``); each launch also pays one
  memset of the barrier's counter, spread over its passes.

    python benchmarks/bench_grid_barrier.py [cells=129600] [passes=200]

CUDA only; prints a table and writes ``$OUT/grid_barrier.json`` (or ``/tmp``).
"""
import json
import os
import sys

import numpy as np
import warp as wp

from layered_safety.kernels.poisson import grid_barrier

wp.config.quiet = True


@wp.kernel
def one_pass(src: wp.array(dtype=wp.float64), dst: wp.array(dtype=wp.float64)):
    i = wp.tid()
    n = src.shape[0]
    dst[i] = wp.float64(0.5) * (src[i] + src[(i + 1) % n])


@wp.kernel(module="unique")
def passes_in_one_launch(passes: int, a: wp.array(dtype=wp.float64), b: wp.array(dtype=wp.float64),
                         counter: wp.array(dtype=int), state: wp.array(dtype=int)):
    blk, lane = wp.tid()
    n = a.shape[0]
    stride = wp.block_dim() * counter.shape[0]
    for p in range(passes):
        for i in range(blk * wp.block_dim() + lane, n, stride):
            if p % 2 == 0:
                b[i] = wp.float64(0.5) * (a[i] + a[(i + 1) % n])
            else:
                a[i] = wp.float64(0.5) * (b[i] + b[(i + 1) % n])
        grid_barrier(counter, p + 1, 50000000, state)


def main():
    cells = int(sys.argv[1]) if len(sys.argv) > 1 else 129600
    passes = int(sys.argv[2]) if len(sys.argv) > 2 else 200
    dev = wp.get_device("cuda:0")
    sms = dev.sm_count
    rng = np.random.default_rng(0)
    a0 = rng.random(cells)
    a = wp.array(a0, dtype=wp.float64, device=dev)
    b = wp.zeros_like(a)
    e0, e1 = wp.Event(dev, enable_timing=True), wp.Event(dev, enable_timing=True)

    def timed(fn, reps=5):
        fn()
        ts = []
        for _ in range(reps):
            dev.stream.record_event(e0)
            fn()
            dev.stream.record_event(e1)
            wp.synchronize_event(e1)
            ts.append(wp.get_event_elapsed_time(e0, e1))
        return float(np.median(ts))

    with wp.ScopedCapture(device=dev) as cap:
        for p in range(passes):
            wp.launch(one_pass, dim=cells, inputs=[a, b] if p % 2 == 0 else [b, a], device=dev)
    rows = {"device": dev.name, "cells": cells, "passes": passes, "sm_count": sms,
            "graph_us_per_pass": timed(lambda: wp.capture_launch(cap.graph)) * 1e3 / passes}
    ref = None
    a.assign(a0)
    wp.capture_launch(cap.graph)
    ref = (a.numpy() if passes % 2 == 0 else b.numpy()).copy()
    for per_sm, bd in ((1, 1024), (1, 512), (2, 512), (1, 256), (4, 256)):
        blocks = per_sm * sms
        counter = wp.zeros(blocks, dtype=int, device=dev)  # [0] is the barrier's; the length is the grid
        state = wp.zeros(8, dtype=int, device=dev)  # [4] = 1: a barrier timed out (kernels.poisson.grid_barrier)

        def run():
            counter.zero_()
            wp.launch_tiled(passes_in_one_launch, dim=(blocks,), block_dim=bd, device=dev,
                            inputs=[passes, a, b, counter, state])

        a.assign(a0)
        run()
        got = a.numpy() if passes % 2 == 0 else b.numpy()
        same = bool(np.array_equal(got, ref))
        us = timed(run) * 1e3 / passes
        rows[f"barrier_{blocks}x{bd}_us_per_pass"] = us
        rows[f"barrier_{blocks}x{bd}_same_bits"] = same
        rows[f"barrier_{blocks}x{bd}_timed_out"] = int(state.numpy()[4])
    for k, v in rows.items():
        print(f"{k:40s} {v}")
    out = os.environ.get("OUT", "/tmp")
    with open(os.path.join(out, "grid_barrier.json"), "w") as f:
        json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
