#!/usr/bin/env bash
# The CUDA checks of issue 6 in one device call: tests on cuda:0, the Poisson A/B, the benchmarks.
#
# The bundle: benchmarks/cuda_bundle.sh (once per machine, here). On the device machine (../shared/gpu/README.md),
# right after staging part a of the bundle:
#   run(command="bash .gpu/b/stage.sh && bash benchmarks/cuda_check.sh", carry=[".gpu/b"])
# or, on a machine that is still warm and staged:
#   run(command="bash benchmarks/cuda_check.sh")      (FULL_TESTS=1 bash benchmarks/cuda_check.sh: the whole suite)
# QUICK=1 (default): the Poisson, field, pipeline and mapping tests, the A/B and the bench at 120x120x18 and
# 256x256x32; QUICK=0: every test file and every size. BASE=DIR: a copy of an older tree (src/, kernels/, e.g.
# `git archive <commit> src kernels | tar -x -C DIR`) for the A/B's "base" row.
# FULL_TESTS=1: only the whole test suite, every file and no -k, on cuda:0 (LAYERED_SAFETY_TEST_DEVICE=cuda:0, so
# nothing runs on the CPU device; the cpu_only tests skip), into $OUT/tests_cuda_full.txt; no A/B and no bench
# (the suite alone takes a good part of a call's 10 minutes). FULL_TESTS_TIMEOUT (default 540 s) bounds it; the
# summary line and the first 30 FAILED/ERROR lines are printed.
# Results go to $OUT (what comes back from the device); the last lines of each step are printed.
source "$(dirname "$0")/cuda_env.sh" /tmp/cuda_check
QUICK=${QUICK:-1}
git rev-parse --short HEAD 2>/dev/null | tee "$OUT/rev.txt"
ab_base=""
if [ -n "${BASE:-}" ] && [ -d "$BASE/src/layered_safety" ]; then
  rm -rf /tmp/ab_base && mkdir -p /tmp/ab_base && cp -r "$BASE/src/layered_safety" /tmp/ab_base/ \
    && cp -r "$BASE/kernels" /tmp/ab_base/layered_safety/kernels && ab_base=/tmp/ab_base
fi
if [ "${FULL_TESTS:-0}" = 1 ]; then
  # SIGINT at the time limit: pytest stops and still writes the summary of what ran.
  LAYERED_SAFETY_TEST_DEVICE=cuda:0 timeout -s INT -k 30 ${FULL_TESTS_TIMEOUT:-540} \
    python3 -m pytest -q -p no:cacheprovider --continue-on-collection-errors tests > "$OUT/tests_cuda_full.txt" 2>&1
  echo "pytest exit status $?"
  grep -E "passed|failed|error" "$OUT/tests_cuda_full.txt" | tail -1
  grep -E "^(FAILED|ERROR)" "$OUT/tests_cuda_full.txt" | cut -c1-200 | head -30
  exit 0
fi
# The device's Warp has no CPU compiler: LAYERED_SAFETY_TEST_DEVICE=cuda:0 puts every test on cuda:0 (a test run
# on the CPU device would fail there with "'NoneType' object has no attribute 'wp_compile_cpp'", which is not a
# CUDA failure); the cpu_only tests skip. -k "not cpu" stays the default (no [cpu] cases are left to deselect).
if [ "$QUICK" = 1 ]; then
  files="tests/test_poisson.py tests/test_field.py tests/test_pipeline.py tests/test_mapping.py"
else
  files="tests/"
fi
files=${FILES:-$files}
LAYERED_SAFETY_TEST_DEVICE=cuda:0 timeout ${TESTS_TIMEOUT:-400} python3 -m pytest -q -p no:cacheprovider --continue-on-collection-errors -k "${TESTS_K:-not cpu}" $files \
  > "$OUT/tests_cuda.txt" 2>&1
grep -E "passed|failed" "$OUT/tests_cuda.txt" | tail -1
grep -E "^(FAILED|ERROR)" "$OUT/tests_cuda.txt" | cut -c1-160 | head -20
AB_BASE=$ab_base AB_SIZES=${AB_SIZES:-all} timeout ${AB_TIMEOUT:-240} python3 benchmarks/ab_poisson_cuda.py 2>&1 | tail -10
timeout ${PROFILE_TIMEOUT:-120} python3 benchmarks/profile_kernels.py ${PROFILE_ARGS:-120 18 default tile} > "$OUT/profile.txt" 2>&1; grep -v Module "$OUT/profile.txt" | tail -28
if [ "$QUICK" = 1 ]; then sizes="120x120x18,256x256x32"; else sizes="120x120x18,256x256x32,512x512x64"; fi
sizes=${SIZES:-$sizes}
timeout ${BENCH_TIMEOUT:-300} python3 -m layered_safety.cli bench --device cuda:0 --sizes $sizes --frames ${BENCH_FRAMES:-20} --points ${BENCH_POINTS:-20000,200000} --no-baselines \
  --solver multigrid --json "$OUT/bench_cuda.json" 2>&1 | tail -14
