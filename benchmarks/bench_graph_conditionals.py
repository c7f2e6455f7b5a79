"""What a CUDA graph's conditional nodes cost, beside plain kernel nodes (CUDA only).

The solver's convergence loop is a ``wp.capture_while`` whose body is a ``wp.capture_if`` (V-cycle or SOR
fallback), a V-cycle of ~24 launches and the check. This times, per loop iteration, graphs of ``L`` empty-kernel
launches: unrolled (no conditional node), inside a ``capture_while`` (the body ends with a one-thread countdown),
and inside a ``capture_while`` whose body is a ``capture_if``; the differences are what the conditional nodes add.
Each graph is replayed 5 times after a warm-up; the median replay, CUDA events around it.

    python benchmarks/bench_graph_conditionals.py [ITERATIONS] [LAUNCHES_PER_ITERATION]
"""
import sys

import numpy as np
import warp as wp

wp.config.log_level = wp.LOG_WARNING


@wp.kernel
def touch(a: wp.array(dtype=int)):
    if a[0] < 0:  # never: an empty kernel that reads its argument
        a[0] = 0


@wp.kernel
def set_value(value: int, a: wp.array(dtype=int)):
    a[0] = value


@wp.kernel
def countdown(state: wp.array(dtype=int)):
    state[0] = state[0] - 1


def main():
    iterations = int(sys.argv[1]) if len(sys.argv) > 1 else 50
    launches = int(sys.argv[2]) if len(sys.argv) > 2 else 24
    dev = wp.get_device("cuda:0")
    a = wp.zeros(1, dtype=int, device=dev)
    state = wp.zeros(1, dtype=int, device=dev)
    flag = wp.ones(1, dtype=int, device=dev)
    e0, e1 = wp.Event(dev, enable_timing=True), wp.Event(dev, enable_timing=True)

    def body():
        for _ in range(launches):
            wp.launch(touch, dim=1024, inputs=[a], device=dev)

    def loop_body():
        body()
        wp.launch(countdown, dim=1, inputs=[state], device=dev)

    def if_body():
        wp.capture_if(flag, on_true=body, on_false=lambda: wp.launch(touch, dim=1, inputs=[a], device=dev))
        wp.launch(countdown, dim=1, inputs=[state], device=dev)

    def unrolled():
        for _ in range(iterations):
            body()
            wp.launch(touch, dim=1, inputs=[a], device=dev)  # stands for the countdown

    def looped(inner):
        def f():
            wp.launch(set_value, dim=1, inputs=[iterations, state], device=dev)
            wp.capture_while(state, inner)
        return f

    results = {}
    for name, build in (("unrolled", unrolled), ("while", looped(loop_body)), ("while+if", looped(if_body))):
        with wp.ScopedCapture(device=dev) as cap:
            build()
        times = []
        for r in range(6):
            dev.stream.record_event(e0)
            wp.capture_launch(cap.graph)
            dev.stream.record_event(e1)
            wp.synchronize_event(e1)
            if r:
                times.append(wp.get_event_elapsed_time(e0, e1) * 1e3 / iterations)
        results[name] = float(np.median(times))
    name = dev.name
    print(f"{name}: per iteration of {launches} + 1 launches (us): " +
          ", ".join(f"{k} {v:.1f}" for k, v in results.items()))
    print(f"  per launch node {results['unrolled'] / (launches + 1):.2f} us; while adds "
          f"{results['while'] - results['unrolled']:.1f} us an iteration, if adds "
          f"{results['while+if'] - results['while']:.1f} us more")


if __name__ == "__main__":
    main()
