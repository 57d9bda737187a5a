#!/usr/bin/env bash
# DDQN vs PPO on the navigation task, each trained alone and as 3 federated robots (FedAvg, the
# paper's schedule: 800 episodes, a round every 200), 3 seeds; PPO also on the continuous-action
# variant of the task. Then the report (fedsim report) and the figure of docs/RESULTS.md.
# Usage:
#   bash experiments/learners.sh OUT_DIR [SEEDS...]        (default seeds: 0 1 2)
# writes OUT_DIR/learners/seed-S/<learner>-<local|fedavg>/ per run, OUT_DIR/learners/report.md
# and summary.json, and the figure and its numbers in docs/results/learners/.
set -euo pipefail
out=${1:?usage: learners.sh OUT_DIR [SEEDS...]}
shift
seeds=("${@:-0 1 2}")
# shellcheck disable=SC2206
seeds=(${seeds[*]})
fedsim=${FEDSIM:-fedsim}
python=${PYTHON:-python}
root="$out/learners"
# Every robot: 800 training episodes, 200 greedy evaluation episodes (the paper's budget).
common=(--agents 3 --episodes 800 --round-every 200 --eval-episodes 200 --no-report)
declare -A learner=(
  [ddqn]="--learner type=ddqn"
  [ppo]="--learner type=ppo"
  [ppo-continuous]="--learner type=ppo --task actions=continuous"
)
for seed in "${seeds[@]}"; do
  for name in ddqn ppo ppo-continuous; do
    # shellcheck disable=SC2086
    $fedsim "${common[@]}" ${learner[$name]} --seed "$seed" --local \
      --group "$name-local" --out "$root/seed-$seed/$name-local"
    # shellcheck disable=SC2086
    $fedsim "${common[@]}" ${learner[$name]} --seed "$seed" --strategy fedavg \
      --group "$name-fedavg" --out "$root/seed-$seed/$name-fedavg"
  done
done
$fedsim report "$root"
$python experiments/learners_figure.py "$root" docs/results/learners
