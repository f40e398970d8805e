#!/usr/bin/env bash
# Issue 14's study runs, resumable across sessions: seed 0 of every cell of every study first,
# then seed 1, then seed 2, so a partial study is a whole grid. Finished runs (committed ones
# included) are skipped. After runs finish: dqnrobot publish results/studies/<name>, then
# dqnrobot report --study <name>, then git add $(dqnrobot publish results/studies/<name> --files).
set -euo pipefail
cd "$(dirname "$0")/.."
D=${DQNROBOT:-.venv/bin/dqnrobot}
R=results/studies
# restart-road is the sensitivity cell gamma-0.9_terminal-yes_rmsprop-ours's (b) and (c), config
# for config (both are the defaults with num_tests = 20): copied, not trained twice.
BASE=$R/sensitivity/gamma-0.9_terminal-yes_rmsprop-ours
for s in 0 1 2; do
  "$D" study sensitivity --seed "$s" --jobs "${JOBS:-2}" --no-progress
  "$D" study camera --seed "$s" --jobs "${JOBS:-2}" --no-progress
  for m in method-b method-c; do
    if [ -f "$BASE/$m/seed-$s/DONE" ] && [ ! -e "$R/restart/restart-road/$m/seed-$s" ]; then
      mkdir -p "$R/restart/restart-road/$m"
      cp -r "$BASE/$m/seed-$s" "$R/restart/restart-road/$m/"
    fi
  done
  "$D" study restart --seed "$s" --jobs "${JOBS:-2}" --no-progress
done
