#!/usr/bin/env bash
# The GPU measurements of the README, on a machine with a GPU, as one JSON object on stdout
# (progress on stderr), in under 8 minutes on one H100 (each step has its own time limit):
#   - adapter: what `opgp info --device gpu` chose, and whether fusion + autotune are built in;
#   - refine: `opgp bench refine` at B = 1,024 / 16,384 / 65,536 on the GPU and the CPU;
#   - forward: `opgp bench forward` of the paper config at B = 1 / 8 / 32 on the GPU and the CPU;
#   - eval: `opgp eval --device gpu` on 1,000 synthetic scenes (benchmark split, seed 2002):
#     scenes/s overall, stage 1 samples/s and stage 2 scenes/s separately, and the transfers.
# A step that fails or runs out of time is recorded as {"error": "..."} and the rest still run.
#
# Usage: scripts/gpu-bench.sh [--dry-run]
#   --dry-run  tiny sizes (refine B = 64 / 130, the tiny config at B = 1 / 2, 10 scenes), to
#              check the script end to end on the software adapter (lavapipe).
# Environment:
#   OPGP_BIN       a prebuilt opgp binary, or one gzipped (`.gz`), for machines that cannot
#                  build (no crates.io); otherwise `cargo build --release` here, with
#                  `--features gpu-fast` unless --dry-run or OPGP_NO_FAST=1;
#   OPGP_NO_FAST=1 build without burn's fusion + autotune;
#   EVAL_BATCH     samples per batch of the eval step (default 64; 8 with --dry-run).
set -euo pipefail
cd "$(dirname "$0")/.."

DRY=0
case "${1:-}" in
  "") ;;
  --dry-run) DRY=1 ;;
  *) echo "usage: $0 [--dry-run]" >&2; exit 2 ;;
esac

if [ "$DRY" = 1 ]; then
  REFINE_B="64 130"; FORWARD_B="1 2"; FORWARD_CFG=assets/configs/tiny.toml; SCENES=10
  EVAL_BATCH="${EVAL_BATCH:-8}"; REPEATS=1; LIMIT_S=300
else
  REFINE_B="1024 16384 65536"; FORWARD_B="1 8 32"; FORWARD_CFG=assets/configs/paper.toml
  SCENES=1000; EVAL_BATCH="${EVAL_BATCH:-64}"; REPEATS=3; LIMIT_S=120
fi
START=$(date +%s.%N)
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$WORK}"

if [ -n "${OPGP_BIN:-}" ]; then
  OPGP="$OPGP_BIN"
  # A gzipped binary (a stripped release binary is ~17 MB gzipped): unpacked into $WORK.
  if [ "${OPGP_BIN%.gz}" != "$OPGP_BIN" ]; then
    OPGP="$WORK/opgp"
    gunzip -c "$OPGP_BIN" >"$OPGP"
    chmod +x "$OPGP"
  fi
else
  FEATURES=()
  if [ "$DRY" = 0 ] && [ "${OPGP_NO_FAST:-0}" != 1 ]; then FEATURES=(--features gpu-fast); fi
  echo "building opgp ${FEATURES[*]:-(default features)}" >&2
  cargo build --release --quiet "${FEATURES[@]}" >&2
  OPGP="$PWD/target/release/opgp"
fi
[ -x "$OPGP" ] || { echo "no opgp binary at $OPGP" >&2; exit 1; }

# JSON string of $1.
jstr() {
  local s=${1//\\/\\\\}
  s=${s//\"/\\\"}
  s=${s//$'\n'/\\n}
  s=${s//$'\t'/ }
  printf '"%s"' "$s"
}

# step NAME SECONDS CMD...: CMD's last stdout line (a JSON object) or {"error": ...}.
step() {
  local name=$1 limit=$2; shift 2
  echo "$name: $*" >&2
  local out="$WORK/step.out" err="$WORK/step.err" rc=0
  timeout "$limit" "$@" >"$out" 2>"$err" || rc=$?
  local last; last=$(tail -1 "$out" 2>/dev/null || true)
  if [ "$rc" = 0 ] && [ "${last:0:1}" = "{" ]; then
    printf '%s' "$last"
  elif [ "$rc" = 124 ]; then
    printf '{"error":%s}' "$(jstr "timed out after ${limit} s")"
  else
    printf '{"error":%s}' "$(jstr "exit $rc: $(tail -3 "$err")")"
  fi
}

# adapter
INFO=$("$OPGP" info --device gpu 2>&1 || true)
ADAPTER=$(printf '%s\n' "$INFO" | sed -n 's/^chosen adapter: //p' | head -1)
FUSION=$(printf '%s\n' "$INFO" | sed -n 's/^burn fusion + autotune: \([a-z]*\).*/\1/p' | head -1)
SOFTWARE=$(printf '%s\n' "$INFO" | sed -n 's/^  software adapter: //p' | head -1)

# refine
REFINE=""
for dev in gpu cpu; do
  for b in $REFINE_B; do
    r=$(step "refine $dev B=$b" "$LIMIT_S" "$OPGP" bench refine --device "$dev" --batch "$b" --repeats "$REPEATS" --json)
    REFINE+="${REFINE:+,}{\"device\":\"$dev\",\"batch\":$b,\"result\":$r}"
  done
done

# forward
FORWARD=""
for dev in gpu cpu; do
  for b in $FORWARD_B; do
    r=$(step "forward $dev B=$b" "$LIMIT_S" "$OPGP" bench forward --config "$FORWARD_CFG" --device "$dev" --batch "$b" --repeats "$REPEATS" --json)
    FORWARD+="${FORWARD:+,}{\"device\":\"$dev\",\"batch\":$b,\"result\":$r}"
  done
done

# eval on the GPU: synthetic scenes, then stage 1 and stage 2 rates from the partial's timings
EVAL='{"error":"not run"}'
if timeout "$LIMIT_S" "$OPGP" synth --out "$WORK/scenes" --scenarios "$SCENES" --seed 2002 >"$WORK/synth.log" 2>&1; then
  t0=$(date +%s.%N)
  r=$(step "eval gpu $SCENES scenes" $((LIMIT_S * 2)) "$OPGP" eval --json --device gpu --batch "$EVAL_BATCH" --out "$WORK/eval" --data "$WORK"/scenes/*.tfrecord)
  t1=$(date +%s.%N)
  if [ "${r:0:9}" = '{"error":' ]; then
    EVAL=$r
  else
    printf '%s\n' "$r" >"$WORK/eval.json"
    EVAL=$(python3 - "$WORK/eval" "$t0" "$t1" "$SCENES" "$EVAL_BATCH" "$WORK/eval.json" <<'PY' 2>/dev/null || printf '{"error":"summarising the eval run failed"}'
import glob, json, sys
report = json.load(open(sys.argv[6]))
part = json.load(open(sorted(glob.glob(sys.argv[1] + "/part-*.json"))[0]))
t = part["timings"]
wall = float(sys.argv[3]) - float(sys.argv[2])
n = report["scenes"]
print(json.dumps({
    "synthetic_scenes": int(sys.argv[4]), "scenes": n, "batch": int(sys.argv[5]),
    "wall_s": wall, "scenes_per_s": n / wall,
    "stage1_s": t["stage1_s"], "stage1_samples_per_s": t["stage1_samples"] / max(t["stage1_s"], 1e-12),
    "stage2_s": t["stage2_s"], "stage2_scenes_per_s": t["stage2_problems"] / max(t["stage2_s"], 1e-12),
    "features_s": t["features_s"], "metrics_s": t["metrics_s"],
    "gpu": report.get("gpu"),
}))
PY
)
  fi
else
  EVAL=$(printf '{"error":%s}' "$(jstr "synth failed: $(tail -2 "$WORK/synth.log")")")
fi

END=$(date +%s.%N)
printf '{"script":"gpu-bench","dry_run":%s,"adapter":%s,"software_adapter":%s,"fusion_autotune":%s,"refine":[%s],"forward":{"config":%s,"runs":[%s]},"eval":%s,"elapsed_s":%s}\n' \
  "$([ "$DRY" = 1 ] && echo true || echo false)" "$(jstr "${ADAPTER:-none}")" \
  "$([ "$SOFTWARE" = true ] && echo true || echo false)" "$([ "$FUSION" = on ] && echo true || echo false)" \
  "$REFINE" "$(jstr "$FORWARD_CFG")" "$FORWARD" "$EVAL" "$(awk "BEGIN{print $END - $START}")"
