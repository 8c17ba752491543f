# Shared by the campaign scripts (scripts/*_campaign.sh), sourced from the repository root after
# PYTHON and OFFRIPP are set: whether a training or a collection is done, and the two-lane
# table campaign (scripts/table1_campaign.sh, scripts/table2_campaign.sh).

finished() {  # RUN_DIR: true when RUN_DIR/model.pt is a finished training
    "$PYTHON" - "$1" <<'EOF'
import sys
from pathlib import Path

from offripp.nets.checkpoint import load_checkpoint, training_finished

model = Path(sys.argv[1]) / "model.pt"
sys.exit(0 if model.is_file() and training_finished(load_checkpoint(model)) else 1)
EOF
}

complete() {  # DATASET_DIR: true when its manifest says complete
    "$PYTHON" -c 'import json, sys; sys.exit(0 if json.load(open(sys.argv[1]))["complete"] else 1)' \
        "$1/manifest.json" 2>/dev/null
}

cached() {  # DATASET_DIR: true when every shard of the (complete) dataset has its state cache
    "$PYTHON" - "$1" <<'EOF' 2>/dev/null
import sys

from offripp.data.cache import has_cache
from offripp.data.format import read_manifest

manifest = read_manifest(sys.argv[1])
sys.exit(0 if all(has_cache(sys.argv[1], entry) for entry in manifest["shards"].values()) else 1)
EOF
}

# ---------------------------------------------------------------------------------------------
# The two-lane table campaign. The script that sources this sets, before calling campaign_main:
#   CAMPAIGN      the script's name in messages, e.g. table1 (runs scripts/$CAMPAIGN_campaign.sh)
#   TASK          the models' task: runs/ALGO/TASK-NAME, shipped as models/ALGO/TASK-NAME
#   TABLE         the final table: `offripp reproduce TABLE`, into runs/TABLE-paper-final
#   FILES         prefix of its files in runs/campaign/ (locks, logs), "" for Table I's own names
#   DATASETS      the behaviours (the status lists them in this order; the queue decides
#                 when each is collected)
#   COLLECT_ARGS  `offripp collect` options besides --behaviour, --workers and --out
#   CACHE_DATA    true: a dataset gets its state cache (`offripp dataset cache`) before training
#   TRAIN_ARGS    further `offripp train` options (all steps; the step's own follow them)
#   SHIP_ARGS     further `scripts/ship_model.py` options (all steps)
#   FINAL_ARGS    further `offripp reproduce TABLE --models models` options
#   STEPS         the trainings, "ALGO DATASET NAME [train options]" each, in the order they are
#                 taken: one queue for both lanes (run_queue)
NICE=${NICE:-19}

data_dir() {  # BEHAVIOUR: its dataset folder
    if [ "$TASK" = light ]; then echo "runs/data/$1-paper"; else echo "runs/data/$TASK-$1-paper"; fi
}

ready() {  # BEHAVIOUR: its dataset is complete (and cached where the campaign trains from caches)
    complete "$(data_dir "$1")" && { [ "$CACHE_DATA" != true ] || cached "$(data_dir "$1")"; }
}

wanted() {  # DATASET: true while a step on its data is not shipped (its training or its
    # shipping, whose q-check and evaluation read the data, still needs them); on a fresh
    # machine the data of shipped models are not rebuilt
    local step algo data name
    for step in "${STEPS[@]}"; do
        read -r algo data name _ <<< "$step"
        [ "$data" = "$1" ] || continue
        [ -f "models/$algo/$TASK-$name/README.md" ] || return 0
    done
    return 1
}

collect() {  # BEHAVIOUR: a complete dataset is only checked, a partial one resumed; then its cache
    local out
    out=$(data_dir "$1")
    if ! ready "$1" && ! wanted "$1"; then
        echo "$(date -u +%FT%TZ) collect $1: not needed (every model trained on it is shipped)"
        return 0
    fi
    if ! complete "$out"; then
        echo "$(date -u +%FT%TZ) collect $1"
        # 2 workers: the other lane trains meanwhile, or waits for these data
        nice -n "$NICE" "$OFFRIPP" collect --behaviour "$1" "${COLLECT_ARGS[@]}" --workers 2 --out "$out" --quiet \
            || return 1
    fi
    if [ "$CACHE_DATA" = true ] && ! cached "$out"; then
        # shard by shard, resumable: the trainings read the states from it, not by replaying the env
        echo "$(date -u +%FT%TZ) cache $1"
        nice -n "$NICE" "$OFFRIPP" dataset cache "$out" --workers 2 --quiet || return 1
    fi
}

train() {  # ALGO DATASET NAME [offripp train options]: runs/ALGO/TASK-NAME (its data are ready)
    local algo=$1 data=$2 name=$3
    shift 3
    if finished "models/$algo/$TASK-$name" || finished "runs/$algo/$TASK-$name"; then
        echo "$(date -u +%FT%TZ) $algo $TASK-$name: finished"
        return 0
    fi
    echo "$(date -u +%FT%TZ) train $algo $TASK-$name"
    # a checkpoint at least every 10 minutes (the default of --checkpoint-every), copied to
    # models/in-progress/ to commit: a fresh machine resumes from it when runs/ is gone
    nice -n "$NICE" "$OFFRIPP" train --algo "$algo" --dataset "$(data_dir "$data")" --out "runs/$algo/$TASK-$name" \
        --threads 1 --quiet --in-progress "models/in-progress/$algo-$TASK-$name" "${TRAIN_ARGS[@]}" "$@"
}

ship() {  # ALGO NAME [ship_model options]: models/ALGO/TASK-NAME with its card, once
    local algo=$1 name=$2 out=models/$1/$TASK-$2
    shift 2
    [ -f "$out/README.md" ] && return 0
    # a folder without its card is a shipping that was killed (kill -9) before it finished
    # (a shipped folder is committed only with its card): ship it again
    if [ -d "$out" ] && ! git ls-files --error-unmatch "$out" > /dev/null 2>&1; then rm -rf "$out"; fi
    echo "$(date -u +%FT%TZ) ship $algo $TASK-$name"
    # a failed shipping stops only itself (false: the lane does not take the step again; the
    # next training does not depend on it)
    if ! nice -n "$NICE" "$PYTHON" scripts/ship_model.py "$algo" "$name" "$@" \
            > "runs/campaign/${FILES}ship-$algo-$name.log" 2>&1; then
        echo "$(date -u +%FT%TZ) ship $algo $TASK-$name failed: see runs/campaign/${FILES}ship-$algo-$name.log"
        return 1
    fi
}

try_lock() {  # FILE: lock FILE without waiting, on a descriptor left open in LOCK_FD (close it,
    # `exec {LOCK_FD}>&-`, to let go; a child process inherits it and holds the lock while it
    # runs); false, with nothing left open, when another process holds it
    exec {LOCK_FD}>>"$1"
    flock -n "$LOCK_FD" && return 0
    exec {LOCK_FD}>&-
    return 1
}

final_table() {  # once every model of the table is shipped: the table, by whichever lane gets here last
    local algo behaviour
    for algo in offripp bc ppo-offline; do
        for behaviour in "${DATASETS[@]}"; do
            if [ ! -f "models/$algo/$TASK-$behaviour/README.md" ]; then
                echo "$(date -u +%FT%TZ) final table: waits for models/$algo/$TASK-$behaviour (the other lane makes it)"
                return 0
            fi
        done
    done
    local fd
    if ! try_lock "runs/campaign/${FILES}final.lock"; then
        echo "$(date -u +%FT%TZ) final table: the other lane is making it"
        return 0
    fi
    fd=$LOCK_FD
    # the other lane is done, so the evaluation has both cores: one worker process per core
    echo "$(date -u +%FT%TZ) final table"
    if nice -n "$NICE" "$OFFRIPP" reproduce "$TABLE" --preset paper --models models "${FINAL_ARGS[@]}" \
            --workers 2 --out "runs/$TABLE-paper-final" > "runs/campaign/${FILES}final-table.log" 2>&1; then
        echo "$(date -u +%FT%TZ) final table: runs/$TABLE-paper-final/$TABLE.md"
    else
        echo "$(date -u +%FT%TZ) final table failed: see runs/campaign/${FILES}final-table.log"
    fi
    exec {fd}>&-
}

step_lock() {  # ALGO NAME: the file a lane holds while it trains and ships that step
    echo "runs/campaign/${FILES}step-$1-$2.lock"
}

data_lock() {  # DATASET: the file a lane holds while it collects (and caches) that dataset
    echo "runs/campaign/${FILES}data-$1.lock"
}

run_queue() {  # LANE STEP...: the campaign's one queue of steps, shared by both lanes
    # A lane takes the first step that is not shipped, that no lane holds (step_lock, held
    # while it trains and ships, and by the training itself, which inherits it) and whose
    # data are ready, so that the steps go in the queue's order whichever lane is free (a
    # lane does not sit on a fixed list while the other has work left), and a lane does not
    # wait for one dataset while another's steps could train. With no step ready, the lane
    # builds the data of the first step that waits (data_lock: one lane per dataset), or
    # waits while the other lane builds them, and looks again: so the datasets come in the
    # order the queue needs them, and on a fresh machine a lane trains on the first dataset
    # rebuilt instead of collecting the next. A step or a dataset that fails stops only
    # itself: the lane does not take it again.
    local lane=$1 step algo data name options fd pick waiting failed=" " failed_data=" "
    shift
    mkdir -p runs/campaign
    while true; do
        pick="" waiting=""
        for step in "$@"; do
            read -r algo data name options <<< "$step"
            [ -f "models/$algo/$TASK-$name/README.md" ] && continue
            [[ "$failed" == *" $algo/$name "* ]] && continue
            [[ "$failed_data" == *" $data "* ]] && continue
            flock -n "$(step_lock "$algo" "$name")" true || continue  # the other lane has it
            if ready "$data"; then pick=$step; break; fi
            [ -n "$waiting" ] || waiting=$step
        done
        if [ -z "$pick" ]; then
            [ -n "$waiting" ] || return 0  # every step shipped, failed here or held by the other lane
            read -r algo data name options <<< "$waiting"
            if try_lock "$(data_lock "$data")"; then
                fd=$LOCK_FD
                echo "$lane" > "$(data_lock "$data")"
                # the collection and its workers inherit the lock, as a training its step's
                if ! collect "$data" || ! ready "$data"; then  # (ready: no loop on data a collection left unready)
                    echo "$(date -u +%FT%TZ) collect $data failed (above); the lane leaves the steps on it"
                    failed_data+="$data "
                fi
                exec {fd}>&-
                continue
            fi
            echo "$(date -u +%FT%TZ) $algo $TASK-$name: waiting for $(data_dir "$data") (the other lane builds it)"
            sleep "${WAIT_S:-120}"
            continue
        fi
        read -r algo data name options <<< "$pick"
        try_lock "$(step_lock "$algo" "$name")" || continue  # the other lane took it just now
        fd=$LOCK_FD
        echo "$lane" > "$(step_lock "$algo" "$name")"  # for the status (the lock is the open descriptor's)
        # shellcheck disable=SC2086  # the options are words
        if train "$algo" "$data" "$name" $options; then
            if ! ship "$algo" "$name" --data "$data" --dataset "$(data_dir "$data")" "${SHIP_ARGS[@]}" $options; then
                failed+="$algo/$name "
            fi
        else
            echo "$(date -u +%FT%TZ) $algo $TASK-$name: the training stopped with an error (above); the lane goes on"
            failed+="$algo/$name "
        fi
        exec {fd}>&-
    done
}

lane() {  # N: one lane of the campaign: the queue (trainings, and the data they wait for), then the table
    run_queue "$1" "${STEPS[@]}"
    final_table
}

start_lane() {  # N: lane_N in the background, unless a lane N is running already
    local lock=runs/campaign/${FILES}lane-$1.lock fd
    if ! try_lock "$lock"; then
        echo "lane $1 is running already (kill -- -$(cat "$lock") stops it): not started again"
        return 0
    fi
    fd=$LOCK_FD
    # The lane and its trainings inherit the locked descriptor, so the lock lasts as long as any
    # of them runs (however they end); this shell lets go of its copy. Job control gives each
    # lane its own process group, so `kill -- -PID` stops a lane with its training.
    set -m
    lane "$1" > "runs/campaign/${FILES}lane-$1.log" 2>&1 &
    set +m
    echo "$!" > "$lock"
    echo "lane $1 (pid $!, stop it and its training with: kill -- -$!): runs/campaign/${FILES}lane-$1.log"
    exec {fd}>&-
}

held_by() {  # LOCK_FILE: ", lane N at it" while a lane holds the lock (the lane wrote its number into it)
    # read from /proc/locks, not by trying the lock: a status that held it for an instant could
    # make a lane looking at that moment pass its step by
    [ -f "$1" ] || return 0
    local inode
    inode=$(stat -c %i "$1")
    if [ -r /proc/locks ]; then
        awk -v inode="$inode" '$2 == "FLOCK" { n = split($6, id, ":"); if (id[n] == inode) found = 1 }
                               END { exit !found }' /proc/locks || return 0
    elif flock -n "$1" true; then
        return 0
    fi
    local lane
    lane=$(cat "$1" 2> /dev/null || true)
    if [ -n "$lane" ]; then echo ", lane $lane at it"; else echo ", a lane at it"; fi
}

status() {  # where the campaign stands: each dataset, each step, each lane
    local behaviour step algo data name options log out passes
    for behaviour in "${DATASETS[@]}"; do
        out=$(data_dir "$behaviour")
        if complete "$out"; then
            if [ "$CACHE_DATA" != true ] || cached "$out"; then
                echo "data $behaviour: complete"
            else
                echo "data $behaviour: complete, state cache $("$PYTHON" scripts/campaign_progress.py cache \
                     "$out")$(held_by "$(data_lock "$behaviour")")"
            fi
        elif [ -f "$out/manifest.json" ]; then
            echo "data $behaviour: $("$PYTHON" scripts/campaign_progress.py data "$out")$(held_by "$(data_lock "$behaviour")")"
        elif wanted "$behaviour"; then
            echo "data $behaviour: missing (the first lane free collects it)"
        else
            echo "data $behaviour: not needed (every model trained on it is shipped)"
        fi
    done
    for step in "${STEPS[@]}"; do
        read -r algo data name options <<< "$step"
        if [ -f "models/$algo/$TASK-$name/README.md" ]; then
            echo "$algo $TASK-$name: shipped (models/$algo/$TASK-$name)"
        elif finished "runs/$algo/$TASK-$name"; then
            echo "$algo $TASK-$name: trained, not shipped yet (runs/$algo/$TASK-$name)"
        else
            log=runs/$algo/$TASK-$name/log.csv
            [ -f "$log" ] || log=models/in-progress/$algo-$TASK-$name/log.csv
            if [ -f "$log" ] && [ "$(wc -l < "$log")" -gt 1 ]; then
                passes=1  # the step's --epochs (offline PPO's share of a pass), else one pass
                if [[ " $options " =~ \ --epochs\ ([^ ]+) ]]; then passes=${BASH_REMATCH[1]}; fi
                echo "$algo $TASK-$name: unfinished, $("$PYTHON" scripts/campaign_progress.py training \
                     "runs/$algo/$TASK-$name" "$(data_dir "$data")" --passes "$passes" --log "$log") ($log)$(held_by \
                     "$(step_lock "$algo" "$name")")"
            else
                echo "$algo $TASK-$name: not started"
            fi
        fi
    done
    local n
    for n in 1 2; do
        if [ -f "runs/campaign/${FILES}lane-$n.lock" ] && ! flock -n "runs/campaign/${FILES}lane-$n.lock" true; then
            echo "lane $n: running (runs/campaign/${FILES}lane-$n.log)"
        else
            echo "lane $n: not running"
        fi
    done
}

campaign_main() {  # [status | LANE...]: the script's command line
    if [ "${1:-}" = status ]; then
        status
        return 0
    fi
    local lane n
    for lane in "${@:-1 2}"; do
        for n in $lane; do
            case $n in
                1|2) ;;
                *) echo "usage: bash scripts/${CAMPAIGN}_campaign.sh [1] [2]   (the lanes to start; default both)" \
                        "| status" >&2; return 2 ;;
            esac
        done
    done
    for lane in "${@:-1 2}"; do
        for n in $lane; do start_lane "$n"; done
    done
}
