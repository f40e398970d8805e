#!/usr/bin/env bash
# Issue 35's world study (experiments/studies/world.toml), resumable across sessions: seed 0 of
# every cell first, then seed 1, then seed 2, so a partial study is a whole grid; finished runs
# (committed ones included) are skipped. Then every method's final nets on the 8 and the concave
# course in every cell (Experiment 2; C5, C6, C7 read them), the published form, and STUDY.md.
#   CELLS="world-ours world-era" restricts the cells; JOBS=N runs N at a time (default 2).
# To keep editing a checkout while the runs go, run the script of a frozen one into this
# checkout's results (see scripts/studies.sh):
#   DQNROBOT=../runner/.venv/bin/dqnrobot RESULTS=$PWD/results/studies bash ../runner/scripts/world_study.sh
set -euo pipefail
cd "$(dirname "$0")/.."
D=${DQNROBOT:-.venv/bin/dqnrobot}
R=${RESULTS:-results/studies}/world
CELLS=${CELLS:-world-ours world-era world-pybullet}
cell_args=()
for c in $CELLS; do cell_args+=(--cell "$c"); done
for s in 0 1 2; do
  "$D" study world --out "$R" "${cell_args[@]}" --seed "$s" --jobs "${JOBS:-2}" --no-progress
done
for c in $CELLS; do
  for m in method-a method-b method-c method-d; do
    "$D" evaluate "$m" --track figure8 --results "$R/$c"
    "$D" evaluate "$m" --track concave --results "$R/$c"
  done
done
"$D" publish "$R"
"$D" report --study world --results "$R"
