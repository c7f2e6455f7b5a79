bash .gpu/b/stage.sh >/dev/null 2>&1
source benchmarks/cuda_env.sh $OUT >/dev/null
LAYERED_SAFETY_TEST_DEVICE=cuda:0 timeout -s INT -k 20 150 python3 -m pytest -q -p no:cacheprovider tests/test_poisson.py tests/test_pipeline.py > $OUT/tests_cuda_poisson_pipeline.txt 2>&1
echo "pytest exit $?"; grep -E "passed|failed|error" $OUT/tests_cuda_poisson_pipeline.txt | tail -1; grep -E "^(FAILED|ERROR)" $OUT/tests_cuda_poisson_pipeline.txt | cut -c1-200 | head
timeout 150 python3 -m layered_safety.cli bench --device cuda:0 --sizes 120x120x18,256x256x32,512x512x64 --frames 15 --points 20000 --no-baselines --solver multigrid --json $OUT/bench_cuda.json 2>&1 | tail -24
