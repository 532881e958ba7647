#!/usr/bin/env bash
# Is the behaviour unchanged since a revision? One seeded serial-mode run (the smoke config, 1,500 env steps) at
# REV and one on this working tree; their training histories (EL, CR, collisions per episode) must be identical.
#   scripts/check_same_behaviour.sh REV        (run from a checkout, its venv active or in .venv)
set -euo pipefail
REV=${1:?usage: scripts/check_same_behaviour.sh REV}
ROOT=$(cd "$(dirname "$0")/.." && pwd)
OUT=$(mktemp -d /tmp/csaot-same-behaviour-XXXX)
[ -n "${VIRTUAL_ENV:-}" ] || . "$ROOT/.venv/bin/activate"
git -C "$ROOT" worktree add -f --detach "$OUT/before" "$REV" >/dev/null
trap 'git -C "$ROOT" worktree remove --force "$OUT/before" >/dev/null 2>&1 || true' EXIT
export OMP_NUM_THREADS=1
run() {  # $1: name, $2: source tree (put first on the path, ahead of the installed package)
  (cd "$2" && PYTHONPATH="$2" python -m csaot_dist.cli train --config configs/smoke.yaml --mode serial --no-progress \
     --set "tracking.uri=sqlite:///$OUT/$1.db" --set tracking.experiment=same-behaviour \
     --set runtime.budget.env_steps=1500 --set runtime.budget.wall_time_s=100000 \
     --set "runtime.checkpoint_dir=$OUT/ckpt-$1" > "$OUT/$1.log" 2>&1)
}
run before "$OUT/before"
run after "$ROOT"
python - "$OUT" <<'PY'
import sys
from mlflow import MlflowClient

def history(db: str) -> dict:
    c = MlflowClient(f"sqlite:///{db}")
    (run,) = c.search_runs([c.get_experiment_by_name("same-behaviour").experiment_id])
    keys = sorted(k for k in run.data.metrics if k.startswith("train/"))
    return {k: [(m.step, m.value) for m in sorted(c.get_metric_history(run.info.run_id, k), key=lambda m: (m.step, m.timestamp))]
            for k in keys}

a, b = (history(f"{sys.argv[1]}/{n}.db") for n in ("before", "after"))
for k in sorted(set(a) | set(b)):
    print(f"{k}: {len(a.get(k, []))} episodes before, {len(b.get(k, []))} after, {'identical' if a.get(k) == b.get(k) else 'DIFFERENT'}")
sys.exit(0 if a == b and a else 1)
PY
