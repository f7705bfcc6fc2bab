#!/usr/bin/env bash
# One prepared run for a GPU machine (issue 12): the decision benchmark at the paper and cpu
# presets, plain fp32 and with each speed option (TF32, bf16, torch.compile / CUDA graphs) side by
# side; whether batching several robots pays (benchmarks/batch.py); then the fleet benchmark on
# the same device; every table under --out.
#
#   bash benchmarks/gpu.sh                       # on the GPU machine: everything, < 9.5 min
#   bash benchmarks/gpu.sh --device cpu --presets tiny --repeats 1 --options plain \
#        --variants 'new' --batch-robots '1 2' --steps 8 --fleet-preset tiny --fleet-robots 1 \
#        --fleet-seconds 1 --out /tmp/gpu       # the same script on CPU, in seconds (a test)
#
# --steps K: the decision and batch steps imagine only K steps a candidate (default T_F = 64):
# smaller passes for a test of the script, not numbers to compare with a full run's.
#
# Each step runs under its own time limit and a failed step does not stop the others; what each
# step did is in --out/README.md (its command, exit status, table). Options pay only where the
# table says so: compare each decision-<option>.md with decision-plain.md (same device, same run).
set -uo pipefail

DEVICE=cuda
OUT=results/gpu
PRESETS="paper cpu"
REPEATS=3
OPTIONS="plain tf32 bf16 compile"
VARIANTS=""
STEPS=""  # imagined steps a candidate in decision.py and batch.py (empty: their T_F = 64)
BATCH_ROBOTS="1 2 4 8 16"
FLEET_PRESET=paper
FLEET_ROBOTS="1 2 4 8 16 32"
FLEET_SECONDS=15
FLEET_WARMUP=60
STEP_LIMIT=150  # seconds, per decision / batch step
FLEET_LIMIT=300  # seconds, the fleet step
BUDGET=570  # seconds for the whole run (the device runs one command for at most 600 s)
PY=${PYTHON:-python}

usage() { sed -n '2,18p' "$0"; exit "${1:-0}"; }
while [ $# -gt 0 ]; do
  case "$1" in
    --device) DEVICE=$2; shift 2 ;;
    --out) OUT=$2; shift 2 ;;
    --presets) PRESETS=$2; shift 2 ;;
    --repeats) REPEATS=$2; shift 2 ;;
    --options) OPTIONS=$2; shift 2 ;;
    --variants) VARIANTS=$2; shift 2 ;;
    --steps) STEPS=$2; shift 2 ;;
    --batch-robots) BATCH_ROBOTS=$2; shift 2 ;;
    --fleet-preset) FLEET_PRESET=$2; shift 2 ;;
    --fleet-robots) FLEET_ROBOTS=$2; shift 2 ;;
    --fleet-seconds) FLEET_SECONDS=$2; shift 2 ;;
    --fleet-warmup) FLEET_WARMUP=$2; shift 2 ;;
    --step-limit) STEP_LIMIT=$2; shift 2 ;;
    --fleet-limit) FLEET_LIMIT=$2; shift 2 ;;
    --budget) BUDGET=$2; shift 2 ;;
    -h|--help) usage 0 ;;
    *) echo "gpu.sh: unknown flag $1" >&2; usage 2 ;;
  esac
done

ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT" || exit 1
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}" MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$OUT"
LOGS="out/gpu"
mkdir -p "$LOGS"
REPORT="$OUT/README.md"
FAILED=0

{
  echo "# GPU run ($(date -u +%Y-%m-%dT%H:%MZ))"
  echo
  echo "\`bash benchmarks/gpu.sh --device $DEVICE --presets \"$PRESETS\" --repeats $REPEATS" \
       "--options \"$OPTIONS\"${STEPS:+ --steps $STEPS} --fleet-preset $FLEET_PRESET" \
       "--fleet-robots \"$FLEET_ROBOTS\" --fleet-seconds $FLEET_SECONDS\`"
  echo
  echo '```'
  "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda,
'available', torch.cuda.is_available(),
torch.cuda.get_device_name() if torch.cuda.is_available() else '')" 2>&1
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version \
    --format=csv,noheader 2>&1
  echo "cpus $(nproc)"
  echo '```'
} > "$REPORT"

# step NAME TABLE LIMIT -- COMMAND...: run it for at most LIMIT s, and never past the budget less
# what the fleet step keeps for itself; log it, append its table to the report
step() {
  local name=$1 table=$2 limit=$3; shift 4
  local left=$((BUDGET - SECONDS))
  [ "$name" = "fleet-$FLEET_PRESET" ] || left=$((left - FLEET_LIMIT))
  [ "$limit" -le "$left" ] || limit=$left
  if [ "$limit" -lt 10 ]; then
    echo "== $name: skipped, the budget is spent"
    printf '\n## %s: skipped (budget of %s s spent)\n' "$name" "$BUDGET" >> "$REPORT"
    FAILED=$((FAILED + 1))
    return
  fi
  echo "== $name (at most $limit s): $*"
  local t0=$SECONDS
  timeout -s TERM -k 10 "$limit" "$@" > "$LOGS/$name.log" 2>&1
  local rc=$?
  tail -n 20 "$LOGS/$name.log"
  {
    echo
    echo "## $name (exit $rc, $((SECONDS - t0)) s)"
    echo
    echo "\`$*\`"
    echo
    if [ -f "$table" ]; then cat "$table"; else echo "(no table: see $LOGS/$name.log)"; \
      echo '```'; tail -n 15 "$LOGS/$name.log"; echo '```'; fi
  } >> "$REPORT"
  [ $rc -eq 0 ] || FAILED=$((FAILED + 1))
}

steps_args=()
[ -z "$STEPS" ] || steps_args=(--steps "$STEPS")
variant_args=()
if [ -n "$VARIANTS" ]; then
  IFS=';' read -r -a vs <<< "$VARIANTS"  # names as decision.py has them, ';' between
  variant_args=(--variants "${vs[@]}")
fi
read -r -a presets <<< "$PRESETS"
for opt in $OPTIONS; do
  flags=()
  [ "$opt" = plain ] || flags=("--$opt")
  rm -f "$OUT/decision-$opt.md"
  step "decision-$opt" "$OUT/decision-$opt.md" "$STEP_LIMIT" -- \
    "$PY" benchmarks/decision.py --device "$DEVICE" --presets "${presets[@]}" \
      --repeats "$REPEATS" "${variant_args[@]}" "${steps_args[@]}" "${flags[@]}" \
      --out "$OUT/decision-$opt.md"
done

# does batching several robots pay on this device (what the services' batch caps rest on)
# the fleet's preset of random weights, written by its batch step (the fleet step then skips
# building its own; cpu: the committed models/)
FLEET_MODELS="$LOGS/models-$FLEET_PRESET"
rm -rf "$FLEET_MODELS"
read -r -a batch_robots <<< "$BATCH_ROBOTS"
for preset in "${presets[@]}"; do
  save_args=()
  [ "$preset" != "$FLEET_PRESET" ] || [ "$preset" = cpu ] || save_args=(--save-models "$FLEET_MODELS")
  rm -f "$OUT/batch-$preset.md"
  step "batch-$preset" "$OUT/batch-$preset.md" "$STEP_LIMIT" -- \
    "$PY" benchmarks/batch.py --device "$DEVICE" --preset "$preset" \
      --robots "${batch_robots[@]}" "${steps_args[@]}" "${save_args[@]}" \
      --out "$OUT/batch-$preset.md"
done

read -r -a robots <<< "$FLEET_ROBOTS"
models_args=()
[ ! -d "$FLEET_MODELS/diffusion" ] || models_args=(--models "$FLEET_MODELS")
rm -f "$OUT/fleet-$FLEET_PRESET/table.md"
step "fleet-$FLEET_PRESET" "$OUT/fleet-$FLEET_PRESET/table.md" "$FLEET_LIMIT" -- \
  "$PY" benchmarks/fleet.py --device "$DEVICE" --preset "$FLEET_PRESET" --robots "${robots[@]}" \
    --seconds "$FLEET_SECONDS" --warmup "$FLEET_WARMUP" "${models_args[@]}" \
    --out "$OUT/fleet-$FLEET_PRESET" --logs "$LOGS/fleet-$FLEET_PRESET"

echo "gpu.sh: $FAILED step(s) failed; report in $REPORT"
exit "$FAILED"
