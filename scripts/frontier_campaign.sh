#!/usr/bin/env bash
# The solver-distillation campaign (a learned planner on the quality-vs-planning-time
# frontier): RAOr's own data, BC and OffRIPP on it (side by side, one core each; OffRIPP
# learns from RAOr's moves and the env's rewards, BC from RAOr's per-move scores), then
# offline expert-iteration rounds in which the learned planner drives and RAOr labels every
# visited state, BC on the growing dataset, each model checked on held-out instances (base
# seed 50, not the protocol's 0). One lane at idle priority; every step resumes where it
# stopped (datasets shard by shard, trainings from their newest checkpoint or the committed
# copy in models/in-progress/) and is skipped once done:
#
#     bash scripts/frontier_campaign.sh            # runs the lane in the background
#     bash scripts/frontier_campaign.sh status     # where each step stands
#     bash scripts/frontier_campaign.sh frontier   # the frontier with every planner, in the foreground
#     bash scripts/frontier_campaign.sh pick R     # round R's student from the snapshots so far (ends its training)
#     bash scripts/frontier_campaign.sh wide       # the wide-budget round (below), in the foreground
#     bash scripts/frontier_campaign.sh ship       # ship the best students as models/{bc,offripp}/light-raor
#     bash scripts/frontier_campaign.sh ship-waypoints   # the waypoint student as models/bc/light-raor-waypoints
#     bash scripts/frontier_campaign.sh ladder     # RAOr's data on 2,000 more instances (runs/data/light-raor-seed3)
#     tail -f runs/campaign/frontier.log
#
# Datasets are rebuilt byte for byte by the same commands (RAOr is seeded per episode and has
# no time limit). ROUNDS labelled rounds of ROUND_EPISODES episodes follow the first dataset.
# A round's student is its held-out pick among the training's snapshots (a labelled round's
# snapshots swing from beating RAOr(1) to failing episodes within 200 updates), copied to
# models/frontier/bc-roundR/ (committed: the next round's data name its weights, and the
# manifest records their SHA-256 and refuses others). Round r's behaviour and starting weights
# are round r-1's pick; round 1 was collected before picks existed, from round 0's final model.
set -euo pipefail
cd "$(dirname "$0")/.."
OFFRIPP=.venv/bin/offripp
PYTHON=.venv/bin/python
mkdir -p runs/campaign
SOLVER=${SOLVER:-raor:score_moves=true}
FIRST_EPISODES=${FIRST_EPISODES:-2000}
ROUNDS=${ROUNDS:-2}
ROUND_EPISODES=${ROUND_EPISODES:-1000}
EPOCHS=${EPOCHS:-3}
# Round 0 starts from random weights: from the shipped BC model (expert data) its NLL on RAOr's
# moves stayed at 2.83-2.88 for 100 updates, from random weights it fell to 2.67 in 55
INIT=${INIT:-}
HELDOUT_EPISODES=${HELDOUT_EPISODES:-20}
# BC imitates the solver's per-slot scores (soft targets; RAOr's single moves are too noisy a
# label: 12 seeds of RAOr(8) agree on the first move in 32% of states)
TEMPERATURE=${TEMPERATURE:-0.05}
# Weights kept every this many updates; the campaign picks the round-0 models among them on the
# held-out instances (one run's models differed by up to 2.4x in Tr(P) between checkpoints)
SNAPSHOT_EVERY=${SNAPSHOT_EVERY:-200}
# (round 0's pick is reported and guides RAOr in the held-out check; each labelled round's
# pick drives the next round and starts its training, see pick_round)
# Labelled rounds train with BC's offset penalty: without it, the first round's student drove
# its pointer scores into the 10 tanh clip and became uniform (docs/results.md, "Why the
# labelled round made the student worse"); round 0 keeps the plain loss it started with
ROUND_PENALTY=${ROUND_PENALTY:-1}
# Passes of a labelled round's training (round 1 trained with EPOCHS and was picked at update
# 400 of the 1,937 it ran; no snapshot of its second pass came near that one)
ROUND_EPOCHS=${ROUND_EPOCHS:-1}

# The wide-budget round: a labelled round at training budgets WIDE_BUDGETS (the other rounds use
# the paper's 6-8), driven by round 1's student, which beats RAOr(1) inside 6-8 and falls
# behind it outside (held out: 0.87x RAOr(1)'s Tr(P) at budget 7, 2.6x at 5); BC on rounds 0,
# 1 and it from round 1's student at a tenth of the learning rate (docs/bc-finetune.json: at
# the default rate every snapshot of a training on round 1 and this round alone collapsed),
# picked like the rounds into models/frontier/bc-wide1, and kept only if it beats round 1's
WIDE_BUDGETS=${WIDE_BUDGETS:-5 11}
WIDE_EPISODES=${WIDE_EPISODES:-600}
WIDE_SEED=4  # not a round's seed (1, 2) nor the 64-iteration collection's (3)
WIDE_SNAPSHOT_EVERY=${WIDE_SNAPSHOT_EVERY:-100}

# finished RUN_DIR, complete DATASET_DIR
source scripts/campaign_lib.sh

round_data_dir() { [ "$1" -eq 0 ] && echo runs/data/light-raor || echo "runs/data/light-raor-round$1"; }
run_dir() { [ "$1" -eq 0 ] && echo runs/bc/light-raor || echo "runs/bc/light-raor-round$1"; }
snapshots_eval_dir() { echo "runs/eval/heldout-snapshots-$1-$(basename "$2")"; }  # ALGO RUN: its snapshots, held out
pick_dir() { echo "models/frontier/bc-round$1"; }  # R: round R's student (its held-out pick)
behaviour_of() {  # R > 0: the student that drives round R's collection and starts its training
    [ "$1" -eq 1 ] && echo "$(run_dir 0)" || echo "$(pick_dir $(($1 - 1)))"
}
lane_running() { ! flock -n runs/campaign/frontier.lock true; }
hold_lane_lock() {  # a foreground step holds the lane's lock while it runs: the lane cannot start meanwhile
    exec {lock_fd}>>runs/campaign/frontier.lock
    if ! flock -n "$lock_fd"; then echo "the campaign lane is running: stop it first" >&2; exit 1; fi
}

collect_round() {  # R: round 0 is the solver's own data, round R > 0 is driven by round R-1's student (behaviour_of)
    local out
    out=$(round_data_dir "$1")
    # always through offripp collect: on a complete dataset it only verifies the shards and that
    # the behaviour's weights (round R-1's student) are the ones the data were collected with
    echo "$(date -u +%FT%TZ) collect round $1 into $out"
    if [ "$1" -eq 0 ]; then
        nice -n 19 "$OFFRIPP" collect --behaviour "$SOLVER" --preset paper --episodes "$FIRST_EPISODES" \
            --workers 2 --out "$out" --quiet
    else
        nice -n 19 "$OFFRIPP" collect --behaviour "bc:$(behaviour_of "$1")" --labeller "$SOLVER" --preset paper \
            --episodes "$ROUND_EPISODES" --seed "$1" --workers 2 --out "$out" --quiet
    fi
}

ladder_collect() {  # the dataset-size ladder's next rung: RAOr's own data on 2,000 fresh instances (seed 3)
    # (seeds 1 and 2 drew the labelled rounds' instances); with runs/data/light-raor, 4,000 episodes
    echo "$(date -u +%FT%TZ) collect the ladder's rung into runs/data/light-raor-seed3"
    nice -n 19 "$OFFRIPP" collect --behaviour "$SOLVER" --preset paper --episodes "${LADDER_EPISODES:-2000}" \
        --seed 3 --workers "${LADDER_WORKERS:-1}" --out runs/data/light-raor-seed3 --quiet
}

offripp_dir() { echo runs/offripp/light-raor; }

train_offripp() {  # OffRIPP (the paper preset) on the solver's own data: RAOr's moves and the env's rewards
    local run copy
    run=$(offripp_dir)
    finished "$run" && return 0
    copy=models/in-progress/offripp-$(basename "$run")
    echo "$(date -u +%FT%TZ) train $run on $(round_data_dir 0)"
    # the same command resumes an unfinished run (from RUN, or from the copy when RUN is gone)
    nice -n 19 "$OFFRIPP" train --algo offripp --dataset "$(round_data_dir 0)" --epochs "$EPOCHS" --threads 1 \
        --out "$run" --in-progress "$copy" --snapshot-every-steps "$SNAPSHOT_EVERY" --quiet
}

train_round() {  # R THREADS: BC on rounds 0..R (the solver's scores and labels), from round R-1's pick (round 0: INIT)
    local run datasets=() r init
    run=$(run_dir "$1")
    finished "$run" && return 0
    [ "$1" -gt 0 ] && picked "$1" && return 0  # the round's student is picked already
    for r in $(seq 0 "$1"); do datasets+=("$(round_data_dir "$r")"); done
    [ "$1" -eq 0 ] && init=$INIT || init=$(behaviour_of "$1")/model.pt
    local from=()
    [ -n "$init" ] && from=(--init-from "$init")
    local epochs=$EPOCHS
    [ "$1" -gt 0 ] && from+=(--offset-penalty "$ROUND_PENALTY") && epochs=$ROUND_EPOCHS
    local copy
    copy=models/in-progress/bc-$(basename "$run")
    echo "$(date -u +%FT%TZ) train $run on ${datasets[*]}"
    # the same command resumes an unfinished run (--init-from is not reloaded then)
    nice -n 19 "$OFFRIPP" train --algo bc --actions solver --score-temperature "$TEMPERATURE" \
        --dataset "${datasets[@]}" ${from[@]+"${from[@]}"} --epochs "$epochs" --threads "$2" --out "$run" \
        --in-progress "$copy" --snapshot-every-steps "$SNAPSHOT_EVERY" --quiet
}

heldout() {  # R: round R's model and RAOr(1) on held-out instances
    local out=runs/eval/heldout-$(basename "$(run_dir "$1")")
    [ -f "$out/summary.md" ] && return 0
    echo "$(date -u +%FT%TZ) held-out evaluation of $(run_dir "$1")"
    nice -n 19 "$OFFRIPP" evaluate --preset paper --episodes "$HELDOUT_EPISODES" --seed 50 \
        --methods "bc:$(run_dir "$1")" "raor:iterations=1" --workers 2 --no-pictures --quiet --out "$out"
}

heldout_snapshots() {  # ALGO RUN WORKERS: every snapshot of RUN and its final model (if finished), held out
    local out methods=() snapshot
    out=$(snapshots_eval_dir "$1" "$2")
    [ -f "$out/summary.md" ] && return 0
    # an unfinished run's model.pt is a resumable checkpoint, not a candidate
    finished "$2" && methods+=("$1:$2")
    for snapshot in "$2"/snapshots/step*.pt; do
        [ -e "$snapshot" ] && methods+=("$1:$snapshot")
    done
    if [ "${#methods[@]}" -eq 0 ]; then echo "no snapshots and no finished model in $2" >&2; return 1; fi
    echo "$(date -u +%FT%TZ) held-out evaluation of ${#methods[@]} models of $2"
    nice -n 19 "$OFFRIPP" evaluate --preset paper --episodes "$HELDOUT_EPISODES" --seed 50 \
        --methods "${methods[@]}" --workers "$3" --no-pictures --quiet --out "$out"
}

picked() { [ -f "$(pick_dir "$1")/pick.json" ]; }  # R: round R's student is picked (pick.json is written last)

pick_round() {  # R: round R's student, the held-out pick among its snapshots, into pick_dir R (kept once made)
    picked "$1" && return 0
    heldout_snapshots bc "$(run_dir "$1")" 2
    local best  # assigned apart from local, so that a failed pick stops the lane (set -e)
    best=$(selected bc "$(run_dir "$1")" --copy-to "$(pick_dir "$1")")
    echo "$(date -u +%FT%TZ) round $1 student: $best -> $(pick_dir "$1")"
}

selected() {  # ALGO RUN [--copy-to DIR]: the held-out pick among RUN's snapshots and final model (see best_method)
    "$PYTHON" scripts/best_method.py "$(snapshots_eval_dir "$1" "$2")/results.csv" \
        --reference runs/eval/heldout-$(basename "$(run_dir 0)")/results.csv --reference-method raor:iterations=1 \
        --prefix "$1:" "${@:3}"
}

heldout_guided() {  # RAOr guided by round 0's held-out pick, one and three proposals per decision
    local out=runs/eval/heldout-guided-light-raor best
    [ -f "$out/summary.md" ] && return 0
    best=$(selected bc "$(run_dir 0)")
    echo "$(date -u +%FT%TZ) held-out evaluation of guided:$best"
    nice -n 19 "$OFFRIPP" evaluate --preset paper --episodes "$HELDOUT_EPISODES" --seed 50 \
        --methods "guided:path=$best,moves=1" "guided:path=$best,moves=3" \
        --workers 1 --no-pictures --quiet --out "$out"
}

frontier_run() {  # offripp reproduce frontier with every planner in one sitting (resumable method by method)
    # One method at a time on one core at normal priority: run it when nothing else but idle-priority
    # work shares the machine (its times are the frontier's point). The RAOr students: round 0's
    # held-out pick and every picked labelled round, each also as the guide of guided rows.
    # Evaluations already in runs/frontier-raor/eval are reused, so a rerun adds new rows only.
    local best methods r picks
    picks=$(snapshots_eval_dir bc "$(run_dir 0)")/results.csv
    if lane_running; then
        echo "the campaign lane is running: its planning times would share the cores; stop it first" >&2
        exit 1
    fi
    if [ ! -f "$picks" ]; then
        echo "no held-out results of round 0's snapshots ($picks): run the lane's round 0 first" >&2
        exit 1
    fi
    best=$(selected bc "$(run_dir 0)")
    methods=("Greedy planning=greedy" "CAtNIPP expert (arg-max)=catnipp:expert"
             "CAtNIPP expert (TS)=catnipp:path=expert,mode=ts"
             "OffRIPP (expert data)=offripp:models/offripp/light-expert"
             "OffRIPP (greedy data)=offripp:models/offripp/light-greedy" "BC (expert data)=bc:models/bc/light-expert"
             "BC (RAOr data)=bc:$best"
             "RAOr guided by BC (RAOr data), 1 proposal=guided:path=$best,moves=1"
             "RAOr guided by BC (RAOr data), 3 proposals=guided:path=$best,moves=3")
    for r in $(seq 1 "$ROUNDS"); do  # each picked round's student, alone and as RAOr's guide
        if picked "$r"; then
            methods+=("BC (RAOr data, round $r)=bc:$(pick_dir "$r")"
                      "RAOr guided by BC (round $r), 3 proposals=guided:path=$(pick_dir "$r")/model.pt,moves=3")
        fi
    done
    if [ -f "$(wide_pick_dir)/pick.json" ]; then
        methods+=("BC (RAOr data, wide budgets)=bc:$(wide_pick_dir)")
    fi
    if [ -f models/frontier/bc-waypoint8/pick.json ]; then  # the waypoint student (docs/bc-waypoint8.json)
        methods+=("BC waypoints (RAOr data)=waypoint:models/frontier/bc-waypoint8")
        # the same network on onnxruntime (offripp export models/frontier/bc-waypoint8 --out .../model.onnx)
        if [ -f models/frontier/bc-waypoint8/model.onnx ]; then
            methods+=("BC waypoints (RAOr data), onnxruntime=waypoint:models/frontier/bc-waypoint8/model.onnx")
        fi
    fi
    echo "$(date -u +%FT%TZ) frontier of ${#methods[@]} planners and RAOr into runs/frontier-raor"
    "$OFFRIPP" reproduce frontier --methods "${methods[@]}" --out runs/frontier-raor
}

wide_data_dir() { echo runs/data/light-raor-wide-round1; }
wide_run_dir() { echo runs/bc/light-raor-wide1-lr1e5; }
wide_pick_dir() { echo models/frontier/bc-wide1; }

wide_round() {  # collect, train and pick the wide-budget round (each step resumes or is skipped once done)
    local run copy best
    # shellcheck disable=SC2086  # WIDE_BUDGETS is two numbers
    nice -n 19 "$OFFRIPP" collect --behaviour "bc:$(pick_dir 1)" --labeller "$SOLVER" --preset paper \
        --budget-range $WIDE_BUDGETS --episodes "$WIDE_EPISODES" --episodes-per-shard 50 --seed "$WIDE_SEED" \
        --workers 2 --out "$(wide_data_dir)" --quiet
    [ -f "$(wide_pick_dir)/pick.json" ] && return 0
    run=$(wide_run_dir)
    copy=models/in-progress/bc-$(basename "$run")
    if ! finished "$run"; then
        echo "$(date -u +%FT%TZ) train $run on $(round_data_dir 0) $(round_data_dir 1) $(wide_data_dir)"
        # two torch threads: pause idle-priority lanes meanwhile (scripts/table2_campaign.sh)
        nice -n 19 "$OFFRIPP" train --algo bc --config docs/bc-finetune.json --actions solver \
            --score-temperature "$TEMPERATURE" --dataset "$(round_data_dir 0)" "$(round_data_dir 1)" "$(wide_data_dir)" \
            --init-from "$(pick_dir 1)/model.pt" --offset-penalty "$ROUND_PENALTY" --epochs "$ROUND_EPOCHS" \
            --threads 2 --out "$run" --in-progress "$copy" --snapshot-every-steps "$WIDE_SNAPSHOT_EVERY" --quiet
    fi
    heldout_snapshots bc "$run" 2
    best=$(selected bc "$run" --copy-to "$(wide_pick_dir)" --must-beat "$(pick_dir 1)/pick.json")
    echo "$(date -u +%FT%TZ) wide-budget round done; the student it leaves: $best"
}

best_pick() {  # the picked BC student with the best held-out ratio to RAOr(1) (every pick is ranked on the same instances)
    "$PYTHON" - models/frontier/bc-round*/pick.json "$(wide_pick_dir)/pick.json" <<'PY'
import json, sys
from pathlib import Path
picks = [Path(p) for p in sys.argv[1:] if Path(p).is_file()]
print(min(picks, key=lambda p: json.loads(p.read_text())["ranking"][0]["ratio"]).parent)
PY
}

retrain_of() {  # PICK_DIR: the commands that remake a BC pick (round 1's training was stopped at update 1,937)
    case "$(basename "$1")" in
        bc-round1) echo "ROUNDS=1 ROUND_EPOCHS=3 bash scripts/frontier_campaign.sh   # stop it after update 1,900, then: bash scripts/frontier_campaign.sh pick 1" ;;
        bc-round*) echo "ROUNDS=${1##*bc-round} bash scripts/frontier_campaign.sh" ;;
        bc-waypoint8) echo "offripp train --algo bc --config docs/bc-waypoint8.json --dataset runs/data/light-raor --init-from models/frontier/bc-round0-final/model.pt --epochs 1 --threads 2 --out runs/bc/light-raor-waypoint8 --snapshot-every-steps 25   # then the held-out pick of docs/results.md" ;;
        *) echo "bash scripts/frontier_campaign.sh   # when the lane is done (... status): bash scripts/frontier_campaign.sh wide" ;;
    esac
}

ship_students() {  # BC's best pick and round 0's OffRIPP pick as shipped models with cards, one protocol evaluation
    local bc_pick offripp_pick=models/frontier/offripp-round0 eval=runs/eval/protocol-light-raor-shipped
    bc_pick=$(best_pick)
    [ -f "$offripp_pick/pick.json" ] || "$PYTHON" scripts/best_method.py "$(snapshots_eval_dir offripp "$(offripp_dir)")/results.csv" \
        --reference runs/eval/heldout-$(basename "$(run_dir 0)")/results.csv --reference-method raor:iterations=1 \
        --prefix offripp: --copy-to "$offripp_pick" > /dev/null
    mkdir -p models/bc/light-raor models/offripp/light-raor
    cp "$bc_pick/model.pt" models/bc/light-raor/model.pt
    cp "$offripp_pick/model.pt" models/offripp/light-raor/model.pt
    local evaluate=(evaluate --preset paper --methods bc:models/bc/light-raor offripp:models/offripp/light-raor
                    raor raor:iterations=1 catnipp:expert --workers 1 --no-pictures --out "$eval")
    # the evaluation is of these weights: a later, better pick is evaluated afresh
    local weights
    weights=$(sha256sum models/bc/light-raor/model.pt models/offripp/light-raor/model.pt | cut -d' ' -f1 | tr '\n' ' ')
    if [ ! -f "$eval/summary.md" ] || [ "$(cat "$eval/weights.sha256" 2>/dev/null)" != "$weights" ]; then
        rm -rf "$eval"
        "$OFFRIPP" "${evaluate[@]}" --quiet
        echo "$weights" > "$eval/weights.sha256"
    fi
    local shown="offripp ${evaluate[*]}"
    local rebuild="bash scripts/frontier_campaign.sh   # RAOr's data and the labelled rounds (docs/datasets.md)"
    "$OFFRIPP" compare "$eval" bc:models/bc/light-raor --against raor > "$eval/paired-bc-raor.md"
    "$OFFRIPP" compare "$eval" bc:models/bc/light-raor --against raor:iterations=1 > "$eval/paired-bc-raor1.md"
    "$OFFRIPP" compare "$eval" bc:models/bc/light-raor --against offripp:models/offripp/light-raor > "$eval/paired-bc-offripp.md"
    "$OFFRIPP" compare "$eval" offripp:models/offripp/light-raor --against raor > "$eval/paired-offripp-raor.md"
    # the cards' notes: the paired comparisons of that evaluation (offripp compare)
    { echo "Paired comparisons on the instances of the evaluation above (\`offripp compare $eval ...\`)."
      echo "Against the teacher:"; echo; cat "$eval/paired-bc-raor.md"; echo
      echo "Against RAOr's cheapest setting, the frontier's bar (docs/results.md):"; echo; cat "$eval/paired-bc-raor1.md"; echo
      echo "Against OffRIPP on RAOr's data:"; echo; cat "$eval/paired-bc-offripp.md"; } > "$eval/notes-bc.md"
    { echo "Paired comparison on the instances of the evaluation above (\`offripp compare $eval ...\`), against the teacher:"
      echo; cat "$eval/paired-offripp-raor.md"; echo
      echo "OffRIPP learns from RAOr's executed moves and the env's rewards only, BC from RAOr's per-move scores;"
      echo "BC's comparison with it: models/bc/light-raor/README.md."; } > "$eval/notes-offripp.md"
    "$PYTHON" scripts/model_card.py --pick "$bc_pick" --eval "$eval" --eval-command "$shown" \
        --method bc:models/bc/light-raor --compare "the teacher, RAOr (8 iterations)=raor" "RAOr (1 iteration)=raor:iterations=1" \
        "the shipped expert=catnipp:expert" "OffRIPP on RAOr's data=offripp:models/offripp/light-raor" \
        --rebuild "$rebuild" --retrain "$(retrain_of "$bc_pick")" \
        --hardware "2 torch threads of a 2-core AMD EPYC (AVX2), nice 19, beside idle-priority collections; torch 2.13.0 CPU" \
        --title "BC distilled from RAOr, light task" --notes "$eval/notes-bc.md" --out models/bc/light-raor
    "$PYTHON" scripts/model_card.py --pick "$offripp_pick" --eval "$eval" --eval-command "$shown" \
        --method offripp:models/offripp/light-raor --compare "the teacher, RAOr (8 iterations)=raor" \
        "RAOr (1 iteration)=raor:iterations=1" "BC distilled from RAOr=bc:models/bc/light-raor" \
        --rebuild "ROUNDS=0 bash scripts/frontier_campaign.sh   # RAOr's data, and this training on it (docs/datasets.md)" \
        --retrain "bash scripts/frontier_campaign.sh ship   # when the lane is done: the held-out pick ($offripp_pick) and this card" \
        --hardware "one core of a 2-core AMD EPYC (AVX2), 1 torch thread, nice 19, beside BC's training; torch 2.13.0 CPU" \
        --title "OffRIPP on RAOr's data, light task" --notes "$eval/notes-offripp.md" --out models/offripp/light-raor
    echo "$(date -u +%FT%TZ) shipped models/bc/light-raor ($bc_pick) and models/offripp/light-raor; paired: $eval/paired-*.md"
}

ship_waypoints() {  # the waypoint student as models/bc/light-raor-waypoints, in PyTorch and on onnxruntime
    local pick=models/frontier/bc-waypoint8 out=models/bc/light-raor-waypoints eval=runs/eval/protocol-light-raor-waypoints
    local method=waypoint:models/bc/light-raor-waypoints onnx=waypoint:models/bc/light-raor-waypoints/model.onnx
    mkdir -p "$out"
    cp "$pick/model.pt" "$out/model.pt"
    # the export plays the protocol's instance 0 with both networks: stop unless every decision agrees
    "$OFFRIPP" export "$out" --out "$out/model.onnx" --check | tail -n 1 | "$PYTHON" -c \
        'import json, sys; stats = json.loads(sys.stdin.read()); sys.exit(stats["different_actions"] != 0 and f"the ONNX export decides otherwise: {stats}")'
    local evaluate=(evaluate --preset paper --methods "$method" "$onnx" raor raor:iterations=1 bc:models/bc/light-raor
                    catnipp:expert --workers 1 --no-pictures --out "$eval")
    local weights
    weights=$(sha256sum "$out/model.pt" "$out/model.onnx" models/bc/light-raor/model.pt | cut -d' ' -f1 | tr '\n' ' ')
    if [ ! -f "$eval/summary.md" ] || [ "$(cat "$eval/weights.sha256" 2>/dev/null)" != "$weights" ]; then
        rm -rf "$eval"
        "$OFFRIPP" "${evaluate[@]}" --quiet
        echo "$weights" > "$eval/weights.sha256"
    fi
    "$OFFRIPP" compare "$eval" "$onnx" --against raor:iterations=1 > "$eval/paired-raor1.md"
    "$OFFRIPP" compare "$eval" "$onnx" --against raor > "$eval/paired-raor.md"
    "$OFFRIPP" compare "$eval" "$onnx" --against bc:models/bc/light-raor > "$eval/paired-bc.md"
    { echo "The same network in PyTorch (\`$method\`) and on onnxruntime (\`$onnx\`, \`model.onnx\`, written by"
      echo "\`offripp export $out --out $out/model.onnx\`) takes the same decisions (tested); only the planning time differs."
      echo; echo "The evaluation above ran one method at a time on one core, beside idle-priority jobs (the Table II"
      echo "campaign's lanes): its times compare within the run. The frontier in docs/results.md has them with nothing"
      echo "else running (RAOr(1) 0.35 / 0.50 / 0.74 s, this model on onnxruntime 0.20 / 0.23 / 0.28 s)."
      echo; echo "Paired comparisons on the instances of the evaluation above (\`offripp compare $eval ...\`)."
      echo "Against RAOr's cheapest setting, the distillation campaign's bar (docs/results.md):"; echo; cat "$eval/paired-raor1.md"; echo
      echo "Against the teacher:"; echo; cat "$eval/paired-raor.md"; echo
      echo "Against the next-move RAOr student:"; echo; cat "$eval/paired-bc.md"; } > "$eval/notes.md"
    "$PYTHON" scripts/model_card.py --pick "$pick" --eval "$eval" --eval-command "offripp ${evaluate[*]}" \
        --method "$method" --compare "this model on onnxruntime=$onnx" "the teacher, RAOr (8 iterations)=raor" \
        "RAOr (1 iteration)=raor:iterations=1" "the next-move RAOr student=bc:models/bc/light-raor" \
        "the shipped expert=catnipp:expert" \
        --rebuild "ROUNDS=0 bash scripts/frontier_campaign.sh   # RAOr's data (docs/datasets.md)" --retrain "$(retrain_of "$pick")" \
        --hardware "2 torch threads of a 2-core AMD EPYC (AVX2), the Table II lanes stopped; torch 2.13.0 CPU" \
        --title "BC distilled from RAOr with waypoint targets, light task" --notes "$eval/notes.md" --out "$out"
    echo "$(date -u +%FT%TZ) shipped $out ($pick); paired: $eval/paired-*.md"
}

lane() {
    local r
    for r in $(seq 0 "$ROUNDS"); do
        collect_round "$r"
        if [ "$r" -eq 0 ]; then
            # BC and OffRIPP side by side, one core each
            train_offripp > runs/campaign/train-offripp-light-raor.log 2>&1 &
            local offripp_pid=$!
            train_round 0 1
            heldout 0
            heldout_snapshots bc "$(run_dir 0)" 1
            echo "$(date -u +%FT%TZ) BC pick: $(selected bc "$(run_dir 0)")"
            heldout_guided
            if wait "$offripp_pid"; then  # a failed OffRIPP training stops only itself
                heldout_snapshots offripp "$(offripp_dir)" 2
                echo "$(date -u +%FT%TZ) OffRIPP pick: $(selected offripp "$(offripp_dir)")"
            else
                echo "$(date -u +%FT%TZ) OffRIPP training failed: runs/campaign/train-offripp-light-raor.log"
            fi
        else
            train_round "$r" 2
            pick_round "$r"
        fi
    done
    echo "$(date -u +%FT%TZ) done"
}

frontier_status() {  # where each round stands (not campaign_lib's status, which is Table I and II's)
    local r
    for r in $(seq 0 "$ROUNDS"); do
        if complete "$(round_data_dir "$r")"; then echo "round $r data: complete ($(round_data_dir "$r"))"
        elif [ -f "$(round_data_dir "$r")/manifest.json" ]; then
            echo "round $r data: $("$PYTHON" -c 'import json,sys; m=json.load(open(sys.argv[1])); print(sum(e["episodes"][1]-e["episodes"][0] for e in m["shards"].values()), "of", m["episodes"], "episodes")' "$(round_data_dir "$r")/manifest.json")"
        else echo "round $r data: not started"; fi
        if [ "$r" -gt 0 ] && picked "$r"; then
            echo "round $r model: picked ($(pick_dir "$r"): $("$PYTHON" -c 'import json,sys; print(json.load(open(sys.argv[1]))["source"])' "$(pick_dir "$r")/pick.json"))"
        elif finished "$(run_dir "$r")"; then echo "round $r model: trained ($(run_dir "$r"))"
        elif [ -f "$(run_dir "$r")/model.pt" ]; then echo "round $r model: training, checkpoint in $(run_dir "$r")"
        else echo "round $r model: not started"; fi
        if [ "$r" -eq 0 ]; then
            if finished "$(offripp_dir)"; then echo "round 0 OffRIPP: trained ($(offripp_dir))"
            elif [ -f "$(offripp_dir)/model.pt" ]; then echo "round 0 OffRIPP: training, checkpoint in $(offripp_dir)"
            else echo "round 0 OffRIPP: not started"; fi
        fi
        local out=runs/eval/heldout-$(basename "$(run_dir "$r")")
        [ "$r" -gt 0 ] && out=$(snapshots_eval_dir bc "$(run_dir "$r")")
        [ -f "$out/summary.md" ] && echo "round $r held-out: $out/summary.md"
    done
    if lane_running; then echo "lane: running"; else echo "lane: not running"; fi
}

case "${1:-start}" in
    status) frontier_status ;;
    frontier) frontier_run ;;
    pick)  # R: pick round R's student now, from the snapshots its training has written so far
        [ -n "${2:-}" ] && [ "$2" -gt 0 ] || { echo "usage: bash scripts/frontier_campaign.sh pick R (R >= 1)" >&2; exit 2; }
        hold_lane_lock
        pick_round "$2" ;;
    ship) hold_lane_lock; ship_students ;;  # its evaluation's planning times go into the cards: not beside the lane
    ship-waypoints) hold_lane_lock; ship_waypoints ;;
    ladder) hold_lane_lock; ladder_collect ;;  # resumable: the same command goes on shard by shard
    wide) hold_lane_lock; wide_round ;;
    start)
        exec {fd}>>runs/campaign/frontier.lock
        if ! flock -n "$fd"; then echo "the campaign is running already"; exit 0; fi
        set -m
        lane >> runs/campaign/frontier.log 2>&1 &
        set +m
        echo "campaign lane (pid $!, stop it with: kill -- -$!): runs/campaign/frontier.log"
        ;;
    *) echo "usage: bash scripts/frontier_campaign.sh [start|status|frontier|pick R|wide|ship|ship-waypoints|ladder]" >&2; exit 2 ;;
esac
