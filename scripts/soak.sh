#!/usr/bin/env bash
# Soak benchmark (issue 30): `opgp eval` over SMALL and LARGE synthetic scenes (default 1,000
# and 10,000), reporting each run's peak resident memory (`timings.vm_hwm_kib` of the JSON
# report, VmHWM of /proc/self/status). Passes when LARGE's peak is at most 1.2 x SMALL's: the
# input is streamed and every accumulator is bounded, so memory must not grow with the scenes.
#
#   scripts/soak.sh [SMALL LARGE] [-- extra eval args, e.g. --baseline cv or --device gpu]
#
# OPGP_BIN picks the binary (default target/release/opgp; a .gz is unpacked first), SOAK_DIR
# the scratch folder (default a temp dir; LARGE scenes take about 480 KB each on disk).
set -euo pipefail
small=1000 large=10000
if [ $# -ge 2 ] && [ "$1" != "--" ]; then small=$1 large=$2; shift 2; fi
[ "${1:-}" = "--" ] && shift
bin=${OPGP_BIN:-target/release/opgp}
dir=${SOAK_DIR:-$(mktemp -d)}
if [[ $bin == *.gz ]]; then gunzip -c "$bin" >"$dir/opgp"; chmod +x "$dir/opgp"; bin=$dir/opgp; fi
[ $((large % small)) -eq 0 ] || { echo "LARGE must be a multiple of SMALL"; exit 2; }
shards=$((large / small))
# One synthetic set of LARGE scenes in LARGE/SMALL shards of SMALL: the small run reads the
# first shard, the large run all of them (the same kind of scenes, nested).
# Kept between runs in one SOAK_DIR (say, once per stage 1).
last=$(printf '%s/data/synth-%05d-of-%05d.tfrecord' "$dir" $((shards - 1)) "$shards")
[ -f "$last" ] || "$bin" synth --out "$dir/data" --scenarios "$large" --shards "$shards" --seed 30 >"$dir/synth.log" 2>&1
run() { # N FILES...: one eval, prints "N scenes: S s, peak KiB"
  local n=$1; shift
  local t0=$SECONDS
  "$bin" eval --json --data "$@" --out "$dir/out-$n" --fresh "${extra[@]}" >"$dir/eval-$n.json" 2>"$dir/eval-$n.err" \
    || { echo "eval of $n scenes failed: $(tail -1 "$dir/eval-$n.err")"; exit 1; }
  python3 - "$dir/eval-$n.json" "$n" "$((SECONDS - t0))" <<'PY'
import json, sys
d = json.loads(open(sys.argv[1]).read().strip().splitlines()[-1])
print(f"{sys.argv[2]} scenes requested, {d['scenes']} evaluated in {sys.argv[3]} s: peak {d['timings']['vm_hwm_kib']} KiB ({d['stage1']})")
PY
}
extra=("$@")
first=$(ls "$dir"/data/*.tfrecord | head -1)
a=$(run "$small" "$first")
echo "$a"
b=$(run "$large" "$dir"/data/*.tfrecord)
echo "$b"
python3 - "$dir/eval-$small.json" "$dir/eval-$large.json" <<'PY'
import json, sys
peak = [json.loads(open(p).read().strip().splitlines()[-1])["timings"]["vm_hwm_kib"] for p in sys.argv[1:]]
ratio = peak[1] / peak[0]
print(f"peak memory ratio large/small: {ratio:.3f} (limit 1.2)")
sys.exit(0 if ratio <= 1.2 else 1)
PY
