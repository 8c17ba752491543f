#!/usr/bin/env bash
# The paper-scale Table I campaign on a 2-core machine: the long collections and trainings
# that are still to do, in two lanes (one per core) at idle priority, so the machine stays
# usable. Every step resumes where it stopped (datasets shard by shard, trainings from their
# newest checkpoint, also from the committed copy in models/in-progress/ when runs/ is gone)
# and is skipped once it is done, so after any stop the same command picks the campaign up:
#
#     bash scripts/table1_campaign.sh            # starts both lanes in the background
#     bash scripts/table1_campaign.sh 1          # only lane 1 (e.g. after changing its steps)
#     tail -f runs/campaign/lane-1.log runs/campaign/lane-2.log
#     bash scripts/table1_campaign.sh status     # each dataset, step and lane, one line each
#
# Each finished training is shipped next in its lane (`python scripts/ship_model.py ALGO NAME`:
# q-check, evaluation, model card into models/ALGO/light-NAME, to commit); a step whose model
# is shipped in models/ is skipped. The lane that finishes last makes the final table, one
# evaluation run over every shipped model (runs/table1-paper-final, resumable). The lanes:
#   lane 1: the datasets that are missing or incomplete and that an unfinished training
#           still needs (expert, greedy planning, medium);
#           OffRIPP on the expert data with a target refresh every 25
#           updates (docs/offripp-refresh25.json: the Q-propagation test, compared with the
#           shipped paper-preset model on the held-out instances, `offripp evaluate --seed 50`);
#           offline PPO on the expert data; BC on the medium data; offline PPO on the
#           medium data
#   lane 2: BC on the expert data; OffRIPP on the medium data (the paper preset, as the
#           shipped expert- and greedy-data models); BC on the greedy-planning data;
#           offline PPO on the greedy-planning data
# Offline PPO trains on the first 10% of one pass, as the paper preset of `reproduce table1`
# (`--epochs 0.1`; its recipe's 8 PPO epochs per batch make a full pass ~16 h on one core). The
# order: OffRIPP before BC, so each OffRIPP cell of the table is filled first, and every BC
# cell before the offline-PPO baseline's last two rows.
set -euo pipefail
cd "$(dirname "$0")/.."
OFFRIPP=.venv/bin/offripp
PYTHON=.venv/bin/python
mkdir -p runs/campaign

# finished RUN_DIR, complete DATASET_DIR
source scripts/campaign_lib.sh

# The lanes' trainings, in order: "ALGO DATASET NAME [offripp train options]" each, trained into
# runs/ALGO/light-NAME and shipped as models/ALGO/light-NAME (with the same options).
LANE_1_STEPS=("offripp expert expert-refresh25 --config docs/offripp-refresh25.json"
              "ppo-offline expert expert --epochs 0.1" "bc medium medium"
              "ppo-offline medium medium --epochs 0.1")
LANE_2_STEPS=("bc expert expert" "offripp medium medium" "bc greedy greedy"
              "ppo-offline greedy greedy --epochs 0.1")

wanted() {  # DATASET: true while a step on runs/data/DATASET-paper is not shipped (its
    # training or its shipping, whose q-check reads the data, still needs them); on a fresh
    # machine the data of shipped models are not rebuilt
    local step algo data name
    for step in "${LANE_1_STEPS[@]}" "${LANE_2_STEPS[@]}"; do
        read -r algo data name _ <<< "$step"
        [ "$data" = "$1" ] || continue
        [ -f "models/$algo/light-$name/README.md" ] || return 0
    done
    return 1
}

collect() {  # BEHAVIOUR: a complete dataset is only checked, a partial one resumed
    complete "runs/data/$1-paper" && return 0
    if ! wanted "$1"; then
        echo "$(date -u +%FT%TZ) collect $1: not needed (every model trained on it is shipped)"
        return 0
    fi
    echo "$(date -u +%FT%TZ) collect $1"
    # 2 workers: lane 2 mostly waits for these datasets meanwhile (the data do not depend on it)
    nice -n 19 "$OFFRIPP" collect --behaviour "$1" --preset paper --workers 2 --out "runs/data/$1-paper" --quiet
}

train() {  # ALGO DATASET NAME [offripp train options]: runs/ALGO/light-NAME
    local algo=$1 data=$2 name=$3
    shift 3
    if finished "models/$algo/light-$name" || finished "runs/$algo/light-$name"; then
        echo "$(date -u +%FT%TZ) $algo light-$name: finished"
        return 0
    fi
    until complete "runs/data/$data-paper"; do  # e.g. the medium data, collected by lane 1
        if flock -n runs/campaign/lane-1.lock true; then
            echo "$(date -u +%FT%TZ) $algo light-$name: runs/data/$data-paper is incomplete and lane 1," \
                "which collects it, is not running: start it (bash scripts/table1_campaign.sh 1)"
            return 1
        fi
        echo "$(date -u +%FT%TZ) $algo light-$name: waiting for runs/data/$data-paper"
        sleep 120
    done
    echo "$(date -u +%FT%TZ) train $algo light-$name"
    nice -n 19 "$OFFRIPP" train --algo "$algo" --dataset "runs/data/$data-paper" --out "runs/$algo/light-$name" \
        --threads 1 --quiet --in-progress "models/in-progress/$algo-light-$name" "$@"
}

ship() {  # ALGO NAME [ship_model options]: models/ALGO/light-NAME with its card, once
    local algo=$1 name=$2 out=models/$1/light-$2
    shift 2
    [ -f "$out/README.md" ] && return 0
    # a folder without its card is a shipping that was killed (kill -9) before it finished
    # (a shipped folder is committed only with its card): ship it again
    if [ -d "$out" ] && ! git ls-files --error-unmatch "$out" > /dev/null 2>&1; then rm -rf "$out"; fi
    echo "$(date -u +%FT%TZ) ship $algo light-$name"
    # a failed shipping stops only itself: the lane's next training does not depend on it
    nice -n 19 "$PYTHON" scripts/ship_model.py "$algo" "$name" "$@" > "runs/campaign/ship-$algo-$name.log" 2>&1 \
        || echo "$(date -u +%FT%TZ) ship $algo light-$name failed: see runs/campaign/ship-$algo-$name.log"
}

MODELS=(offripp/light-expert offripp/light-medium offripp/light-greedy bc/light-expert bc/light-medium
        bc/light-greedy ppo-offline/light-expert ppo-offline/light-medium ppo-offline/light-greedy)

final_table() {  # once every model is shipped: the table, by whichever lane gets here last
    local model
    for model in "${MODELS[@]}"; do
        if [ ! -f "models/$model/README.md" ]; then
            echo "$(date -u +%FT%TZ) final table: waits for models/$model (the other lane makes it)"
            return 0
        fi
    done
    local fd
    exec {fd}>>runs/campaign/final.lock
    if ! flock -n "$fd"; then
        echo "$(date -u +%FT%TZ) final table: the other lane is making it"
        exec {fd}>&-
        return 0
    fi
    # the other lane is done, so the evaluation has both cores: one worker process per core
    echo "$(date -u +%FT%TZ) final table"
    if nice -n 19 "$OFFRIPP" reproduce table1 --preset paper --models models --raor-extra raor:iterations=16 \
            --workers 2 --out runs/table1-paper-final > runs/campaign/final-table.log 2>&1; then
        echo "$(date -u +%FT%TZ) final table: runs/table1-paper-final/table1.md"
    else
        echo "$(date -u +%FT%TZ) final table failed: see runs/campaign/final-table.log"
    fi
    exec {fd}>&-
}

run_steps() {  # STEP...: train each step, then ship it; a step that fails stops only itself
    local step algo data name options
    for step in "$@"; do
        read -r algo data name options <<< "$step"
        # shellcheck disable=SC2086  # the options are words
        if train "$algo" "$data" "$name" $options; then
            ship "$algo" "$name" --data "$data" $options
        else
            echo "$(date -u +%FT%TZ) $algo light-$name: the training stopped with an error (above); the lane goes on"
        fi
    done
}

lane_1() {
    # The datasets first (on a fresh machine each one a step still needs is rebuilt, byte for
    # byte: greedy planning 5-12 min, medium 35-55 min, expert ~1.5 h), in the order the lanes'
    # first steps need them.
    collect expert
    collect greedy
    collect medium
    run_steps "${LANE_1_STEPS[@]}"
    final_table
}

lane_2() {
    run_steps "${LANE_2_STEPS[@]}"
    final_table
}

start_lane() {  # N: lane_N in the background, unless a lane N is running already
    local lock=runs/campaign/lane-$1.lock
    exec {fd}>>"$lock"
    if ! flock -n "$fd"; then
        echo "lane $1 is running already (kill -- -$(cat "$lock") stops it): not started again"
        exec {fd}>&-
        return 0
    fi
    # The lane and its trainings inherit the locked descriptor, so the lock lasts as long as any
    # of them runs (however they end); this shell lets go of its copy. Job control gives each
    # lane its own process group, so `kill -- -PID` stops a lane with its training.
    set -m
    "lane_$1" > "runs/campaign/lane-$1.log" 2>&1 &
    set +m
    echo "$!" > "$lock"
    echo "lane $1 (pid $!, stop it and its training with: kill -- -$!): runs/campaign/lane-$1.log"
    exec {fd}>&-
}

status() {  # where the campaign stands: each dataset, each step, each lane
    local behaviour step algo data name options log
    for behaviour in expert greedy medium; do
        if complete "runs/data/$behaviour-paper"; then
            echo "data $behaviour: complete"
        elif [ -f "runs/data/$behaviour-paper/manifest.json" ]; then
            echo "data $behaviour: $("$PYTHON" -c 'import json, sys; m = json.load(open(sys.argv[1]))
print(len(m["shards"]), "of", m["num_shards"], "shards")' "runs/data/$behaviour-paper/manifest.json")"
        elif wanted "$behaviour"; then
            echo "data $behaviour: missing (lane 1 collects it)"
        else
            echo "data $behaviour: not needed (every model trained on it is shipped)"
        fi
    done
    for step in "${LANE_1_STEPS[@]}" "${LANE_2_STEPS[@]}"; do
        read -r algo data name options <<< "$step"
        if [ -f "models/$algo/light-$name/README.md" ]; then
            echo "$algo light-$name: shipped (models/$algo/light-$name)"
        elif finished "runs/$algo/light-$name"; then
            echo "$algo light-$name: trained, not shipped yet (runs/$algo/light-$name)"
        else
            log=runs/$algo/light-$name/log.csv
            [ -f "$log" ] || log=models/in-progress/$algo-light-$name/log.csv
            if [ -f "$log" ]; then
                echo "$algo light-$name: unfinished, $(tail -n 1 "$log" | awk -F, '{print $(NF-1)}') transitions" \
                     "at its last logged update ($log)"
            else
                echo "$algo light-$name: not started"
            fi
        fi
    done
    for n in 1 2; do
        if [ -f "runs/campaign/lane-$n.lock" ] && ! flock -n "runs/campaign/lane-$n.lock" true; then
            echo "lane $n: running (runs/campaign/lane-$n.log)"
        else
            echo "lane $n: not running"
        fi
    done
}

if [ "${1:-}" = status ]; then
    status
    exit 0
fi

for lane in "${@:-1 2}"; do
    for n in $lane; do
        case $n in
            1|2) start_lane "$n" ;;
            *) echo "usage: bash scripts/table1_campaign.sh [1] [2]   (the lanes to start; default both)" \
                    "| status" >&2; exit 2 ;;
        esac
    done
done
