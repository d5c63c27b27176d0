#!/usr/bin/env bash
# The `converged` grid in the order its pieces answer questions (README, "Results at the
# converged budget"): the budget-choosing curves first, then three seeds of every method the
# claims still lack, the BenchMARL peers (3 seeds each), the rest after. Each piece is an
# ordinary `ehcama experiment` run: finished trials are skipped, unfinished ones resume from
# their checkpoints, so this script can be stopped and started again at any point. Exits 1 when
# a piece failed (run it again to retry). Do not edit it while it runs: bash reads it as it goes.
# Usage: scripts/converged_grid.sh [OUT]   (default docs/results/converged; 2 trials at a time)
set -uo pipefail
out=${1:-docs/results/converged}
failed=0
run() { ehcama experiment "$@" --preset converged --cpus-per-trial 1 --max-concurrent 2 || { failed=1; echo "piece failed (rerun to retry): $*"; }; }
run scalability --out "$out" --uavs 20 --methods ehcama,dhcama --seeds 0,1,2
run scalability --out "$out" --uavs 20 --methods sac --seeds 0,1,2,3,4
run scalability --out "$out" --uavs 20 --methods variant-a,hama,maddpg --seeds 0,1,2
run scalability --out "$out" --uavs 20 --methods benchmarl-mappo,benchmarl-masac,benchmarl-ippo --seeds 0,1,2
run scalability --out "$out-absolute" --uavs 20 --methods ehcama --seeds 0,1,2 --set relative_positions=false
run scalability --out "$out-sac-wall" --uavs 20 --methods sac --seeds 0,1,2 --set episodes=12800 --set eval_every=640 --set checkpoint_every=3200
run scalability --out "$out" --uavs 20 --methods ehcama,dhcama,variant-a,hama,maddpg --seeds 3,4
run ablation --out "$out"
run scalability --out "$out" --uavs 20
# N = 50: the runs of about an hour first; DHCAMA's take 4-5 core-hours while its swarm piles up
run scalability --out "$out" --uavs 50 --methods ehcama,hama,sac --seeds 0,1,2
run scalability --out "$out" --uavs 50 --methods dhcama --seeds 0,1,2
run scalability --out "$out"
run transfer --out "$out"
exit $failed
