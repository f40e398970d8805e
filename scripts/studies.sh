#!/usr/bin/env bash
# Issue 14's study runs (sensitivity, camera, restart, era), resumable across sessions: seed 0
# of every cell of every study first, then seed 1, then seed 2, so a partial study is a whole
# grid. Finished runs (committed ones included) are skipped. After runs finish:
#   dqnrobot publish results/studies/<name>; dqnrobot report --study <name>
#   git add $(dqnrobot publish results/studies/<name> --files)
# To keep editing a checkout while the runs go, run the script of a frozen one (git worktree add
# --detach ../runner HEAD; make install there) into this checkout's results:
#   DQNROBOT=../runner/.venv/bin/dqnrobot RESULTS=$PWD/results/studies \
#     bash ../runner/scripts/studies.sh
set -euo pipefail
cd "$(dirname "$0")/.."
D=${DQNROBOT:-.venv/bin/dqnrobot}
R=${RESULTS:-results/studies}
# Two cells are the sensitivity cell gamma-0.9_terminal-yes_rmsprop-ours config for config (the
# first defaults, before issue 14 decided them, at num_tests = 20): camera-ours_line-on's (a)
# and (b) and restart-road's (b) and (c).
# Their seed folders are relative symbolic links to its finished runs, not trained twice (seed 0
# of camera-ours_line-on, trained before the links, gave the same files as the sensitivity cell's).
# Git stores the link; `dqnrobot study` reads the run through it and still refuses it if its
# config.json is not the cell's, and `--force` moves the link aside, not the run it points at.
BASE=$R/sensitivity/gamma-0.9_terminal-yes_rmsprop-ours
link() {  # link <seed> <destination cell> <method>...: the finished base runs not there yet
  local seed=$1 cell=$2
  shift 2
  for m in "$@"; do
    if [ -f "$BASE/$m/seed-$seed/DONE" ] && [ ! -e "$cell/$m/seed-$seed" ]; then
      mkdir -p "$cell/$m"
      ln -sr "$BASE/$m/seed-$seed" "$cell/$m/seed-$seed"
    fi
  done
}
for s in 0 1 2; do
  "$D" study sensitivity --out "$R/sensitivity" --seed "$s" --jobs "${JOBS:-2}" --no-progress
  link "$s" "$R/camera/camera-ours_line-on" method-a method-b
  "$D" study camera --out "$R/camera" --seed "$s" --jobs "${JOBS:-2}" --no-progress
  link "$s" "$R/restart/restart-road" method-b method-c
  "$D" study restart --out "$R/restart" --seed "$s" --jobs "${JOBS:-2}" --no-progress
  "$D" study era --out "$R/era" --seed "$s" --jobs "${JOBS:-2}" --no-progress
done
