#!/usr/bin/env bash
# The paper-scale Table II campaign (the 3D fruit task) on a 2-core machine: three 18,500-episode
# datasets at lattice 50, nine trainings and one evaluation run, in two lanes (one per core) at
# idle priority. Every step resumes where it stopped (datasets and their state caches shard by
# shard, trainings from their newest checkpoint, also from the committed copy in
# models/in-progress/ when runs/ is gone) and is skipped once it is done, so after any stop the
# same command picks the campaign up:
#
#     bash scripts/table2_campaign.sh            # starts both lanes in the background
#     bash scripts/table2_campaign.sh 1          # only lane 1 (e.g. after changing the steps)
#     tail -f runs/campaign/table2-lane-1.log runs/campaign/table2-lane-2.log
#     bash scripts/table2_campaign.sh status     # each dataset, step and lane, one line each: the share
#                                                  # done and the time left at the recent pace
#     chrt --idle 0 bash scripts/table2_campaign.sh   # behind another campaign: Linux's SCHED_IDLE
#                                                   # gives the lanes only cores nothing else wants
#     kill -STOP -- -PGID; kill -CONT -- -PGID         # pause a lane (PGID: its bash's pid) and resume it
#
# Idle priority does not leave a multi-threaded torch training alone: BC with --threads 2 beside
# both lanes at SCHED_IDLE took 4-15 s per update, 0.75-1 s with the lanes paused (2-core AMD
# EPYC, 2026-12-24; its threads wait for each other while one shares its core). Pause the lanes
# for such a training, or give it one thread.
#
# The datasets (docs/fruit3d.md): `offripp collect --task fruit3d --preset paper` (18,500
# episodes, lattice 50, budgets 7-9) of the expert (the shipped 1,440-episode PPO snapshot,
# sampling), medium (the 288-, 384- and 480-episode snapshots in turn, sampling) and greedy
# planning, each with its state cache (1.0 GB), from which the trainings read the observations
# instead of replaying the env: written shard by shard as the data are collected
# (`--state-cache`), or afterwards by `offripp dataset cache` for shards collected without it. A
# dataset is (re)built only while one of its models is unshipped. Each finished training is
# shipped next in its lane (`python scripts/ship_model.py ALGO NAME --task fruit3d`: q-check,
# evaluation on the 50 protocol instances per budget, model card into models/ALGO/fruit3d-NAME,
# to commit); a step whose model is shipped is skipped. The lane that finishes last makes the
# final table, `offripp reproduce table2 --preset paper --models models`
# (runs/table2-paper-final, resumable). One pass over the data each, as Table I; offline PPO
# trains on the first 10% of one pass (`--epochs 0.1`, the paper preset of `reproduce table2`,
# its row says so). Both lanes take their work from one queue (STEPS below): a lane that is free
# takes the first step that neither lane has taken and whose data are ready (collected and
# cached); with none ready, it builds the data of the first step that waits (two workers, one
# lane per dataset) or waits while the other lane builds them. So the datasets come in the
# order the steps need them, one at a time (its two workers take both cores), and a lane
# trains on a dataset as soon as it is ready while the other goes on. On a fresh machine, where
# only the unshipped models' data are rebuilt, a lane resumes the first checkpointed training
# as soon as its data are back, instead of collecting every dataset first.
#
# Estimated cost, CPU-hours (user+sys; an estimate from 3 episodes per behaviour and 40 expert
# episodes for the updates, at lattice 50, one torch thread, nice 10 beside a nice-19 run, on
# the 2-core AMD EPYC (AVX2), 2026-12-24:
# `nice -n 10 .venv/bin/python benchmarks/table2_cost.py --out runs/table2-cost --episodes 3 --train-episodes 40`;
# docs/results.md, "Table II at the paper scale: the campaign"):
#   collect expert 2.5 + its cache 1.5; greedy planning 2.0 + 1.5; medium 2.6 + 1.4 (two
#           workers; the cache's share is saved where it is written while collecting)
#   OffRIPP 0.9 each; BC 0.5 each; offline PPO 0.4 each (10% of a pass; a full pass 3.7-3.9
#           per dataset)
#   each shipping (q-check, evaluation on 50 instances per budget) 0.04-0.08; the final table 0.3
#   in all about 18 CPU-hours, about 9-10 h on the two cores when nothing else runs. Few
#   episodes give the order of magnitude only: episode lengths and the machine's load vary it.
#
# Dry run at a tiny scale (24 episodes per dataset, lattice 10, 2 instances per budget, both
# lanes at nice 10, waited for; about 8 min on the shared 2-core machine), in a scratch copy
# of this checkout, so nothing of it can reach runs/ or models/ here:
#
#     bash scripts/table2_campaign.sh dry-run /tmp/table2-dry-run
#
# It copies the working tree (tracked and untracked files, not runs/, and without the fruit3d
# models shipped or in progress here) to the folder, runs the
# whole chain there (collect, cache, train with a checkpoint after every update into
# models/in-progress/, ship with model cards, the final table) with this checkout's Python and
# code (PYTHONPATH), and prints the status and the table. The scale comes from TABLE2_EPISODES,
# TABLE2_LATTICE, TABLE2_EVAL_EPISODES and TABLE2_CHECKPOINT_STEPS, which are honoured only in
# such a copy (a .table2-dry-run file marks it).
set -euo pipefail
cd "$(dirname "$0")/.."
OFFRIPP=${OFFRIPP:-.venv/bin/offripp}
PYTHON=${PYTHON:-.venv/bin/python}

if [ "${1:-}" = dry-run ]; then
    scratch=${2:?usage: bash scripts/table2_campaign.sh dry-run DIR (a new or empty folder)}
    if [ -e "$scratch" ] && [ -n "$(ls -A "$scratch")" ]; then
        echo "$scratch exists and is not empty: give a new folder" >&2
        exit 2
    fi
    if [ ! -x "$PYTHON" ]; then
        echo "no Python at $PYTHON: run it with PYTHON=/path/to/venv/bin/python (offripp's environment)" >&2
        exit 2
    fi
    python=$(cd "$(dirname "$PYTHON")" && pwd)/$(basename "$PYTHON")  # absolute, as the copy runs elsewhere
    mkdir -p "$scratch"
    # the working tree as it is (a file deleted but not yet committed is left out)
    git ls-files -z --cached --others --exclude-standard | tar --null --ignore-failed-read -T - -cf - 2>/dev/null \
        | tar -C "$scratch" -xf -
    ln -s "$(dirname "$(dirname "$python")")" "$scratch/.venv"
    # the copy trains its own tiny models: the paper-scale ones shipped or in progress here
    # would be skipped (or resumed) there, and the final table refuses a model of another scale
    rm -rf "$scratch"/models/{offripp,bc,ppo-offline}/fruit3d-* "$scratch"/models/in-progress/*-fruit3d-*
    touch "$scratch/.table2-dry-run"
    cd "$scratch"
    export PYTHONPATH=$PWD  # the copy's code, not the one the venv has installed
    export TABLE2_EPISODES=${TABLE2_EPISODES:-24} TABLE2_LATTICE=${TABLE2_LATTICE:-10}
    export TABLE2_EVAL_EPISODES=${TABLE2_EVAL_EPISODES:-2} TABLE2_CHECKPOINT_STEPS=${TABLE2_CHECKPOINT_STEPS:-1}
    export NICE=${NICE:-10} WAIT_S=${WAIT_S:-5} PYTHON=$PWD/.venv/bin/python OFFRIPP=$PWD/.venv/bin/offripp
    git init -q  # ship() asks git whether a model folder is committed
    bash scripts/table2_campaign.sh
    sleep 1
    while ! flock -n runs/campaign/table2-lane-1.lock true || ! flock -n runs/campaign/table2-lane-2.lock true; do
        sleep 5
    done
    cat runs/campaign/table2-lane-1.log runs/campaign/table2-lane-2.log
    bash scripts/table2_campaign.sh status
    cat runs/table2-paper-final/table2.md
    exit 0
fi

mkdir -p runs/campaign

# the two-lane table campaign (finished, complete, collect, train, ship, final_table, status)
source scripts/campaign_lib.sh

CAMPAIGN=table2
TASK=fruit3d
TABLE=table2
FILES=table2-  # runs/campaign/table2-lane-1.log, table2-ship-ALGO-NAME.log, ...
DATASETS=(expert greedy medium)
# --state-cache: each shard's state cache is written as it is collected (no replay afterwards)
COLLECT_ARGS=(--task fruit3d --preset paper --state-cache)
CACHE_DATA=true
TRAIN_ARGS=()
SHIP_ARGS=(--task fruit3d)
FINAL_ARGS=()

# The trainings, one queue for both lanes, in the order they are taken: "ALGO DATASET NAME
# [offripp train options]" each, trained into runs/ALGO/fruit3d-NAME and shipped as
# models/ALGO/fruit3d-NAME (with the same options). Each dataset's OffRIPP cell first, the BC
# cells before the offline-PPO baseline's, the long trainings before the short ones.
STEPS=("offripp expert expert" "offripp greedy greedy" "offripp medium medium"
       "bc expert expert" "bc greedy greedy" "bc medium medium"
       "ppo-offline expert expert --epochs 0.1" "ppo-offline greedy greedy --epochs 0.1"
       "ppo-offline medium medium --epochs 0.1")

if [ -n "${TABLE2_EPISODES:-}${TABLE2_LATTICE:-}${TABLE2_EVAL_EPISODES:-}${TABLE2_CHECKPOINT_STEPS:-}" ]; then
    if [ ! -f .table2-dry-run ]; then
        echo "TABLE2_EPISODES, TABLE2_LATTICE, TABLE2_EVAL_EPISODES and TABLE2_CHECKPOINT_STEPS make a dry run:" \
             "run it in a scratch copy (bash scripts/table2_campaign.sh dry-run DIR), not here" >&2
        exit 2
    fi
    # the tiny scale: in the collections, the shippings' checks, the trainings' checkpoints and
    # the final table (a config of the paper preset with the same changes)
    if [ -n "${TABLE2_EPISODES:-}" ]; then COLLECT_ARGS+=(--episodes "$TABLE2_EPISODES" --episodes-per-shard 8); fi
    if [ -n "${TABLE2_LATTICE:-}" ]; then
        COLLECT_ARGS+=(--lattice-size "$TABLE2_LATTICE")
        SHIP_ARGS+=(--lattice-size "$TABLE2_LATTICE")
    fi
    if [ -n "${TABLE2_EVAL_EPISODES:-}" ]; then
        SHIP_ARGS+=(--eval-episodes "$TABLE2_EVAL_EPISODES" --qcheck-episodes 8)
    fi
    if [ -n "${TABLE2_CHECKPOINT_STEPS:-}" ]; then TRAIN_ARGS+=(--checkpoint-every-steps "$TABLE2_CHECKPOINT_STEPS"); fi
    "$PYTHON" - runs/campaign/table2-dry-run.json <<'EOF'
import os
import sys

from offripp.eval.reproduce import reproduce_preset

config = reproduce_preset("paper", "fruit3d")
if os.environ.get("TABLE2_EPISODES"):
    config = config.replace(dataset_episodes=int(os.environ["TABLE2_EPISODES"]))
if os.environ.get("TABLE2_LATTICE"):
    config = config.replace(fruit3d=config.fruit3d.replace(lattice_size=int(os.environ["TABLE2_LATTICE"])))
if os.environ.get("TABLE2_EVAL_EPISODES"):
    config = config.replace(eval_episodes=int(os.environ["TABLE2_EVAL_EPISODES"]))
config.save(sys.argv[1])
EOF
    FINAL_ARGS+=(--config runs/campaign/table2-dry-run.json)
fi

campaign_main "$@"
