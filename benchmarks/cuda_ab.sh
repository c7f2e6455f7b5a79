#!/usr/bin/env bash
# One device call for the solver A/B (ab_poisson_cuda.py), the per-kernel profile and the host-side profile, each
# time-boxed; on a staged machine (../shared/gpu/README.md). Env: AB_VARIANTS, AB_SIZES, AB_FRAMES, AB_TIMEOUT,
# PROFILE_ARGS, PROFILE_TIMEOUT, HOST_ARGS, HOST_TIMEOUT. Results under $OUT.
source "$(dirname "$0")/cuda_env.sh" /tmp/cuda_ab
AB_SIZES=${AB_SIZES:-120,256} timeout ${AB_TIMEOUT:-300} python3 benchmarks/ab_poisson_cuda.py 2>&1 | tail -24
timeout ${PROFILE_TIMEOUT:-60} python3 benchmarks/profile_kernels.py ${PROFILE_ARGS:-120 18 default} > "$OUT/profile.txt" 2>&1
grep -v Module "$OUT/profile.txt" | tail -30
timeout ${HOST_TIMEOUT:-40} python3 benchmarks/profile_host.py ${HOST_ARGS:-} > "$OUT/host.txt" 2>&1
head -32 "$OUT/host.txt" | cut -c1-150
