#!/usr/bin/env bash
# Every GPU measurement of benchmarks/RESULTS.md in one call, each step time-boxed.
# Usage: OUT=/some/dir bash benchmarks/gpu_suite.sh   (results.jsonl and suite.log land in $OUT)
# The GPU image lacks brax, mujoco, gymnax and tyro (with its dependencies). Fetch them into .whl/ with
#   ../shared/device/fetch_wheels.sh && ../shared/device/fetch_wheels.sh tyro==1.0.17 docstring-parser==0.18.0 \
#     typeguard==4.7.0 shtab==1.14.2 rich==15.0.0 markdown-it-py==4.3.0 mdurl==0.1.2 pygments==2.21.0 typing-extensions==4.16.0
# and install them at the start of the device call as that script's header says (carry [".whl"]).
set -u
OUT=${OUT:-/tmp/gpu_suite}
mkdir -p "$OUT" /tmp/gpu_suite_logs
export PYTHONUNBUFFERED=1
EXECUTOR=${EXECUTOR:-erdos_renyi}  # CNAP timings do not depend on the executor's weights.
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/suite.log"

step() {  # step NAME SECONDS COMMAND...: runs COMMAND under a time limit and keeps its log's tail.
  local name=$1 limit=$2
  shift 2
  local start=$SECONDS
  timeout "$limit" "$@" > "/tmp/gpu_suite_logs/$name.log" 2>&1
  local status=$?
  { echo "== $name: exit $status after $((SECONDS - start)) s: $*"; grep -v -i "warn\|warp" "/tmp/gpu_suite_logs/$name.log" | tr '\r' '\n' | tail -n 25; } >> "$OUT/suite.log"
}

bench() {  # bench NAME SECONDS ARGS...: a throughput.py run whose JSON joins results.jsonl.
  local name=$1 limit=$2
  shift 2
  step "$name" "$limit" python3 benchmarks/throughput.py --env humanoid --num-envs 2048 --json-out "/tmp/gpu_suite_logs/$name.json" "$@"
  [ -f "/tmp/gpu_suite_logs/$name.json" ] && { tr -d '\n' < "/tmp/gpu_suite_logs/$name.json"; echo; } >> "$OUT/results.jsonl"
}

# Four parts, so that each fits one 10-minute device call (default: all four). The limits
# leave room for a fresh machine, where compiling one humanoid training program took ~90 s.
# part1: PPO against the physics, CNAP d = 1 at the same batch, the data-parallel path on one
# device. part2: executor pretraining, a humanoid CLI run, Brax's PPO. part3: CNAP d = 2, 3
# on shorter rollouts (K^d leaves per state). part4: the paper's regime on humanoid as the
# figures train it: 5 seeds of one sampler, the four samplers x 5 seeds as lanes of one
# program, 20 seeds of one sampler (results in lanes.jsonl). speed: the issue-27 goals' rates,
# PPO beside CNAP d = 1 and d = 2 with the tree's matmuls at the platform's default and in bf16. flat: PPO and
# CNAP d = 1, 2 with the optimizer leaf by leaf and on one flat vector (`ppo.flat_optimizer`). compile: the
# seconds by phase (compilation apart) of one-update CLI runs of humanoid CNAP and PPO, then CNAP with GEMM autotuning off.
part=${1:-all}
if [ "$part" = all ] || [ "$part" = part1 ]; then
  bench ppo 200 --skip-brax --updates 3
  bench cnap_d1 150 --agent cnap --executor "$EXECUTOR" --skip-brax --skip-physics --updates 3
  step scaling 120 python3 benchmarks/scaling.py --env humanoid --envs-per-device 2048 --updates 3
fi
if [ "$part" = all ] || [ "$part" = part3 ]; then
  bench cnap_d2 250 --agent cnap --executor "$EXECUTOR" --gnn-steps 2 --unroll-length 16 --updates 2 --skip-brax --skip-physics
  bench cnap_d3 300 --agent cnap --executor "$EXECUTOR" --gnn-steps 3 --unroll-length 16 --updates 1 --skip-brax --skip-physics
fi
if [ "$part" = all ] || [ "$part" = part2 ]; then
  step pretrain_erdos_renyi 70 python3 -m cnap_jax.pretrain --graph erdos_renyi --out /tmp/gpu_suite_executor --replace
  step train_humanoid_fast 240 python3 -m cnap_jax.train --env humanoid --preset fast --total-steps 655360 --eval-episodes 16 --out /tmp/gpu_suite_runs
  for f in eval.json metrics.csv learning_curve.png; do cp /tmp/gpu_suite_runs/*/"$f" "$OUT/humanoid_fast_$f" 2>/dev/null; done
  bench brax 280 --skip-physics
fi
if [ "$part" = all ] || [ "$part" = part4 ]; then
  lanes="python3 benchmarks/seed_lanes.py --env humanoid --agent cnap --updates 2 --json-out $OUT/lanes.jsonl"
  step lanes_one_sampler_5 170 $lanes --seeds 5
  step lanes_four_samplers_20 190 $lanes --seeds 20 --lane-samplers manual_gaussian learned_gaussian reuse_policy learned_sampling
  step lanes_one_sampler_20 160 $lanes --seeds 20
fi
if [ "$part" = speed ]; then
  bench ppo 150 --skip-brax --skip-physics --updates 3
  bench cnap_d1 120 --agent cnap --executor "$EXECUTOR" --skip-brax --skip-physics --updates 3
  bench cnap_d1_bf16 120 --agent cnap --executor "$EXECUTOR" --skip-brax --skip-physics --updates 3 --tree-precision BF16_BF16_F32
  bench cnap_d2 120 --agent cnap --executor "$EXECUTOR" --gnn-steps 2 --skip-brax --skip-physics --updates 1
  bench cnap_d2_bf16 120 --agent cnap --executor "$EXECUTOR" --gnn-steps 2 --skip-brax --skip-physics --updates 1 --tree-precision BF16_BF16_F32
fi
if [ "$part" = flat ]; then
  # Each agent's pair one after the other, so that a call cut short keeps whole pairs.
  for flat in "" --flat-optimizer; do bench "ppo${flat:+_flat}" 150 --skip-brax --skip-physics --updates 3 $flat; done
  for flat in "" --flat-optimizer; do
    bench "cnap_d1${flat:+_flat}" 120 --agent cnap --executor "$EXECUTOR" --skip-brax --skip-physics --updates 3 $flat
  done
  for flat in "" --flat-optimizer; do
    bench "cnap_d2${flat:+_flat}" 120 --agent cnap --executor "$EXECUTOR" --gnn-steps 2 --skip-brax --skip-physics --updates 1 $flat
  done
fi
if [ "$part" = compile ]; then
  # The goal row "compile of one humanoid CNAP training program": one update of the CLI per agent, CNAP first and
  # PPO beside it, without the persistent cache; each run's processes.jsonl splits its seconds by phase.
  # Then CNAP once more with XLA's GEMM autotuning off: of a GPU compile it is the part that grows with the
  # number of distinct matmul shapes, while on the CPU the env is most of the program's compile (RESULTS.md,
  # "What the humanoid CLI compiles").
  for run in cnap ppo cnap_autotune0; do
    flags=${XLA_FLAGS:-}
    [ "$run" = cnap_autotune0 ] && flags="$flags --xla_gpu_autotune_level=0"
    step "compile_$run" 240 env XLA_FLAGS="$flags" python3 -m cnap_jax.train --env humanoid --preset fast \
      --agent "${run%_*}" --total-steps 327680 --eval-episodes 16 --no-compilation-cache --out /tmp/gpu_suite_compile --name "$run"
    cp "/tmp/gpu_suite_compile/$run/processes.jsonl" "$OUT/compile_${run}_processes.jsonl" 2>/dev/null
  done
fi
cat "$OUT/results.jsonl" "$OUT/lanes.jsonl" >> "$OUT/suite.log" 2>/dev/null
