#!/usr/bin/env bash
# The experiments behind docs/RESULTS.md, each one fedsim command. Usage:
#   bash experiments/run.sh OUT_DIR [paper|generalisation|generalisation_blocked|stragglers|
#                                    byzantine|sim_to_real|all]
# Every run writes OUT_DIR/<name>/ with summary.json, report.md and figures/.
set -euo pipefail
out=${1:?usage: run.sh OUT_DIR [which]}
which=${2:-all}
fedsim=${FEDSIM:-fedsim}

paper() {
  # The paper's protocol: 1 local agent, 2 and 3 agents with FedAvg; 800 episodes, a round
  # every 200, 200 greedy evaluation episodes of at most 200 steps.
  $fedsim paper --out "$out/paper"
}

generalisation() {
  # Each agent trains in its own world with range sensing; everything is evaluated on the
  # maze, which no agent trained in (200 episodes per agent). Local-only models vs the
  # federated model, a round every 25 episodes, seeds 0-2.
  local common=(--agents 3 --layouts default,corridor,two_rooms --eval-layout maze
                --task range_rays=16 --eval-episodes 200 --round-every 25 --no-report)
  for seed in 0 1 2; do
    $fedsim "${common[@]}" --seed "$seed" --group generalisation-local --local \
      --out "$out/generalisation/seed-$seed/generalisation-local"
    $fedsim "${common[@]}" --seed "$seed" --group generalisation-fedavg \
      --out "$out/generalisation/seed-$seed/generalisation-fedavg"
  done
  $fedsim report "$out/generalisation"
}

generalisation_blocked() {
  # The same, but targets may hide behind obstacles (spawn_clear_path=false): the robots must
  # use their range rays, and the worlds differ more. A round every 25 episodes.
  local common=(--agents 3 --layouts default,corridor,two_rooms --eval-layout maze
                --task range_rays=16 --task spawn_clear_path=false --round-every 25
                --eval-episodes 100)
  $fedsim "${common[@]}" --local --out "$out/generalisation-blocked-local"
  $fedsim "${common[@]}" --out "$out/generalisation-blocked-fedavg"
}

stragglers() {
  # 4 robots, one 4x slower (0.3 s extra per ~0.1 s episode). Sync FedAvg waits for it every
  # round; FedBuff (buffer 3) goes on with whichever robots report, and the slow robot drops
  # its round once the run is complete. Seeds 0-2.
  local common=(--agents 4 --delays 0,0,0,0.3 --eval-episodes 100 --no-report)
  # max_staleness=2: the slow robot's first update (built on v0, pushed at v3) is refused and
  # it retrains on a current model; with 6 it was mixed in and wrecked the model (35% success).
  local fedbuff=(--strategy fedbuff -S buffer_size=3 -S max_staleness=2)
  for seed in 0 1 2; do
    $fedsim "${common[@]}" --seed "$seed" --group stragglers-fedavg --strategy fedavg \
      --out "$out/stragglers/seed-$seed/stragglers-fedavg"
    $fedsim "${common[@]}" --seed "$seed" --group stragglers-fedbuff "${fedbuff[@]}" \
      --out "$out/stragglers/seed-$seed/stragglers-fedbuff"
    # the same with 5 and 7 global versions (rounds of 1,000 and 1,400 episodes) instead of 4:
    # the fast robots train more in the time FedAvg spends waiting for the slow one
    for versions in 5 7; do
      $fedsim "${common[@]}" --seed "$seed" --episodes $((versions * 200)) \
        --group "stragglers-fedbuff-$versions-versions" "${fedbuff[@]}" \
        --out "$out/stragglers/seed-$seed/stragglers-fedbuff-$versions-versions"
    done
  done
  $fedsim report "$out/stragglers"
}

byzantine() {
  # 5 robots, 1 malicious (its delta scaled x10); 400 episodes with a round every 25 (16
  # rounds: median and Krum keep one robot's values per round, and need many rounds to
  # average over robots in time). Seeds 0-2 for the attack-free run and the robust rules.
  local common=(--agents 5 --episodes 400 --round-every 25 --eval-episodes 50 --no-report)
  local attack=(--malicious 1 --attack scale)
  run_byz() {  # seed name args...
    local seed=$1 name=$2; shift 2
    $fedsim "${common[@]}" --seed "$seed" --group "$name" "$@" --out "$out/byzantine/seed-$seed/$name"
  }
  for seed in 0 1 2; do
    run_byz "$seed" none-fedavg --strategy fedavg
    run_byz "$seed" scale-median "${attack[@]}" --strategy median
    run_byz "$seed" scale-trimmed_mean "${attack[@]}" --strategy trimmed_mean -S beta=0.2
    run_byz "$seed" scale-krum "${attack[@]}" --strategy krum
  done
  run_byz 0 scale-fedavg "${attack[@]}" --strategy fedavg
  run_byz 0 scale-multikrum "${attack[@]}" --strategy multikrum
  run_byz 0 scale-geomed "${attack[@]}" --strategy geomed
  run_byz 0 scale-centered_clip "${attack[@]}" --strategy centered_clip
  run_byz 0 scale-centered_clip-tau10 "${attack[@]}" --strategy centered_clip -S clip_tau=10
  $fedsim report "$out/byzantine"
}

sim_to_real() {
  # Three fleets trained in PyBullet (3 FedAvg robots, seeds 0-2), each one's global model
  # evaluated unchanged over ROS 2 on the PyBullet-backed ROS robot, 200 episodes per
  # condition (experiments/sim_to_real.py); then the seeds pooled.
  local python=${PYTHON:-python}
  local conditions=simulation,ros2-ideal,ros2-50ms,ros2-100ms,ros2-100ms-drift
  conditions+=,ros2-50ms-localised,ros2-100ms-localised,ros2-100ms-drift-localised
  local evals=()
  for seed in 0 1 2; do
    $fedsim --agents 3 --seed "$seed" --out "$out/sim_to_real/train-seed-$seed"
    $python experiments/sim_to_real.py --train "$out/sim_to_real/train-seed-$seed" \
      --conditions "$conditions" --out "$out/sim_to_real/eval-seed-$seed"
    evals+=("$out/sim_to_real/eval-seed-$seed")
  done
  $python experiments/sim_to_real.py --pool "${evals[@]}" --out "$out/sim_to_real/pooled"
}

case $which in
  all) paper; generalisation; generalisation_blocked; stragglers; byzantine; sim_to_real ;;
  paper|generalisation|generalisation_blocked|stragglers|byzantine|sim_to_real) "$which" ;;
  *) echo "unknown experiment: $which" >&2; exit 2 ;;
esac
