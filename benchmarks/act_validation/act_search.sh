#!/usr/bin/env bash
# Issue 42: the suite's ACT-family search (cpu profile, validation seeds), one run at a time, the most
# informative first: the current recipe (lr 1e-4, chunk 8 + ensemble), then chunk 30 (cause 3), lr 3e-4,
# chunks of 10 executed whole, ACT's preset lr 1e-5 (cause 2), and the rest of the grid. Each call is
# `lerobot-histat-suite`, which keeps finished runs, so a rerun goes on where this one stopped.
set -uo pipefail
cd "$(dirname "$0")/../.."
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 WANDB_MODE=disabled
# the ids are the cpu profile's (lerobot-histat-suite --profile cpu --tables act_search --dry_run lists them)
ALL_TABLES=main,act,ablation,codebook,act_search,smoothness,runtime
ORDER=(dcc503ff dba6c9c9 582f8661 f3510b68 3b5aeeeb b057395f c94b9656 7cf3944f a9cd9d7b)
for id in "${ORDER[@]}"; do
  echo "=== [$(date -u +%H:%M:%S) UTC] act_search run $id"
  .venv/bin/lerobot-histat-suite --profile cpu --tables act_search --tasks PickCube --only "$id"
  echo "=== [$(date -u +%H:%M:%S) UTC] done rc=$?"
  # A run's report covers only the tables it was asked for; every table is written again from the run JSONs.
  .venv/bin/lerobot-histat-suite --profile cpu --tables "$ALL_TABLES" --report_only
done
