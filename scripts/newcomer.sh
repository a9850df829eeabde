#!/usr/bin/env bash
# A newcomer's first hour, scripted: a fresh clone of this checkout's HEAD in a temporary folder,
# then the README's two commands exactly as written there (read from its first bash block), each
# in its own fresh venv, timed, with an empty compile cache.  It checks what a person would look at:
# command 1 prints a Table I and writes runs/default/summary.json with validated entry points;
# command 2's pytest run passes.  Usage: bash scripts/newcomer.sh [--skip-tests]
set -euo pipefail
repo=$(git -C "$(dirname "$0")/.." rev-parse --show-toplevel)
work=$(mktemp -d /tmp/jaxseq-newcomer.XXXXXX)
# mktemp makes it 0700; a clone is readable by all as usual, which tests/test_cli.py needs: its
# permission tests import jaxseq from the checkout as the user nobody
chmod 755 "$work"
trap 'rm -rf "$work"' EXIT
git clone -q "$repo" "$work/jaxseq"
cd "$work/jaxseq"
export JAXSEQ_CACHE_DIR="$work/xla"   # an empty compile cache, as on a new machine
mapfile -t cmds < <(awk '/^```bash/{f=1; next} /^```/{if (f) exit} f && /^python3/' README.md)
[ "${#cmds[@]}" -eq 2 ] || { echo "newcomer: expected the README's two commands, found ${#cmds[@]}"; exit 1; }

echo "== command 1: ${cmds[0]}"
rm -rf .venv
start=$(date +%s)
bash -c "${cmds[0]}" > "$work/run.log" 2>&1 || { tail -30 "$work/run.log"; echo "newcomer: command 1 failed"; exit 1; }
echo "command 1: $(( $(date +%s) - start )) s"
grep -q "^Time (s)" "$work/run.log" || { tail -30 "$work/run.log"; echo "newcomer: no Table I printed"; exit 1; }
python3 - <<'PY'
import json, math
s = json.load(open("runs/default/summary.json"))
assert s["joint_convention"] == "kuka" and s["entry_points"], s.keys()
assert all(math.isfinite(v) for v in s["final"].values()) and s["final"]["time"] <= s["paper_initial"]["time"]
print(f"command 1: {len(s['entry_points'])} entry points, time {s['paper_initial']['time']:.3f} s (paper initial) "
      f"-> {s['final']['time']:.3f} s")
PY
sed -n '/^Metric/,/^Results/p' "$work/run.log"

if [ "${1:-}" != "--skip-tests" ]; then
  echo "== command 2: ${cmds[1]}"
  rm -rf .venv
  start=$(date +%s)
  bash -c "${cmds[1]}" > "$work/test.log" 2>&1 || { tail -30 "$work/test.log"; echo "newcomer: command 2 failed"; exit 1; }
  echo "command 2: $(( $(date +%s) - start )) s; $(tail -1 "$work/test.log")"
fi
echo "newcomer: ok"
