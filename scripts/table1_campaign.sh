#!/usr/bin/env bash
# The paper-scale Table I campaign on a 2-core machine: the long collections and trainings
# that are still to do, in two lanes (one per core) at idle priority, so the machine stays
# usable. Every step resumes where it stopped (datasets shard by shard, trainings from their
# newest checkpoint, also from the committed copy in models/in-progress/ when runs/ is gone)
# and is skipped once it is done, so after any stop the same command picks the campaign up:
#
#     bash scripts/table1_campaign.sh            # starts both lanes in the background
#     bash scripts/table1_campaign.sh 1          # only lane 1 (e.g. after changing the steps)
#     tail -f runs/campaign/lane-1.log runs/campaign/lane-2.log
#     bash scripts/table1_campaign.sh status     # each dataset, step and lane, one line each: the share
#                                                  # done and the time left at the recent pace
#
# Each finished training is shipped next in its lane (`python scripts/ship_model.py ALGO NAME`:
# q-check, evaluation, model card into models/ALGO/light-NAME, to commit); a step whose model
# is shipped in models/ is skipped. The lane that finishes last makes the final table, one
# evaluation run over every shipped model (runs/table1-paper-final, resumable). The lanes:
# both take their work from one queue (STEPS below): a lane that is free takes the first step
# that neither lane has taken and whose data are ready; with none ready, it collects the data of
# the first step that waits (datasets an unfinished training still needs only), or waits while
# the other lane collects them. The steps: OffRIPP on the expert data with a target refresh
# every 25 updates (docs/offripp-refresh25.json: the Q-propagation test, compared with the
# shipped paper-preset model on the held-out instances, `offripp evaluate --seed 50`), OffRIPP
# on the medium data (the paper preset, as the shipped expert- and greedy-data models), BC on
# each dataset, offline PPO on each. Offline PPO trains on the first 10% of one pass, as the
# paper preset of `reproduce table1` (`--epochs 0.1`; its recipe's 8 PPO epochs per batch make
# a full pass ~16 h on one core). The order: OffRIPP before BC, so each OffRIPP cell of the
# table is filled first, and every BC cell before the offline-PPO baseline's last rows.
set -euo pipefail
cd "$(dirname "$0")/.."
OFFRIPP=.venv/bin/offripp
PYTHON=.venv/bin/python
mkdir -p runs/campaign

# the two-lane table campaign (finished, complete, collect, train, ship, final_table, status)
source scripts/campaign_lib.sh

CAMPAIGN=table1
TASK=light
TABLE=table1
FILES=""  # runs/campaign/lane-1.log, lane-1.lock, ship-ALGO-NAME.log, final-table.log, ...
# The datasets first (on a fresh machine each one a step still needs is rebuilt, byte for
# byte: greedy planning 5-12 min, medium 35-55 min, expert ~1.5 h), in the order the lanes'
# first steps need them.
DATASETS=(expert greedy medium)
COLLECT_ARGS=(--preset paper)
CACHE_DATA=false
TRAIN_ARGS=()
SHIP_ARGS=()
FINAL_ARGS=(--raor-extra raor:iterations=16)

# The trainings, one queue for both lanes, in the order they are taken: "ALGO DATASET NAME
# [offripp train options]" each, trained into runs/ALGO/light-NAME and shipped as
# models/ALGO/light-NAME (with the same options).
STEPS=("offripp expert expert-refresh25 --config docs/offripp-refresh25.json" "offripp medium medium"
       "bc expert expert" "bc medium medium" "bc greedy greedy"
       "ppo-offline expert expert --epochs 0.1" "ppo-offline medium medium --epochs 0.1"
       "ppo-offline greedy greedy --epochs 0.1")

campaign_main "$@"
