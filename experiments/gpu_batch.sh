#!/usr/bin/env bash
# The GPU runs: 10,000 curvatures x 20 s in one command, the loop's throughput and profile
# at the best batch (issue 15), and tuning runs (issue 13). For the lent device machine
# (one H100: jax 0.11.2 CUDA on Python 3.12, no mujoco, no network), from the repository root.
#
# Here, with network, once (about 33 MB of cp312 wheels, evosax's included, into .whl/,
# git-ignored locally):
#   mkdir -p .git/info && echo /.whl/ >> .git/info/exclude
#   bash experiments/gpu_batch.sh wheels
# There (carry .whl; results under $OUT, at most 8 files come back):
#   bash experiments/gpu_batch.sh install                      # mujoco wheels + this package
#   bash experiments/gpu_batch.sh batch10k "$OUT/batch_10k"     # 10,000 curvatures, oracle vision
#   bash experiments/gpu_batch.sh throughput "$OUT/bench"       # benchmark.py sweep + profile
#   bash experiments/gpu_batch.sh trace "$OUT/trace"            # XLA profile of one batch run
#   bash experiments/gpu_batch.sh tunecost "$OUT/tunecost" [ARGS]  # gradient vs forward cost
#     (experiments/studies/gradient_cost),
#     e.g. --n 11 --duration 20 --env-batch 11 --extra jacfwd:20:1:11 (forward mode)
#   bash experiments/gpu_batch.sh tuners "$OUT/tuners" [ARGS]   # adam vs CMA-ES
#     (experiments/studies/tuner_vs_cmaes)
#   bash experiments/gpu_batch.sh tune DIR SECONDS [ARGS]       # optimize_gains.py, resumable,
#     e.g. --method cmaes --contact smooth mujoco --train-exact (the contact ensemble), with
#     --tune-damping for the tangential damping that the MuJoCo contact's chatter needs
# Each run prints its own wall time; batch10k's summary.json holds compile, run, device busy
# and idle times and both rates (end to end, and on the device).
set -euo pipefail
cmd="${1:?usage: gpu_batch.sh wheels|install|batch10k|throughput|trace|tunecost|tuners|tune ...}"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
# On the lent machines: keep NVLink multicast off (KINDS.md).
export NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1
site=/tmp/site

case "$cmd" in
  wheels)
    python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 \
      --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
      --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
      --platform manylinux1_x86_64 -d .whl \
      mujoco==4.0.1 mujoco-core==4.0.1 mujoco-studio==4.0.1 mujoco-studio-wasm==4.0.1 \
      mujoco-mjx==3.17.0 glfw pyopengl trimesh evosax==0.3.2 dotmap
    du -sh .whl
    ;;
  install)
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
      --target "$site" .whl/*.whl
    # The package itself, laid out as installed (vaufic_jax.scenes lives in scenes/, so a
    # plain PYTHONPATH to the checkout misses it; pyproject's setuptools >= 68 may be absent).
    rm -rf "$site/vaufic_jax" && cp -r vaufic_jax "$site/" && cp -r scenes "$site/vaufic_jax/scenes"
    # From /tmp: in the checkout, python -c would import its vaufic_jax (without scenes/).
    (cd /tmp && PYTHONPATH="$site" python3 -c \
      "import jax, mujoco, vaufic_jax.batch; print(jax.devices(), mujoco.__version__)")
    ;;
  batch10k)
    out="${2:?output folder}"
    # One chunk of 10,000 (auto: up to 16,384 per GPU); the device's rate grows with the batch.
    PYTHONPATH="$site" python3 experiments/batch_eval.py --n 10000 --vision oracle \
      --duration 20 --seed 0 --out "$out" --no-progress 2>&1 | tee "$out.log"
    # What comes back: at most 8 files of 16 MB (rows.csv of 10,000 rows is ~25 MB).
    gzip -f "$out/rows.csv"
    (cd "$out" && tar -czf plots.tgz dist_*.png && rm dist_*.png)
    ;;
  throughput)
    out="${2:?output folder}"
    # The whole loop at growing batches (2 s simulated each: past the first contact), and the
    # profile at the best batch (mjx.step alone vs the loop, in contact and free).
    PYTHONPATH="$site" python3 experiments/benchmark.py --out "$out" \
      --batches 4096,16384,32768,65536,131072 --duration 2 --repeats 1 2>&1 | tee "$out.log"
    ;;
  trace)
    out="${2:?output folder}"
    # An XLA trace (TensorBoard / XProf: kernels, their times, host gaps) of a 16,384-env
    # chunk of 1 s: what limits the loop on the device.
    PYTHONPATH="$site" python3 experiments/batch_eval.py --n 16384 --vision oracle \
      --duration 1 --seed 0 --out "$out" --no-progress --profile "$out/xla_trace" 2>&1 \
      | tee "$out.log"
    tar -C "$out" -czf "$out/xla_trace.tgz" xla_trace && rm -rf "$out/xla_trace"
    ;;
  tunecost)
    out="${2:?output folder}"
    # One gradient of the training batch against its forward loss, one environment at a time
    # (lax.map) and the batch vmapped (--env-batch), each in its own process.
    shift 2
    PYTHONPATH="$site" python3 experiments/studies/gradient_cost/gradient_cost.py --out "$out" \
      "$@" 2>&1 | tee "$out.log"
    ;;
  tuners)
    out="${2:?output folder}"
    # adam (gradients through the loop) vs CMA-ES, 3 seeds, the same rollout budget.
    shift 2
    PYTHONPATH="$site" python3 experiments/studies/tuner_vs_cmaes/tuner_vs_cmaes.py --out "$out" \
      "$@" 2>&1 | tee "$out.log"
    ;;
  tune)
    out="${2:?output folder}"
    limit="${3:?wall-clock limit, s}"
    # optimize_gains.py under a wall-clock limit (the lent machine's calls last at most 10
    # minutes): the same command again resumes from out/checkpoint (every finished step or
    # generation is there), and once all steps are done it evaluates and writes summary.json.
    shift 3
    mkdir -p "$(dirname "$out")"  # its log sits beside it
    timeout --signal=INT "$limit" env PYTHONPATH="$site" python3 tuning/optimize_gains.py \
      --out "$out" "$@" >>"$out.log" 2>&1 || echo "tune: exit $? (124: the limit)"
    ;;
  *)
    echo "unknown command $cmd" >&2
    exit 2
    ;;
esac
