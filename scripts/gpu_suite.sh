#!/usr/bin/env bash
# The GPU runs, one part per call: `bash scripts/gpu_suite.sh PART OUT` on a GPU machine (docs/gpu.md).
#   bash scripts/gpu_suite.sh bench OUT   throughput: bare MJX vs closed loop at 16384 (first: the issues' size),
#                                         1024, 4096 and 65536 envs, with a profile of one call at 16384;
#                                         benchmark.json is rewritten after each size (a cut-off call keeps them)
#   bash scripts/gpu_suite.sh wall OUT    the Table II protocol's wall time (cold, warm, cached; 150 trials per
#                                         method) and the intent data + training wall time, added to
#                                         OUT/bench/benchmark.json
#   bash scripts/gpu_suite.sh multigpu OUT  on a machine of several GPUs: bare MJX and Ours at ${ENVS:-16384} envs
#                                         per GPU on one GPU and sharded over all (scaling efficiency), and the
#                                         Table II protocol over all GPUs; OUT/multigpu/benchmark.json (commit it
#                                         as eval/results/multigpu_<card>x<N>.json)
#   bash scripts/gpu_suite.sh precision OUT  bare MJX, Locomotion, Ours and FOG at 16384 envs at float32 matmul
#                                         precision (the default since 2026-12-21) and at JAX's default (TF32),
#                                         one after the other on the same card: OUT/highest, OUT/tf32
#   bash scripts/gpu_suite.sh targets OUT  issue 19's three targets in one call (429 s on 2026-12-22): bare MJX,
#                                         Locomotion, Ours and FOG at 16384 envs with the profile, at float32
#                                         (OUT/highest.json), the Table II protocol (150 trials per method) cold
#                                         and warm in a fresh process (OUT/table2_cold.json, phase times in it,
#                                         every chunk's wall and `chunk_profile`: one chunk of the protocol
#                                         itself profiled, its device time against its wall time per step),
#                                         then the four loops again at JAX's default (TF32; OUT/tf32.json)
#   bash scripts/gpu_suite.sh coldstart OUT  the Table II protocol (5 methods x 150 trials) once from a cold
#                                         start in a fresh process (phase times: setup, compile, rollout,
#                                         metrics; r_succ) for each ';'-separated XLA_FLAGS set of COLD_FLAGS
#                                         ("none" = no flags; default: none, autotuning off
#                                         (--xla_gpu_autotune_level=0), and that with Triton GEMMs off
#                                         (--xla_gpu_enable_triton_gemm=false): dots to cuBLAS, nothing to
#                                         compile for them): OUT/table2_cold*.json
#   bash scripts/gpu_suite.sh grouping OUT  the Table II protocol (5 methods x 150 trials) cold and warm in a fresh
#                                         process each, with each configuration's parameters once (the default,
#                                         OUT/table2_grouped.json) and one copy per batch row (OUT/table2_per_row.json):
#                                         phase times, compile_stages (trace / lower / XLA per function), every
#                                         chunk's wall; on the CPU the grouped form traced longer (docs/gpu.md)
#   bash scripts/gpu_suite.sh variants OUT  bare-physics attribution variants of the solver at 16384
#   bash scripts/gpu_suite.sh tables OUT  the powered evaluation: every method and variant on 1000 paired trials
#                                         (eval.evaluate's auto size on a GPU, seed ${SEED:-0}), cold in a fresh process;
#                                         OUT/evaluation_gpu.tgz (commit as eval/results/evaluation_gpu/, its table2.json
#                                         and table3.json also as eval/results/table2_gpu.json, table3_gpu.json)
#   bash scripts/gpu_suite.sh calibrate OUT  the world calibration's check of the default (calibrated) course: FOG at
#                                         the gains ${GAINS:-2.0,2.5,3.0} on 500 tuning trials each (OUT/calibrate/)
#   bash scripts/gpu_suite.sh world OUT   that check, then the baselines' sweep on the calibrated world at 300 tuning
#                                         trials a candidate, exported (OUT/tune_baselines/, with baseline_params.json);
#                                         then `tables` on the exported parameters
#   bash scripts/gpu_suite.sh authority OUT  the authority dose-response (eval/authority_sweep.py): constant alpha 0-1
#                                         by 0.1, Ours and the readings, 1000 paired trials a point, for each of
#                                         ${OPERATORS:-heldout ood} (OUT/authority/, OUT/authority_ood/; 246 + 220 s
#                                         on one H100 at 22ede02)
#   bash scripts/gpu_suite.sh faults OUT  faults in the loop (eval/faults.py): every method, 17 fault kinds x ${TRIALS:-24}
#                                         trials a kind and scenario plus 2 fault-free slots a cycle (10 200 faulted
#                                         trials over the five methods), seed ${SEED:-0}; OUT/faults/ (commit as
#                                         eval/results/faults_gpu/)
#   bash scripts/gpu_suite.sh eval OUT    the baselines' sweep on tuning seeds (exported to
#                                         uasc_jax/control/baseline_params.json, copied to OUT), then the
#                                         full Table II/III protocol (30 trials per scenario); OUT/eval.tgz
#   bash scripts/gpu_suite.sh push OUT    the push-recovery table: falls under 25/35/50/70 N handle pulls, lateral,
#                                         forward, backward, asphalt and rough, both foothold modes, 64 envs each,
#                                         and the 2 s / 38 N sustained pull (eval/push_recovery.py)
#   bash scripts/gpu_suite.sh tune OUT    the tuning at GPU size: ${ENVS:-256} envs per gradient iteration, ES with
#                                         ${PAIRS:-256} antithetic pairs at sigma ${SIGMA:-0.5}, random search at the same
#                                         budget, the float64 check beside it, snapshots selected on ${VAL:-128} pool
#                                         states, ${HELDOUT:-128} held-out trials, reverse mode a tick at a time
#                                         (GRAD_PATH, default ticks: XLA:GPU compiles it within a call, the scan
#                                         path's one program barely; TUNE_ARGS: more train.tune flags, e.g.
#                                         --operator K --population DIR); cut at TUNE_S (540 s), resumed by the same
#                                         part with RESUME=<previous OUT> (OUT/tune.tgz.NN, the compilation cache as
#                                         OUT/jaxcache.tgz.NN; carry them back in); OUT/tune.json (commit it as
#                                         eval/results/tune_gpu/); JUDGE=1 runs tune_judge in the same call when the
#                                         tuning ends with 200 s of CALL_S (570) left (OUT/evaluation_tuned.tgz).
#                                         The whole-trial run that found k_a (eval/results/tune_gpu_trial_es/):
#                                         TUNE_ARGS="--iters 2 --lr 0.2 --es-objective trial --es-iters 8
#                                         --heldout-trials 256 --x64-check off" (275 s); the three tuners at equal
#                                         steps on whole trials: TUNE_ARGS="--iters 80 --es-objective trial --es-lr
#                                         0.2 --rs-objective trial --heldout-trials 256 --x64-check off" (not run
#                                         yet; estimated from the runs above at 500-700 s: expect one resume)
#   bash scripts/gpu_suite.sh tune_compile OUT  the reverse-mode function's compile alone (`train.tune --compile-only`,
#                                         ${ENVS:-256} envs) under several variants at once, one process each (XLA
#                                         compiles on one host core a process): VARIANTS, ';'-separated
#                                         "tag|remat|XLA_FLAGS[|grad path]" (default: plain; while-loop unrolling
#                                         off; the tick-wise reverse mode (--grad-path ticks) with and without
#                                         it; unrolling off with command buffers off, forced compile parallelism,
#                                         priority fusion off, every compile-time flag, remat; a flag this XLA
#                                         lacks ends only its own variant);
#                                         cut at COMPILE_S (540 s); OUT/compile_<tag>.json for each that finished
#   bash scripts/gpu_suite.sh tune_judge OUT  TUNED=DIR: Ours against Ours (tuned) on 1000 paired trials a method
#                                         (TUNED_SET=es|random_search: that tuner's set instead of the gradient's)
#                                         (OUT/evaluation_tuned/; commit as eval/results/evaluation_tuned_gpu/)
#   bash scripts/gpu_suite.sh loco OUT    64 envs x 20 s on every terrain (both foothold modes), and
#                                         the 25 N / 0.5 s lateral handle pull on asphalt (64 envs x 6 s:
#                                         3.5 s after the pull, as in eval/results/)
# Every part runs at float32 matmul precision (`import uasc_jax` sets it; docs/gpu.md, "TF32 and the WBC");
# JAX_DEFAULT_MATMUL_PRECISION=default in front of a part runs it at JAX's default (TF32 on an H100), as
# every GPU run before 2026-12-21 did: e.g. the bench part both ways for the cost of the precision.
# Needs a CUDA jax and mujoco==4.0.1, mujoco-mjx==3.17.0, brax==0.14.2 installed with pip (docs/gpu.md).
set -euo pipefail
part=${1:?usage: gpu_suite.sh calibrate|world|authority|faults|bench|targets|grouping|precision|coldstart|wall|multigpu|variants|tables|eval|tune|tune_compile|tune_judge|push|loco OUT}
out=${2:?usage: gpu_suite.sh calibrate|world|authority|faults|bench|targets|grouping|precision|coldstart|wall|multigpu|variants|tables|eval|tune|tune_compile|tune_judge|push|loco OUT}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
# The results' meta records `git rev-parse HEAD` unless UASC_COMMIT is set: a lent machine's copy of the tree
# may carry another .git than the checkout's, so put UASC_COMMIT=<the sending checkout's commit> in the command.
case "$part" in
  bench)
    python -m eval.benchmark --out "$out/bench" --parts physics --sizes "${SIZES:-16384,1024,4096,65536}" \
      --seconds 1.0 --profile --profile-envs 16384 2>&1 | grep -v Deprec ;;
  precision)
    for prec in highest default; do
      JAX_DEFAULT_MATMUL_PRECISION=$prec timeout "${PART_S:-200}" python -m eval.benchmark --out "$out/$prec" \
        --parts physics --sizes "${SIZES:-16384}" --seconds 1.0 2>&1 | grep -v Deprec | tail -4 || true
    done ;;
  targets)
    d=$(mktemp -d)
    timeout "${PROFILE_S:-240}" python -m eval.benchmark --out "$d/highest" --parts physics --sizes 16384 --seconds 1.0 \
      --profile --profile-envs 16384 2>&1 | grep -v Deprec | tail -6 || true
    cp "$d/highest/benchmark.json" "$out/highest.json" || true
    ( time timeout "${COLD_S:-180}" python -m eval.benchmark --table2-child "${TRIALS:-30}" --cache-dir "$d/cache" \
        --runs 2 --profile-chunk "$d/chunkprof" ) > "$out/table2_cold.json" 2> "$out/table2_cold.err" || true
    tail -c 900 "$out/table2_cold.json"; echo; grep real "$out/table2_cold.err" || tail -5 "$out/table2_cold.err"
    JAX_DEFAULT_MATMUL_PRECISION=default timeout "${PART_S:-160}" python -m eval.benchmark --out "$d/tf32" \
      --parts physics --sizes 16384 --seconds 1.0 2>&1 | grep -v Deprec | tail -4 || true
    cp "$d/tf32/benchmark.json" "$out/tf32.json" || true ;;
  coldstart)
    IFS=';' read -r -a flagsets <<< "${COLD_FLAGS:-none;--xla_gpu_autotune_level=0;--xla_gpu_autotune_level=0 --xla_gpu_enable_triton_gemm=false}"
    for flags in "${flagsets[@]}"; do
      [ "$flags" = none ] && flags=""
      tag=$(echo "$flags" | sed 's/--xla_gpu_//g; s/autotune_level=/autotune/; s/enable_triton_gemm=false/notriton/;
                                s/enable_command_buffer=/cmdbuf-/; s/ /_/g' | tr -c 'A-Za-z0-9._\n-' '-')
      tag=${tag:+_$tag}
      d=$(mktemp -d)
      ( time XLA_FLAGS="$flags" timeout "${PART_S:-200}" python -m eval.benchmark --table2-child "${TRIALS:-30}" \
          --cache-dir "$d" --runs 1 ) > "$out/table2_cold$tag.json" 2> "$out/table2_cold$tag.err" || true
      tail -c 600 "$out/table2_cold$tag.json"; echo; grep real "$out/table2_cold$tag.err" || tail -3 "$out/table2_cold$tag.err"
    done ;;
  grouping)
    for form in grouped per_row; do
      flag=""; [ "$form" = per_row ] && flag="--table2-ungrouped"
      d=$(mktemp -d)
      ( time timeout "${PART_S:-240}" python -m eval.benchmark --table2-child "${TRIALS:-30}" --cache-dir "$d" \
          --runs 2 $flag ) > "$out/table2_$form.json" 2> "$out/table2_$form.err" || true
      tail -c 600 "$out/table2_$form.json"; echo; grep real "$out/table2_$form.err" || tail -3 "$out/table2_$form.err"
    done ;;
  wall)
    python -m eval.benchmark --out "$out/bench" --parts "${PARTS:-table2,intent}" 2>&1 | grep -v Deprec ;;
  multigpu)
    nvidia-smi -L
    python -m eval.benchmark --out "$out/multigpu" --parts "${PARTS:-scaling,table2}" --scaling-envs "${ENVS:-16384}" \
      --seconds 1.0 2>&1 | grep -v Deprec ;;
  variants)
    for v in "--solver-iterations 4" "--solver-iterations 1" "--ls-iterations 4 --set implicit_damping=true" \
             "--set implicit_damping=true" "--ls-iterations 1" "--set cone=elliptic"; do
      n=$(echo "$v" | sed 's/--//g; s/[ =]/_/g')
      python -m eval.benchmark --out "$out/$n" --sizes 16384 --seconds 1.0 --bare-only $v 2>&1 | grep -v Deprec | tail -3
    done ;;
  tables)
    nvidia-smi -L || true
    rc=0
    ( time python -m eval.evaluate --out "$out/evaluation_gpu" --seed "${SEED:-0}" ) > "$out/tables_run.log" 2>&1 || rc=$?
    grep -v Deprec "$out/tables_run.log" | tr '\r' '\n' | grep -v '^rollout: .*[1-9]/' || true
    if [ "$rc" -ne 0 ]; then echo "eval.evaluate failed (exit $rc): no archive" >&2; exit "$rc"; fi
    tar czf "$out/evaluation_gpu.tgz" -C "$out" evaluation_gpu && rm -r "$out/evaluation_gpu" ;;
  calibrate)
    nvidia-smi -L || true
    python -m train.calibrate_world --out "$out/calibrate" --fog-gains "${GAINS:-2.0,2.5,3.0}" 2>&1 | grep -v Deprec \
      | tr '\r' '\n' | grep -v 'chunk/s' || true
    test -f "$out/calibrate/calibrate_world.json" ;;
  world)
    nvidia-smi -L || true
    python -m train.calibrate_world --out "$out/calibrate" --fog-gains "${GAINS:-2.0,2.5,3.0}" 2>&1 | grep -v Deprec \
      | tr '\r' '\n' | grep -v 'chunk/s' || true
    python -m train.tune_baselines --out "$out/tune_baselines" --trials-per-scenario 60 --export 2>&1 | grep -v Deprec \
      | tr '\r' '\n' | grep -v 'chunk/s' || true
    cp uasc_jax/control/baseline_params.json "$out/tune_baselines/baseline_params.json" ;;
  authority)
    nvidia-smi -L || true
    for ops in ${OPERATORS:-heldout ood}; do
      sub=authority; [ "$ops" = heldout ] || sub="authority_$ops"
      python -m eval.authority_sweep --out "$out/$sub" --seed "${SEED:-0}" --operators "$ops" 2>&1 \
        | grep -v Deprec | tr '\r' '\n' | grep -v 'chunk/s' | grep -v '%|' || true
      test -f "$out/$sub/authority_sweep.json"
    done ;;
  faults)
    nvidia-smi -L || true
    python -m eval.faults --out "$out/faults" --seed "${SEED:-0}" --trials-per-kind "${TRIALS:-24}" 2>&1 \
      | grep -v Deprec | tr '\r' '\n' | grep -v 'chunk/s' | grep -v '%|' || true
    test -f "$out/faults/faults.json" ;;
  eval)
    python -m train.tune_baselines --out "$out/tune" --trials-per-scenario 8 --export 2>&1 | grep -v Deprec
    cp uasc_jax/control/baseline_params.json "$out/baseline_params.json"
    python -m eval.evaluate --out "$out/eval" --trials-per-scenario "${TRIALS:-30}" 2>&1 | grep -v Deprec
    tar czf "$out/eval.tgz" -C "$out" eval tune ;;
  tune)
    # resumable across calls: only 8 files, 2 folders deep, come back from a lent machine, so the run's DIR (its
    # stages and orbax loop checkpoints) comes back packed as OUT/tune.tgz.00, .01, ... and the persistent compilation cache
    # (the reverse-mode compile alone outlasts a call) as OUT/jaxcache.tgz.00, .01, ... (15 MiB parts); carry
    # that OUT in the working tree and pass RESUME=<it> (a folder with tune.tgz.* and/or jaxcache.tgz.*; an
    # unpacked tune DIR works too) to continue where the call was cut off by TUNE_S
    cache="$out/.jaxcache"; mkdir -p "$cache"; export UASC_JAX_CACHE="$cache"
    if [ -n "${RESUME:-}" ]; then
      rm -rf "$out/tune"
      if ls "$RESUME"/tune.tgz.* >/dev/null 2>&1; then cat "$RESUME"/tune.tgz.* | tar xzf - -C "$out"
      elif [ -f "$RESUME/tune.tgz" ]; then tar xzf "$RESUME/tune.tgz" -C "$out"
      elif [ -d "$RESUME/stages" ]; then cp -r "$RESUME" "$out/tune"; fi  # (a folder of cache parts alone: a fresh run)
      if ls "$RESUME"/jaxcache.tgz.* >/dev/null 2>&1; then cat "$RESUME"/jaxcache.tgz.* | tar xzf - -C "$cache"; fi
    fi
    rc=0; timeout "${TUNE_S:-540}" python -m train.tune --out "$out/tune" --envs "${ENVS:-256}" \
      --es-pairs "${PAIRS:-256}" --sigma "${SIGMA:-0.5}" --grad-path "${GRAD_PATH:-ticks}" \
      --val-states "${VAL:-128}" --heldout-trials "${HELDOUT:-128}" ${TUNE_ARGS:-} 2>&1 \
      | grep -v Deprec | tee "$out/call.log" || rc=$?
    # every call's log is kept in the run's folder (DIR/calls.log, without the progress bars)
    [ -d "$out/tune" ] && tr '\r' '\n' < "$out/call.log" | grep -v '^[a-zA-Z -]*: *[0-9]*%|' >> "$out/tune/calls.log" || true
    rm -f "$out/call.log"
    # JUDGE=1: a tuning finished within the call is judged in it too (the tune_judge part, cut at CALL_S, 570 s,
    # from the part's start; at least 200 s must be left), packed as OUT/evaluation_tuned.tgz
    if [ "${JUDGE:-0}" = 1 ] && [ -f "$out/tune/tune.json" ]; then
      left=$(( ${CALL_S:-570} - SECONDS ))
      if [ "$left" -ge 200 ]; then
        echo "judging the finished tuning in the same call ($left s left)"
        timeout "$left" python -m eval.evaluate --out "$out/evaluation_tuned" --methods Ours --variants none \
          --params "$out/tune" --params-set "${TUNED_SET:-gradient}" --trials-per-scenario "${TRIALS:-200}" --seed "${SEED:-0}" 2>&1 | grep -v Deprec || true
        [ -d "$out/evaluation_tuned" ] && tar czf "$out/evaluation_tuned.tgz" -C "$out" evaluation_tuned \
          && rm -rf "$out/evaluation_tuned"
      else echo "tuning finished with $left s of the call left: too little to judge it here (tune_judge part)"; fi
    fi
    # grad_states.npz (the float64 child's input, 17 MB packed at 256 envs) is written again by a resumed run that
    # starts the child; parts of 15 MiB, since a file over 16 MiB does not come back
    [ -d "$out/tune" ] && tar czf - -C "$out" --exclude=grad_states.npz tune | split -b 15m -d - "$out/tune.tgz."
    tar czf - -C "$cache" . | split -b 15m -d - "$out/jaxcache.tgz."
    cp "$out/tune/tune.json" "$out/tune.json" 2>/dev/null || true
    rm -rf "$out/tune" "$cache"
    ls -la "$out"
    [ -f "$out/tune.json" ] || echo "train.tune not finished (rc $rc): carry this OUT and rerun with RESUME=<it>" ;;
  tune_compile)
    nvidia-smi -L || true
    NOUNROLL=--xla_gpu_enable_while_loop_unrolling=WHILE_LOOP_UNROLLING_NO_UNROLL
    IFS=';' read -r -a variants <<< "${VARIANTS:-plain|none|;nounroll|none|$NOUNROLL;ticks|none||ticks;ticks_nounroll|none|$NOUNROLL|ticks;nounroll_nocmdbuf|none|$NOUNROLL --xla_gpu_enable_command_buffer=;nounroll_parallel|none|$NOUNROLL --xla_gpu_force_compilation_parallelism=16;nounroll_nopriority|none|$NOUNROLL --xla_gpu_enable_priority_fusion=false;nounroll_fast|none|$NOUNROLL --xla_gpu_autotune_level=0 --xla_llvm_disable_expensive_passes=true --xla_backend_optimization_level=0 --xla_gpu_enable_triton_gemm=false;remat_nounroll|tick|$NOUNROLL}"
    pids=()
    for v in "${variants[@]}"; do
      IFS='|' read -r tag remat flags path <<< "$v"
      d="$out/.compile_$tag"; mkdir -p "$d"
      # a cache of its own (each compile from nothing) and no preallocation (the processes share the card)
      ( XLA_FLAGS="$flags" XLA_PYTHON_CLIENT_PREALLOCATE=false UASC_JAX_CACHE="$d/cache" timeout "${COMPILE_S:-540}" \
          python -m train.tune --out "$d" --compile-only --envs "${ENVS:-256}" --remat "$remat" --grad-path "${path:-scan}" > "$d/log" 2>&1 ) &
      pids+=($!)
    done
    wait "${pids[@]}" || true
    for v in "${variants[@]}"; do
      IFS='|' read -r tag remat flags path <<< "$v"
      d="$out/.compile_$tag"
      if [ -f "$d/compile.json" ]; then cp "$d/compile.json" "$out/compile_$tag.json"
        python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(f'{sys.argv[2]:16s} lower {r[\"lower_s\"]:7.1f} s  XLA {r[\"xla_s\"]:7.1f} s  StableHLO {r[\"stablehlo_chars\"]} chars' + ''.join(f'  {k} {v[\"xla_s\"]:.0f} s' for k, v in r.get('pieces', {}).items()))" "$d/compile.json" "$tag"
      else printf '%-16s unfinished: %s\n' "$tag" "$(grep -v Deprec "$d/log" | tr '\r' '\n' | grep . | tail -1 | cut -c1-150)"; fi
    done
    rm -rf "$out"/.compile_* ;;
  tune_judge)
    # the held-out judgement of a finished tuning (TUNED=DIR with tune.json): Ours and Ours (tuned) on
    # ${TRIALS:-200} paired trials a scenario (1000 a method); OUT/evaluation_tuned (commit as
    # eval/results/evaluation_tuned_gpu/: table2.json's tuned_vs_nominal)
    python -m eval.evaluate --out "$out/evaluation_tuned" --methods Ours --variants none --params "${TUNED:?TUNED=DIR}" \
      --params-set "${TUNED_SET:-gradient}" \
      --trials-per-scenario "${TRIALS:-200}" --seed "${SEED:-0}" 2>&1 | grep -v Deprec ;;
  push)
    python -m eval.push_recovery --out "$out/push" --envs 64 2>&1 | grep -v Deprec ;;
  loco)
    python -m eval.locomotion --envs 64 --seconds 20 --out "$out/loco" 2>&1 | grep -v Deprec
    python -m eval.locomotion --terrain asphalt --pull 25 --envs 64 --seconds 6 --out "$out/pull" 2>&1 | grep -v Deprec ;;
  *) echo "unknown part $part: expected calibrate, world, authority, bench, targets, grouping, precision, coldstart, wall, multigpu, variants, tables, eval, tune, tune_compile, tune_judge, push or loco" >&2; exit 2 ;;
esac
