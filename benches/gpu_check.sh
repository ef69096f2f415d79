#!/usr/bin/env bash
# The GPU check: one script for a machine with a hardware GPU adapter, no network needed, under
# 10 minutes on one GPU and 16 cores (a global deadline enforces it). Steps, each time-boxed:
#   1. build      cargo build --release --offline --locked (sgwam, weights_tool), the release
#                 `kernels` test binary and the `kernels` bench binary
#   2. adapter    `sgwam devices`: the first hardware adapter (DiscreteGpu / IntegratedGpu /
#                 VirtualGpu); none is a failure (exit 2) unless --allow-software
#      conform    the conformance suite (kernels_tests/ops*.rs) on that adapter (SGWAM_DEVICE): the
#                 harness runs every case under every kernel variant the adapter supports
#                 (Variants::all_supported: Cpu / Gpu / Naive tilings, subgroups, f16, textures);
#                 the CPU-adapter cases (ops_cpu_sg, the delta-rule loop-budget case) need lavapipe
#                 beside the GPU and are SKIPPED, said so in the table, where there is none; the
#                 chunked fusion cases need a binding limit under 137 MiB and are always SKIPPED
#      tiers      (--tiers) the whole-model golden tests (kernels_tests/golden_*) once per forced
#                 tier SGWAM_KERNELS=gpu, cpu, naive
#   3. init       weights_tool init --preset sgwam-2b (random init, 20.2 GB of bf16 on disk: needs
#                 22 GB free; reused if the folder already holds a bundle)
#      bench      sgwam bench --bundle it --backend wgpu --mode fast --iters N --json
#      fusions    the kernel bench's GPU-tiling fusion rows (SGWAM_BENCH_FUSIONS=1): each fused
#                 linear (modulate or norm inside, concat, GLU pair) against the same ops apart,
#                 device time and dispatches on this GPU
#   4. torch      if python has torch, transformers and diffusers: benches/torch_compare.py on
#                 tiny and small (wgpu backend) and the full-size planner forward on the same
#                 sgwam-2b bundle; SKIPPED (said so) without them
#   5. one table of every step: ok / FAIL / SKIPPED / NOT RUN, seconds, what it measured
# Exit status: 0 only if no step failed and none was left unrun (a SKIPPED step is not a failure
# but is printed as such); 2 when there is no hardware adapter.
#
#   bash benches/gpu_check.sh                          # on the GPU machine
#   bash benches/gpu_check.sh --allow-software --preset tiny --no-build \
#        --bin-dir /work/main/target/release --kernels-bin PATH --conform-filter ops_conv1d::
#                                                      # the script's logic on lavapipe
# Options:
#   --allow-software     accept a CPU adapter (lavapipe) as the adapter under test (logic tests only)
#   --preset P           the bench preset (default sgwam-2b; tiny/small use sgwam's cached bundles)
#   --bundle DIR         where the sgwam-2b bundle is (default $SGWAM_GPU_CHECK_DIR/sgwam-2b)
#   --no-build           use the binaries in --bin-dir (default target/release) as they are
#   --bin-dir DIR        where sgwam and weights_tool are
#   --kernels-bin PATH   the kernels test binary to run (default: the one step 1 builds)
#   --kernels-bench PATH the kernels bench binary to run (default: the one step 1 builds)
#   --conform-filter F   libtest filters for the conformance step (default: every ops*:: module)
#   --tiers              also run the golden tests once per forced kernel tier
#   --iters N            timed bench calls (default 3)
#   --budget S           the whole script's deadline in seconds (default 570)
#   --python PATH        the python for step 4 (default /work/venv/bin/python, else python3)
#   --no-torch           skip step 4
#   --torch-presets P    presets for step 4 (default tiny,small)
set -uo pipefail

cd "$(dirname "$0")/.."
REPO=$(pwd)
ALLOW_SOFTWARE=0 PRESET=sgwam-2b BUNDLE="" BUILD=1 BIN_DIR="$REPO/target/release" KBIN="" KBENCH="" TIERS=0 ITERS=3
BUDGET=570 TORCH=1 PY="" TPRESETS=tiny,small
CONFORM_FILTER="ops:: ops_attention_bias:: ops_concat_epilogue:: ops_conv1d:: ops_conv3d:: ops_cpu_sg:: ops_deltanet:: ops_glu_pair:: ops_joint_attention:: ops_precision:: ops_prologue::"
while [ $# -gt 0 ]; do
  case "$1" in
    --allow-software) ALLOW_SOFTWARE=1 ;;
    --preset) PRESET=$2; shift ;;
    --bundle) BUNDLE=$2; shift ;;
    --no-build) BUILD=0 ;;
    --bin-dir) BIN_DIR=$(cd "$2" && pwd); shift ;;
    --kernels-bin) KBIN=$2; shift ;;
    --kernels-bench) KBENCH=$2; shift ;;
    --conform-filter) CONFORM_FILTER=$2; shift ;;
    --tiers) TIERS=1 ;;
    --iters) ITERS=$2; shift ;;
    --budget) BUDGET=$2; shift ;;
    --python) PY=$2; shift ;;
    --no-torch) TORCH=0 ;;
    --torch-presets) TPRESETS=$2; shift ;;
    -h|--help) sed -n '2,/^set -uo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    *) echo "gpu_check: unknown option $1 (see --help)" >&2; exit 64 ;;
  esac
  shift
done
WORK=${SGWAM_GPU_CHECK_DIR:-$REPO/target/gpu_check}
mkdir -p "$WORK"
LOG="$WORK/logs"; mkdir -p "$LOG"
[ -n "$BUNDLE" ] || BUNDLE="$WORK/sgwam-2b"
START=$(date +%s)
SGWAM="$BIN_DIR/sgwam" WTOOL="$BIN_DIR/weights_tool"
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp}

ROWS=()  # "step|status|seconds|note"
FAILED=0 UNRUN=0
row() {  # a NOT RUN row says only why
  local note=$4; [ "$2" = "NOT RUN" ] && [ "${RC:-}" = 125 ] && note="no time left in the ${BUDGET}s budget"
  ROWS+=("$1|$2|$3|$note"); case "$2" in FAIL) FAILED=1 ;; "NOT RUN") UNRUN=1 ;; esac
}
left() { echo $(( BUDGET - ($(date +%s) - START) )); }
# run STEP CAP CMD...: runs CMD under min(CAP, budget left) seconds, output to $LOG/STEP.log;
# sets RC and SECS; RC 124 = timed out. A step with under 10 s left is not started (RC 125).
run() {
  local step=$1 cap=$2; shift 2
  local t=$(left); [ "$t" -gt "$cap" ] && t=$cap
  if [ "$t" -lt 10 ]; then RC=125 SECS=0; return; fi
  echo "== $step (at most ${t}s): $*" >&2
  local t0=$(date +%s)
  timeout --kill-after=10 "$t" "$@" > "$LOG/$step.log" 2>&1
  RC=$?
  SECS=$(( $(date +%s) - t0 ))
  tail -n 3 "$LOG/$step.log" | sed 's/^/   | /' >&2
}
status_of() {  # the table status of RC; 124 = over its time box
  case "$1" in 0) echo ok ;; 124|137) echo FAIL ;; 125) echo "NOT RUN" ;; *) echo FAIL ;; esac
}
why() { case "$1" in 124|137) echo "timed out; " ;; 125) echo "no time left in the ${BUDGET}s budget; " ;; *) echo "" ;; esac; }

summary() {
  echo
  echo "== gpu_check summary ($(( $(date +%s) - START ))s of ${BUDGET}s; logs in $LOG) =="
  printf '%-10s %-8s %6s  %s\n' step status secs result
  for r in "${ROWS[@]}"; do
    IFS='|' read -r s st sec note <<< "$r"
    printf '%-10s %-8s %6s  %s\n' "$s" "$st" "$sec" "$note"
  done
  [ -f "$WORK/bench.txt" ] && { echo; cat "$WORK/bench.txt"; }
  [ -s "$WORK/fusions.txt" ] && { echo; cat "$WORK/fusions.txt"; }
  [ -f "$WORK/torch.txt" ] && { echo; cat "$WORK/torch.txt"; }
}

echo "gpu_check: $(nproc) cores, $(awk '/MemTotal/ {printf "%.0f GiB", $2/1048576}' /proc/meminfo) RAM, $(df -h --output=avail "$WORK" | tail -1 | tr -d ' ') free in $WORK, budget ${BUDGET}s" >&2

# ---- 1. build ------------------------------------------------------------------------------
if [ "$BUILD" = 1 ]; then
  if ! command -v cargo > /dev/null; then
    row build FAIL 0 "no cargo on PATH"; summary; exit 1
  fi
  run build 300 cargo build --release --offline --locked --bin sgwam --bin weights_tool
  if [ "$RC" = 0 ] && [ -z "$KBIN" ]; then
    b=$SECS
    run build_tests 240 cargo test --release --offline --locked --test kernels --no-run
    SECS=$(( SECS + b ))
    KBIN=$(sed -n 's/.*Executable .*(\(.*kernels-[0-9a-f]*\)).*/\1/p' "$LOG/build_tests.log" | tail -1)
    [ "$RC" = 0 ] && [ -z "$KBIN" ] && RC=1
  fi
  if [ "$RC" = 0 ]; then
    b=$SECS
    run build_bench 240 cargo bench --offline --locked --bench kernels --no-run
    SECS=$(( SECS + b ))
    KBENCH=$(sed -n 's/.*Executable benches\/kernels.rs (\(.*kernels-[0-9a-f]*\)).*/\1/p' "$LOG/build_bench.log" | tail -1)
    [ "$RC" = 0 ] && [ -z "$KBENCH" ] && RC=1
  fi
  row build "$(status_of $RC)" "$SECS" "$(why $RC)release sgwam, weights_tool, kernels tests${KBIN:+ ($(basename "$KBIN"))}, kernels bench"
  if [ "$RC" != 0 ]; then echo "build failed: see $LOG/build*.log" >&2; summary; exit 1; fi
else
  row build SKIPPED 0 "--no-build: $BIN_DIR as it is"
fi
for b in "$SGWAM" "$WTOOL"; do
  [ -x "$b" ] || { row build FAIL 0 "no executable $b"; summary; exit 1; }
done

# ---- 2. adapter and conformance --------------------------------------------------------------
"$SGWAM" devices > "$LOG/devices.log" 2>&1
# "[i] NAME (Backend, DeviceType)" lines
HW=$(grep -E '^\[[0-9]+\] .*\(([A-Za-z0-9]+), (DiscreteGpu|IntegratedGpu|VirtualGpu)\)$' "$LOG/devices.log" | head -1)
CPU_AD=$(grep -E '^\[[0-9]+\] .*\(([A-Za-z0-9]+), Cpu\)$' "$LOG/devices.log" | head -1)
if [ -n "$HW" ]; then
  ADAPTER=$HW
elif [ "$ALLOW_SOFTWARE" = 1 ] && [ -n "$CPU_AD" ]; then
  ADAPTER=$CPU_AD
else
  echo "gpu_check: FAIL: no hardware GPU adapter. sgwam devices says:" >&2
  sed 's/^/   /' "$LOG/devices.log" >&2
  row adapter FAIL 0 "no hardware adapter (DiscreteGpu/IntegratedGpu/VirtualGpu) in sgwam devices"
  summary; exit 2
fi
IDX=$(echo "$ADAPTER" | sed -E 's/^\[([0-9]+)\].*/\1/')
export SGWAM_DEVICE=$IDX
VARIANTS=$(awk -v i="[$IDX]" 'index($0, i) == 1 {f = 1; next} /^\[/ {f = 0} f && /kernel variants/ {sub(/.*kernel variants: /, ""); print}' "$LOG/devices.log")
FEATS=$(awk -v i="[$IDX]" 'index($0, i) == 1 {f = 1; next} /^\[/ {f = 0} f && /features:/ {sub(/.*features: /, ""); print}' "$LOG/devices.log")
note="$ADAPTER; default variants $VARIANTS"
[ -z "$HW" ] && note="SOFTWARE adapter accepted by --allow-software: $note"
row adapter ok 0 "$note"

if [ -z "$KBIN" ] || [ ! -x "$KBIN" ]; then
  row conform FAIL 0 "no kernels test binary (build it, or --kernels-bin PATH)"
else
  # The chunked fusion cases need a storage binding under their 137 MiB weights (lavapipe's 128
  # MiB); a GPU's is larger, so there they would stop at their own precondition.
  SKIP=(--skip chunked)
  if [ -z "$CPU_AD" ]; then
    SKIP+=(--skip ops_cpu_sg:: --skip gated_delta_rule_past_the_loop_budget_splits_into_segments)
  fi
  # shellcheck disable=SC2086
  run conform 300 "$KBIN" $CONFORM_FILTER "${SKIP[@]}" --nocapture --test-threads 4
  RES=$(grep -E '^test result:' "$LOG/conform.log" | tail -1 | sed 's/^test result: //; s/; finished.*//')
  NV=$(grep -oE '\[tiling=[A-Za-z]+ subgroups=o[nf]+ f16=o[nf]+ textures=o[nf]+\]' "$LOG/conform.log" | sort -u | wc -l)
  NPASS=$(echo "$RES" | sed -nE 's/.* ([0-9]+) passed.*/\1/p')
  note="${RES:-no libtest result line}; $NV distinct variants ran (features: $FEATS)"
  [ "$RC" = 0 ] && [ "${NPASS:-0}" = 0 ] && { RC=1; note="ran no test: $note"; }
  note="$note; SKIPPED the chunked fusion cases (they need a binding limit under 137 MiB)"
  [ -z "$CPU_AD" ] && note="$note and the CPU-adapter cases (no lavapipe beside the GPU)"
  row conform "$(status_of $RC)" "$SECS" "$(why $RC)$note"
  if [ "$TIERS" = 1 ]; then
    for tier in gpu cpu naive; do
      run "tier_$tier" 120 env SGWAM_KERNELS=$tier "$KBIN" golden_ --test-threads 4
      RES=$(grep -E '^test result:' "$LOG/tier_$tier.log" | tail -1 | sed 's/^test result: //; s/; finished.*//')
      row "tier $tier" "$(status_of $RC)" "$SECS" "$(why $RC)SGWAM_KERNELS=$tier golden_*: ${RES:-no libtest result line}"
    done
  fi
fi

# ---- 3. the sgwam-2b bench (or --preset) ------------------------------------------------------
BENCH_JSON="$WORK/bench_$PRESET.json"
if [ "$PRESET" = sgwam-2b ]; then
  if [ -f "$BUNDLE/sgwam.json" ]; then
    row init ok 0 "reused $BUNDLE"
  else
    avail=$(df -k --output=avail "$(dirname "$BUNDLE")" | tail -1)
    if [ "$avail" -lt $((22 * 1024 * 1024)) ]; then
      row init FAIL 0 "only $((avail / 1048576)) GiB free under $(dirname "$BUNDLE"): the bundle is 20.2 GB"
    else
      run init 300 "$WTOOL" init --preset sgwam-2b --seed 0 --out "$BUNDLE"
      row init "$(status_of $RC)" "$SECS" "$(why $RC)weights_tool init --preset sgwam-2b -> $BUNDLE ($(du -sh "$BUNDLE" 2>/dev/null | cut -f1))"
    fi
  fi
  BARGS=(--bundle "$BUNDLE")
else
  BARGS=(--preset "$PRESET")
fi
if [ "$PRESET" != sgwam-2b ] || [ -f "$BUNDLE/sgwam.json" ]; then
  run bench 240 sh -c '"$0" bench "$@" > "'"$BENCH_JSON"'"' "$SGWAM" "${BARGS[@]}" --backend wgpu --mode fast --iters "$ITERS" --json
  if [ "$RC" = 0 ] && command -v python3 > /dev/null; then
    python3 - "$BENCH_JSON" > "$WORK/bench.txt" <<'EOF' || RC=1
import json, sys
r = json.load(open(sys.argv[1]))
print(f"sgwam bench {r['bundle']} on {r['device']}: {r['mode']} mode, {r['steps']} steps, cfg {r['cfg']}, {r['iters']} calls")
print(f"load {r['load_ms'] / 1e3:.1f} s, warm-up call {r['warm_up_ms'] / 1e3:.1f} s, weights {r['memory']['weight_bytes'] / 2**30:.2f} GiB")
print(f"{'stage':<9} {'median ms':>10} {'p90 ms':>10} {'gpu ms':>10}")
for k in ["planner", "text", "vae", "video", "actions", "joint", "total"]:
    if k in r["stages"]:
        s = r["stages"][k]
        g = "-" if s["gpu_median_ms"] is None else f"{s['gpu_median_ms']:.2f}"
        print(f"{k:<9} {s['median_ms']:>10.2f} {s['p90_ms']:>10.2f} {g:>10}")
EOF
  fi
  tot=""
  [ "$RC" = 0 ] && tot=$(grep -E '^total ' "$WORK/bench.txt" 2>/dev/null | awk '{print "total " $2 " ms median"}')
  row bench "$(status_of $RC)" "$SECS" "$(why $RC)sgwam bench ${BARGS[*]} --mode fast --iters $ITERS${tot:+: $tot}"
else
  row bench "NOT RUN" 0 "no bundle"
fi

# ---- 3b. the fused linears against the same ops apart ------------------------------------------
if [ -z "$KBENCH" ] || [ ! -x "$KBENCH" ]; then
  row fusions "NOT RUN" 0 "no kernels bench binary (build it, or --kernels-bench PATH)"
else
  run fusions 120 env SGWAM_BENCH_FUSIONS=1 SGWAM_DEVICE="$IDX" "$KBENCH" --bench --test
  sed -n '/^GPU-tiling linear fusions/,/^$/p' "$LOG/fusions.log" > "$WORK/fusions.txt"
  n=$(grep -cE ' [0-9]+ +[0-9]+$' "$WORK/fusions.txt")
  [ "$RC" = 0 ] && [ "$n" = 0 ] && RC=1
  row fusions "$(status_of $RC)" "$SECS" "$(why $RC)$n fused linears timed against the same ops apart ($WORK/fusions.txt)"
fi

# ---- 4. PyTorch comparison --------------------------------------------------------------------
if [ "$TORCH" = 0 ]; then
  row torch SKIPPED 0 "--no-torch"
else
  [ -n "$PY" ] || { [ -x /work/venv/bin/python ] && PY=/work/venv/bin/python || PY=python3; }
  if ! "$PY" -c 'import torch, transformers, diffusers' > "$LOG/torch_import.log" 2>&1; then
    row torch SKIPPED 0 "$PY cannot import torch, transformers, diffusers (weights_tool/python/requirements.txt)"
  else
    TARGS=(--presets "$TPRESETS" --backends wgpu --iters "$ITERS" --sgwam "$SGWAM" --json "$WORK/torch.json")
    memk=$(awk '/MemAvailable/ {print $2}' /proc/meminfo)
    if [ -f "$BUNDLE/sgwam.json" ] && [ "$memk" -gt $((16 * 1024 * 1024)) ]; then
      TARGS+=(--full-planner --planner-bundle "$BUNDLE")
    fi
    run torch 300 "$PY" benches/torch_compare.py "${TARGS[@]}"
    grep -vE '^\$ |^\[' "$LOG/torch.log" | sed -n '/^== /,$p' > "$WORK/torch.txt"
    row torch "$(status_of $RC)" "$SECS" "$(why $RC)benches/torch_compare.py ${TARGS[*]}"
  fi
fi

# ---- 5. the table -----------------------------------------------------------------------------
summary
if [ "$FAILED" = 1 ]; then echo "gpu_check: FAILED (see the table and $LOG)"; exit 1; fi
if [ "$UNRUN" = 1 ]; then echo "gpu_check: INCOMPLETE: a step was not run within the budget"; exit 1; fi
echo "gpu_check: ok"
