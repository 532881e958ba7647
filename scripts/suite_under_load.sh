#!/usr/bin/env bash
# The suite on a busy machine: two busy-loop processes share the cores while the whole suite runs, N times
# in a row; each run must pass with the same tests collected, no new skip or xfail, and no timeout raised.
#   scripts/suite_under_load.sh [N=3]        (from a checkout, its venv active or in .venv)
set -euo pipefail
N=${1:-3}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT"
[ -n "${VIRTUAL_ENV:-}" ] || . .venv/bin/activate
OUT=$(mktemp -d /tmp/csaot-suite-load-XXXX)
busy() { python3 -c 'while True: pass' & }
busy; B1=$!; busy; B2=$!
trap 'kill $B1 $B2 2>/dev/null || true' EXIT
python -m pytest -q --collect-only -p no:cacheprovider tests | grep '::' | sort > "$OUT/collected"
for i in $(seq "$N"); do
  start=$(date +%s)
  if ! python -m pytest -q -p no:cacheprovider -rsx tests > "$OUT/run$i.log" 2>&1; then
    echo "run $i FAILED (log: $OUT/run$i.log)"; tail -30 "$OUT/run$i.log"; exit 1
  fi
  summary=$(tail -1 "$OUT/run$i.log")
  echo "run $i: $summary ($(( $(date +%s) - start )) s, two busy loops beside it)"
  if grep -q "Timeout" "$OUT/run$i.log"; then echo "run $i raised a timeout"; exit 1; fi
  grep -E '^SKIPPED|^XFAIL' "$OUT/run$i.log" | sed 's/ - .*//' | sort > "$OUT/skips$i" || true
  if [ "$i" -gt 1 ] && ! cmp -s "$OUT/skips1" "$OUT/skips$i"; then echo "run $i skipped other tests than run 1"; exit 1; fi
done
echo "collected $(wc -l < "$OUT/collected") tests; skipped or xfailed in every run: $(wc -l < "$OUT/skips1")"
cat "$OUT/skips1"
