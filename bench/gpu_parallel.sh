#!/usr/bin/env bash
# The GPU rows that docs/benchmarks.md still lacks, in one machine start: each phase starts its
# benchmark processes at once, so they compile side by side (XLA compiles on the host's cores), and
# they time one at a time (BENCH_TIMING_LOCK: bench/common.py's timing_turn holds a file lock around
# every timed row and profile). A process's compile can still overlap another's timing (the GPU's
# convolution autotuning runs while compiling): the JSON of each row says the lock was used.
#
#   OUT=DIR bash bench/gpu_parallel.sh [sim] [train] [variants]   # default: sim, then train
#
# Past one command's time limit, start it in the background on the warm machine and collect the
# bundle in later commands:
#   (OUT=/tmp/gp setsid nohup bash bench/gpu_parallel.sh > /tmp/gp.log 2>&1 &)   # first command
#   sleep 500; cp /tmp/gp/gpu_parallel.tar.gz "$OUT"/                             # each later one
#
# sim:   bench/sim_throughput.py, insertion, 1024 envs (4096 for two variants), 120x160 top camera, for
#        MJX's solver loop as a while loop or with a fixed trip count (envs/solver_loop.py), XLA's loops as
#        CUDA-graph command buffers or not, the small linear algebra as library calls or unrolled
#        (envs/small_linalg.py), ls_iterations=3, and MJX's Warp physics (warp: --impl warp, which
#        needs warp-lang). SIM_PROFILE=N traces N more calls of each row
#        (bench/sim_throughput.py --profile: where the GPU's time goes).
# train: bench/train_throughput.py at 480x640, batch 32, bfloat16, one background per step: one seed
#        (timed, then 3 traced steps: where the time goes), then one seed with frozen BatchNorm; 4 and
#        10 vmapped seeds (SEEDS=4 for the 4 only; XLA plans 25 GiB for 10 seeds); SEED_AXES=vmap,map
#        (default vmap) adds the same seed counts as a loop over seeds (--seed-axis map); TRAIN_XLA_FLAGS
#        adds a one-seed row compiled with those XLA flags (e.g. command buffers).
# variants: one-seed rows of the same step (timed, then 3 traced steps) for the ways the convolutions
#        can run: 1x1 convolutions as matrix products or cuDNN convolutions (WAVELET_JAX_POINTWISE),
#        ResNet18's conv1 as one 7x7/2 convolution or space to depth (model.stem), the EfficientNet's
#        depthwise convolutions as cuDNN's or shift-and-add (model.depthwise), frozen BatchNorm, the
#        parameters as one flat vector (flat_params; the *_flat rows), and
#        without XLA's command buffers (their trace names every fusion). The matrix-product rows run
#        with XLA's Triton GEMM fusion off (--xla_gpu_enable_triton_gemm=false; with it on, jax 0.11.2's
#        XLA aborts compiling them on an H100, docs/benchmarks.md); conv_nt is the default step with it
#        off too, to compare with; earlier_forms runs GroupNorm and the max-pool in their earlier forms
#        (WAVELET_JAX_GROUPNORM=flax WAVELET_JAX_MAXPOOL=window; wavelet_jax/models/trunk_ops.py),
#        dot_s2d_flat_gn_sums GroupNorm differentiated by JAX (WAVELET_JAX_GROUPNORM=sums), s2d the
#        default step with conv1 as space to depth; the *_graphs_without_convs rows leave the cuDNN
#        convolutions outside XLA's command buffers (XLA's default; train_throughput.py otherwise adds
#        --xla_gpu_enable_command_buffer=+CONVOLUTION, wavelet_jax/xla_flags.py). The rows compile side by side and wait for each other
#        (BENCH_READY_DIR) before timing, so none is timed while another still autotunes on the GPU.
#        TRAIN_VARIANTS: a comma list of the names below (default all of them).
# Results land in $OUT/results (bundled into $OUT/gpu_parallel.tar.gz every 20 s and at the end, so a
# command stopped at its time limit still returns what finished). LIMIT: seconds per process (1500).
# For a quick check of the script itself (on a CPU, say): SIM_TASK, SIM_BATCH (1024), SIM_BATCHES
# (1024,4096), SIM_VARIANTS (a comma list of the sim names below; default all of them) and TRAIN_EXTRA
# (arguments appended to every train row, e.g. "--tiny --image 64x64").
set -uo pipefail
SIM_VARIANTS=${SIM_VARIANTS:-}
TRAIN_VARIANTS=${TRAIN_VARIANTS:-}
cd "$(dirname "$0")/.."
: "${OUT:?set OUT to a directory}"
R="$OUT/results"
export JAX_COMPILATION_CACHE_DIR="${JAX_COMPILATION_CACHE_DIR:-/tmp/wavelet_jax_jax_cache}"
export BENCH_TIMING_LOCK="${BENCH_TIMING_LOCK:-$R/timing.lock}"  # one lock for instances run side by side
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # processes share the card's memory as they need it
LIMIT=${LIMIT:-1500}
SEEDS=${SEEDS:-4,10}
SEED_AXES=${SEED_AXES:-vmap}
SIM_TASK=${SIM_TASK:-insertion}
SIM_BATCH=${SIM_BATCH:-1024}
SIM_BATCHES=${SIM_BATCHES:-1024,4096}
phases=("$@")
[ ${#phases[@]} -eq 0 ] && phases=(sim train)
GPU=$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -n1 | grep -oiE '[A-Z][0-9]{3}' | head -n1 | tr 'A-Z' 'a-z')
GPU=${GPU:-gpu}
CB="--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"

PIDS=()
job() {  # name command...: run in the background under LIMIT, log to $R/name.log, note the end in $R/progress
  local name=$1; shift
  ( timeout --signal=KILL "$LIMIT" "$@" >"$R/$name.log" 2>&1
    echo "$name rc=$? at $((SECONDS - T0))s" >>"$R/progress" ) &
  PIDS+=($!)
}
sim() {  # name linalg solver-loop xla-flags batches physics [impl]
  [ -n "${REGISTER:-}" ] && { SIM_NAMES+=" $1"; return 0; }
  case ",${SIM_VARIANTS:-$1}," in *",$1,"*) ;; *) return 0 ;; esac  # SIM_VARIANTS: only these names
  local flags="${XLA_FLAGS:-}${4:+ $4}" vars=(WAVELET_JAX_LINALG="$2" WAVELET_JAX_SOLVER_LOOP="$3")
  flags=${flags# }
  [ -n "$flags" ] && vars+=(XLA_FLAGS="$flags")  # never a blank XLA_FLAGS: XLA reads that as a file name
  job "sim_$1" env "${vars[@]}" \
    python bench/sim_throughput.py --task "$SIM_TASK" --parts physics,combined --batch "$5" --res 120x160 \
    --seconds 2 --physics "$6" --impl "${7:-jax}" --profile "${SIM_PROFILE:-0}" --out "$R/sim_throughput_${GPU}_parallel_$1.json"
}
sim_variants() {  # the simulation variants: the one list of their names and settings
  sim while_library "" while "" "$SIM_BATCH" ""
  sim while_library_ls3 "" while "" "$SIM_BATCH" ls_iterations=3
  sim fixed_library "" fixed "" "$SIM_BATCH" ""
  sim fixed_library_cmdbuf "" fixed "$CB" "$SIM_BATCHES" ""
  sim while_library_cmdbuf "" while "$CB" "$SIM_BATCH" ""
  sim fixed_unrolled unrolled fixed "" "$SIM_BATCH" ""
  sim fixed_unrolled_cmdbuf unrolled fixed "$CB" "$SIM_BATCHES" ""
  sim fixed_unrolled_cmdbuf_ls3 unrolled fixed "$CB" "$SIM_BATCH" ls_iterations=3
  sim warp "" while "" "$SIM_BATCHES" "" warp  # MJX's Warp physics (needs warp-lang; envs/warp_impl.py)
}
train_variant() {  # name pointwise-mode model-variant xla-flags [groupnorm/maxpool]: a one-seed train row (phase variants)
  [ -n "${REGISTER:-}" ] && { TRAIN_NAMES+=" $1"; return 0; }
  selected "$1" || return 0
  local forms=${5:-vjp/slices}
  local flags="${XLA_FLAGS:-}${4:+ $4}" vars=(WAVELET_JAX_POINTWISE="$2" WAVELET_JAX_GROUPNORM="${forms%/*}" WAVELET_JAX_MAXPOOL="${forms#*/}")
  flags=${flags# }
  [ -n "$flags" ] && vars+=(XLA_FLAGS="$flags")
  job "variant_$1" env "${vars[@]}" $(train "variant_$1" --dtypes= --seeds 1 --profile 3 ${3:+--variant $3})
}
NT="--xla_gpu_enable_triton_gemm=false"  # the dot rows need it: XLA's Triton GEMM fusion aborts on them
selected() { case ",${TRAIN_VARIANTS:-$1}," in *",$1,"*) return 0 ;; *) return 1 ;; esac; }  # TRAIN_VARIANTS: only these
train_variants() {  # the training-step variants: the one list of their names and settings
  train_variant conv conv "" ""
  train_variant earlier_forms conv "" "" flax/window  # GroupNorm and max-pool as before wavelet_jax/models/trunk_ops.py
  train_variant s2d conv model.stem=space_to_depth ""
  train_variant conv_nt conv "" "$NT"
  train_variant dot dot "" "$NT"
  train_variant dot_s2d dot model.stem=space_to_depth "$NT"
  train_variant dot_s2d_shift dot model.stem=space_to_depth,model.depthwise=shift "$NT"
  train_variant dot_s2d_frozen_bn dot model.stem=space_to_depth,model.norm=frozen_bn "$NT"
  # the parameters as one flat vector per seed (config.flat_params, wavelet_jax/train/flat.py)
  train_variant dot_s2d_flat dot model.stem=space_to_depth,flat_params=True "$NT"
  train_variant dot_s2d_flat_frozen_bn dot model.stem=space_to_depth,model.norm=frozen_bn,flat_params=True "$NT"
  # GroupNorm differentiated by JAX (WAVELET_JAX_GROUPNORM=sums; the default vjp has its gradient written out)
  train_variant dot_s2d_flat_gn_sums dot model.stem=space_to_depth,flat_params=True "$NT" sums/slices
  train_variant dot_s2d_no_cmdbuf dot model.stem=space_to_depth "$NT --xla_gpu_enable_command_buffer="
  # XLA's own command buffers, without the +CONVOLUTION that train_throughput.py adds (wavelet_jax/xla_flags.py)
  train_variant conv_graphs_without_convs conv "" "$NO_CONV_GRAPHS"
  train_variant dot_s2d_graphs_without_convs dot model.stem=space_to_depth "$NT $NO_CONV_GRAPHS"
}
NO_CONV_GRAPHS="--xla_gpu_enable_command_buffer=-CONVOLUTION"
SIM_NAMES=""; REGISTER=1 sim_variants
TRAIN_NAMES=""; REGISTER=1 train_variants
for v in ${SIM_VARIANTS//,/ }; do
  case " $SIM_NAMES " in *" $v "*) ;; *) echo "bench/gpu_parallel.sh: SIM_VARIANTS: unknown variant '$v' (known:$SIM_NAMES)" >&2; exit 2 ;; esac
done
for v in ${TRAIN_VARIANTS//,/ }; do
  case " $TRAIN_NAMES " in *" $v "*) ;; *) echo "bench/gpu_parallel.sh: TRAIN_VARIANTS: unknown variant '$v' (known:$TRAIN_NAMES)" >&2; exit 2 ;; esac
done
for a in ${SEED_AXES//,/ }; do
  case $a in vmap|map) ;; *) echo "bench/gpu_parallel.sh: SEED_AXES: unknown seed axis '$a' (known: vmap map)" >&2; exit 2 ;; esac
done
for phase in "${phases[@]}"; do
  case $phase in sim|train|variants) ;; *) echo "bench/gpu_parallel.sh: unknown phase '$phase' (known: sim train variants)" >&2; exit 2 ;; esac
done

mkdir -p "$R"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv >"$R/nvidia_smi.txt" 2>&1
T0=$SECONDS
bundle() { tar -czf "$OUT/gpu_parallel.tar.gz.tmp" -C "$OUT" results && mv "$OUT/gpu_parallel.tar.gz.tmp" "$OUT/gpu_parallel.tar.gz"; }
( while sleep 20; do bundle; done ) </dev/null >/dev/null 2>&1 &  # off the output: its sleep outlives a kill
BUNDLER=$!
trap 'kill $BUNDLER 2>/dev/null; bundle' EXIT

train() {  # name args...: the train_throughput command line (args without spaces or empty values)
  local name=$1; shift
  echo python bench/train_throughput.py --image 480x640 --batch 32 --dtypes bfloat16 --seed-dtype bfloat16 \
    --backgrounds 1 --repeats 10 "$@" ${TRAIN_EXTRA:-} --out "$R/train_throughput_${GPU}_parallel_$name.json"
}

for phase in "${phases[@]}"; do
  case $phase in
    sim)
      sim_variants
      wait "${PIDS[@]}"; PIDS=() ;;
    train)
      for a in ${SEED_AXES//,/ }; do
        for s in ${SEEDS//,/ }; do
          n="seeds$s"; [ "$a" = vmap ] || n="seeds${s}_$a"
          job "train_$n" $(train "$n" --dtypes= --seeds "$s" --seed-axis "$a")
        done
      done
      job train_seeds1 bash -c "$(train seeds1_profile --seeds 1 --profile 3) && $(train seeds1_frozen_bn --seeds 1 --variant model.norm=frozen_bn)"
      if [ -n "${TRAIN_XLA_FLAGS:-}" ]; then  # one more one-seed row compiled with these XLA flags
        job train_seeds1_xla_flags env XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }$TRAIN_XLA_FLAGS" $(train seeds1_xla_flags --seeds 1)
      fi
      wait "${PIDS[@]}"; PIDS=() ;;
    variants)  # timed one at a time only once every row has compiled (bench/common.py's start barrier)
      SELECTED=0; for v in $TRAIN_NAMES; do selected "$v" && SELECTED=$((SELECTED + 1)); done
      export BENCH_READY_DIR="$R/ready_variants" BENCH_READY_COUNT=$SELECTED BENCH_READY_TIMEOUT=$((LIMIT / 2))
      train_variants
      wait "${PIDS[@]}"; PIDS=()
      unset BENCH_READY_DIR BENCH_READY_COUNT BENCH_READY_TIMEOUT ;;
  esac
  echo "phase $phase done at $((SECONDS - T0))s" >>"$R/progress"
done
cat "$R/progress"
