"""The ``offripp`` command line.

Sub-commands:
  evaluate   run methods on the seeded evaluation instances; write results.csv, summary.md, pictures
  replay     drive a route (JSON list of nodes) on an instance (JSON) and print Tr(P), RMSE, budget
  instance   write an evaluation instance as JSON (to replay routes or feed another implementation)
  collect    collect an offline dataset with any behaviour (crash-safe shards, resumable)
  dataset    info, validate, cache or export-minari an offline dataset
  train      train a policy: online PPO (resumable with --resume RUN) or offline from a dataset
  plot       learning curve of a training run
  q-check    does an OffRIPP run's Q propagate? Q(s, a) against the data's return-to-go
  reproduce  Tables I and II (datasets, offline training, one evaluation), planning time, dataset size; resumable
  sweep      OffRIPP threshold sweep: tau x rule on one dataset, one evaluation
  bench      speed benchmarks against straightforward reference implementations
  export     export a trained network to ONNX (runs without torch on onnxruntime)
  serve      HTTP planning service for robots (missions, tokens, SQLite log; docs/deploy.md)
  sim-robot  robot-in-the-loop simulation: unicycle, noisy odometry and readings; noise sweep
  ros-node   the online planner as a ROS 1 node (ros-sim-robot: the simulated robot as one)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Sequence

from offripp import __version__
from offripp.config import TASKS, ConfigBase
from offripp.parallel import tune_malloc

# The names of offripp.algos.ALGORITHMS, written out so that parsing the command line does not
# import torch (tests/test_registries.py checks that they agree).
OFFLINE_ALGORITHM_NAMES = ("offripp", "bc", "ppo-offline")


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate", help="evaluate planners on the seeded test instances (light or fruit3d task)",
        description="Run every method on the same seeded instances at each budget and write DIR/results.csv, "
                    "DIR/summary.md, DIR/config.json and pictures. --task light (default): start (0,0), "
                    "destination (1,1); reports mean ± std of final Tr(P), RMSE, success rate and planning "
                    "time, and, for a method with published per-instance results (catnipp:PATH arg-max or "
                    "trajectory sampling, raor), the paired comparison on the same instances (DIR/paired.csv). "
                    "--task fruit3d: the 3-D orchard from (0,0,0), no destination; reports the fruit "
                    "detection rate (over fruit voxels, and over the reference's N), success and planning "
                    "time, next to the published figures. Methods on fruit3d: greedy, random, "
                    "catnipp:PATH, offripp:RUN, bc:RUN (fruit3d networks) or module:Class.")
    p.add_argument("--task", choices=list(TASKS),
                   help="evaluation task (default: the --config file's, else light)")
    p.add_argument("--preset", default="quick",
                   help="named config preset for either task: quick (default, 4 instances) or paper (50 instances "
                        "at budgets 6 8 10); default methods greedy raor (light) or greedy random (fruit3d)")
    p.add_argument("--config", type=Path, help="EvalConfig JSON file (overrides --preset)")
    p.add_argument("--methods", nargs="+",
                   help="method specs, e.g. greedy raor raor:iterations=50 module:Class (fruit3d: greedy, "
                        "random, catnipp:PATH, offripp:RUN, bc:RUN, module:Class)")
    p.add_argument("--budgets", nargs="+", type=float, help="budgets (default 6 8 10)")
    p.add_argument("--episodes", type=int, help="instances per budget (quick: 4, paper: 50)")
    p.add_argument("--seed", type=int, help="base seed of the instances (default 0)")
    p.add_argument("--nodes", type=int, help="light: random PRM points per instance (default 400)")
    p.add_argument("--k", type=int, help="light: neighbour slots per node incl. itself (default 20)")
    p.add_argument("--field-order", choices=["interleaved", "blocked"],
                   help="light: draw order of the instances' fields from their seeds: interleaved (default: the "
                        "reference's own test instances, paired with its published per-instance results) or "
                        "blocked (the instances offripp used earlier)")
    p.add_argument("--layout", choices=["random", "grid"], help="fruit3d: tree layout of the worlds (default random)")
    p.add_argument("--lattice-size", type=int, metavar="N",
                   help="fruit3d: points per axis of the GP's high-information lattice, N^3 x 4 poses (default 50, "
                        "the reference's; the cost per step grows with N^3)")
    p.add_argument("--workers", type=int, help="local worker processes (0 = one per core, 1 = in-process)")
    p.add_argument("--ray", metavar="ADDRESS", help="run on a Ray cluster: 'auto', an address, or 'local'")
    p.add_argument("--gif", action="store_true", help="also save a GIF of the first episode per method and budget")
    p.add_argument("--no-pictures", action="store_true",
                   help="skip the PNG pictures (first episode per method and budget) and the quality-vs-time plot")
    p.add_argument("--out", type=Path, default=Path("runs/evaluate"), help="output folder (default runs/evaluate)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_evaluate)


# The env flags of each task: (flag, its argparse name, the field of the task's env config it
# sets). A command has the flags it defines; --budget-range belongs to both tasks.
_TASK_ENV_FLAGS: dict[str, tuple[tuple[str, str, str], ...]] = {
    "light": (("--nodes", "nodes", "num_nodes"), ("--k", "k", "k"), ("--field-order", "field_order", "field_order"),
              ("--budget-range", "budget_range", "budget_range")),
    "fruit3d": (("--layout", "layout", "layout"), ("--lattice-size", "lattice_size", "lattice_size"),
                ("--budget-range", "budget_range", "budget_range")),
}


def _with_env_flags(args: argparse.Namespace, config: ConfigBase) -> dict[str, ConfigBase]:
    """The change to ``config``'s env section (``env`` or ``fruit3d``) that the given env flags
    of its task make ({} when none is given); flags of another task are refused, since they
    would be silently ignored."""
    own = {flag for flag, _, _ in _TASK_ENV_FLAGS[config.task]}
    other = [flag for task, flags in _TASK_ENV_FLAGS.items() if task != config.task
             for flag, name, _ in flags if flag not in own and getattr(args, name, None) is not None]
    if other:
        raise ValueError(f"{', '.join(other)} {'does' if len(other) == 1 else 'do'} not apply to --task {config.task}")
    changes = {}
    for _, name, field in _TASK_ENV_FLAGS[config.task]:
        value = getattr(args, name, None)
        if value is not None:
            changes[field] = tuple(value) if isinstance(value, list) else value
    if not changes:
        return {}
    section = TASKS[config.task].section
    return {section: getattr(config, section).replace(**changes)}


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from offripp.config import EvalConfig, eval_preset
    from offripp.eval.runner import evaluate
    from offripp.eval.tables import summary_markdown

    if args.config:
        config = EvalConfig.load(args.config)
        if args.task is not None and args.task != config.task:
            raise ValueError(f"--task {args.task}, but {args.config} is a {config.task} evaluation")
    else:
        config = eval_preset(args.preset, args.task or "light")
    changes = {name: getattr(args, name) for name in ("methods", "budgets", "episodes", "seed", "workers")
               if getattr(args, name) is not None}
    changes.update(_with_env_flags(args, config))
    if args.gif:
        changes["gif"] = True
    if args.no_pictures:
        changes["pictures"] = False
    config = config.replace(**changes)
    rows = evaluate(config, out_dir=args.out, ray_address=args.ray, progress=not args.quiet)
    print(summary_markdown(rows, config))
    print(f"wrote {args.out / 'results.csv'}, {args.out / 'summary.md'}, {args.out / 'config.json'}"
          + (f", {args.out / 'paired.csv'}" if (args.out / "paired.csv").is_file() else "")
          + (f", {args.out / 'quality_vs_time.png'} and pictures in {args.out / 'pictures'}" if config.pictures else ""))
    return 0


def _add_replay(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay", help="replay a route on an instance",
        description="Drive a route (JSON list of node indices, start node 1 optional) on an instance "
                    "(JSON, see README) and print as JSON the Tr(P), RMSE and remaining budget before "
                    "the first move and after every move.")
    p.add_argument("--instance", type=Path, required=True, help="instance JSON file")
    p.add_argument("--route", type=Path, required=True, help="route JSON file: [1, 57, ..., 0]")
    p.add_argument("--k", type=int, default=20, help="neighbour slots per node incl. itself (default 20)")
    p.set_defaults(func=_cmd_replay)


def _cmd_replay(args: argparse.Namespace) -> int:
    from offripp.envs.light import Instance
    from offripp.envs.light.replay import load_route, replay_route

    records = replay_route(Instance.from_json(args.instance), load_route(args.route), k=args.k)
    print(json.dumps(records, indent=1))
    return 0


def _add_compare(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compare", help="paired comparison of methods on the same instances of one evaluation run",
        description="Pair each instance of METHOD in one evaluation run with the same instance (budget, episode) "
                    "of the --against methods (their mean per instance when several, e.g. the medium data's "
                    "checkpoints as one behaviour) and print, per budget, the mean of both (final Tr(P) on "
                    "the light task, the detection rate in % of N on fruit3d, or --metric), the mean "
                    "difference with its standard error, the instances won and the correlation. Also "
                    "writes the pairs as CSV with --csv.")
    p.add_argument("run", type=Path, help="an evaluation folder (with results.csv) or a results.csv")
    p.add_argument("method", help="the method spec as in results.csv, e.g. offripp:models/offripp/light-expert")
    p.add_argument("--against", nargs="+", required=True, metavar="SPEC",
                   help="the method(s) to pair with, as in results.csv")
    p.add_argument("--metric", choices=["cov_trace", "detection_rate", "detection_rate_reference"],
                   help="what to compare: cov_trace (final Tr(P), lower is better), detection_rate (%% of the "
                        "fruit voxels) or detection_rate_reference (%% of N, the paper's Table II; higher is "
                        "better); default: cov_trace on a light run, detection_rate_reference on a fruit3d run")
    p.add_argument("--csv", type=Path, help="also write every pair (one row per instance) to this CSV")
    p.set_defaults(func=_cmd_compare)


def _cmd_compare(args: argparse.Namespace) -> int:
    from offripp.config import ConfigError
    from offripp.eval.paired import PAIRED_METRICS, in_run_markdown, pair_in_run, summarise_pairs, write_paired_csv
    from offripp.eval.reproduce import PAPER_TABLES
    from offripp.eval.results import read_results_csv, rows_task

    path = args.run / "results.csv" if args.run.is_dir() else args.run
    if not path.is_file():
        raise ConfigError(f"{path} does not exist: give an evaluation folder or its results.csv")
    rows = read_results_csv(path)
    task = rows_task(rows)
    metric = PAIRED_METRICS[args.metric] if args.metric else PAPER_TABLES[task].paired_metric
    if task == "light" and metric.field != "cov_trace":
        raise ConfigError(f"{path} is a light-task run: it has no {metric.field} (compare cov_trace)")
    try:
        pairs = [dataclasses.replace(pair, ours=metric.scale * pair.ours, theirs=metric.scale * pair.theirs)
                 for pair in pair_in_run(rows, args.method, args.against, metric.field)]
    except ValueError as err:
        raise ConfigError(f"{path}: {err}") from None
    print("\n".join(in_run_markdown(summarise_pairs(pairs, metric.lower_is_better), args.against, metric)))
    if args.csv:
        write_paired_csv(pairs, args.csv)
        print(f"wrote {args.csv}")
    return 0


def _add_instance(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("instance", help="write an evaluation instance as JSON",
                       description="Write evaluation instance EPISODE (seeded as `evaluate` does) as JSON.")
    p.add_argument("--episode", type=int, default=0, help="instance index (default 0)")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("--budget", type=float, default=8.0, help="budget (default 8)")
    p.add_argument("--nodes", type=int, default=400, help="random PRM points (default 400)")
    p.add_argument("--field-order", choices=["interleaved", "blocked"], default="interleaved",
                   help="draw order of the field from the seed: interleaved (default, the reference's instance) "
                        "or blocked (offripp's earlier order); recorded in the file")
    p.add_argument("--out", type=Path, required=True, help="output JSON file")
    p.set_defaults(func=_cmd_instance)


def _cmd_instance(args: argparse.Namespace) -> int:
    from offripp.config import LightConfig
    from offripp.eval.runner import evaluation_instance

    instance = evaluation_instance(LightConfig(num_nodes=args.nodes, field_order=args.field_order), args.budget,
                                   args.episode, args.seed)
    instance.to_json(args.out)
    print(f"wrote {args.out} ({instance.num_nodes} nodes, budget {instance.budget:g})")
    return 0


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="speed benchmarks against reference implementations")
    bench = p.add_subparsers(dest="target", required=True, metavar="TARGET")
    env = bench.add_parser(
        "env", help="environment step and graph build vs. a refit-every-step reference",
        description="Replay the same greedy routes through offripp's environment and through a "
                    "straightforward reference (scikit-learn GP refit every step, Python Dijkstra), "
                    "side by side in one run; print speed-ups and the largest Tr(P) difference.")
    env.add_argument("--episodes", type=int, default=3, help="routes to replay (default 3)")
    env.add_argument("--budget", type=float, default=8.0, help="budget of the routes (default 8)")
    env.add_argument("--nodes", type=int, default=400, help="random PRM points (default 400)")
    env.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    env.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    env.set_defaults(func=_cmd_bench_env)
    raor = bench.add_parser(
        "raor", help="RAOr decisions/s per engine (reference, numpy, compiled) and its scoring rate",
        description="Plan the same evaluation instances with every RAOr engine, side by side in one run, on "
                    "one core: decisions per second, whether the routes are identical, and the route "
                    "scoring's GFLOP/s against the core's float64 matmul rate.")
    raor.add_argument("--episodes", type=int, default=4, help="instances to plan (default 4)")
    raor.add_argument("--budget", type=float, default=8.0, help="budget (default 8)")
    raor.add_argument("--nodes", type=int, default=400, help="random PRM points (default 400)")
    raor.add_argument("--iterations", type=int, default=8, help="RAOr iterations (default 8)")
    raor.add_argument("--seed", type=int, default=0, help="base seed of the instances (default 0)")
    raor.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    raor.set_defaults(func=_cmd_bench_raor)
    policy = bench.add_parser(
        "policy", help="CAtNIPP network: decisions/s at batch 1 vs lock-step batches, PPO transitions/s",
        description="Forward passes of the CAtNIPP network one environment at a time (the reference's way) "
                    "and in lock-step batches, side by side in one run, plus the transitions/s of a PPO update.")
    policy.add_argument("--nodes", type=int, default=400, help="random PRM points (default 400)")
    policy.add_argument("--batch", type=int, default=32, help="lock-step batch size (default 32)")
    policy.add_argument("--ppo-batch", type=int, default=256, help="transitions per PPO update (default 256)")
    policy.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    policy.add_argument("--device", default="cpu", help="torch device (default cpu; e.g. cuda)")
    policy.add_argument("--json", action="store_true", help="print one JSON object")
    policy.set_defaults(func=_cmd_bench_policy)
    coll = bench.add_parser(
        "collect", help="collection episodes/s vs a one-env-at-a-time loop, disk size, loading transitions/s",
        description="Collect the same episodes with offripp (sharded workers; lock-step batches for network "
                    "behaviours) and with a plain one-environment-at-a-time loop, side by side; report disk size "
                    "per episode and loading speed.")
    coll.add_argument("--episodes", type=int, default=40, help="greedy episodes (default 40)")
    coll.add_argument("--network-episodes", type=int, default=16, help="network-behaviour episodes (default 16)")
    coll.add_argument("--nodes", type=int, default=400)
    coll.add_argument("--workers", type=int, default=2)
    coll.add_argument("--checkpoint", help="CAtNIPP checkpoint for the network behaviour (default: random weights)")
    coll.add_argument("--json", action="store_true")
    coll.set_defaults(func=_cmd_bench_collect)
    train = bench.add_parser(
        "train", help="offline training transitions/s and GFLOP/s against the same core's matmul (roofline)",
        description="Collect a few episodes, then time the data pipeline (replay + whole-episode batches) and "
                    "the gradient steps of BC and OffRIPP (pre-training and policy phase) on them, packed (what "
                    "training runs) and side by side padded and fed one episode per batch; count each step's FLOPs "
                    "(FlopCounterMode) and report its GFLOP/s against a dense float32 matmul measured in the same "
                    "run (the roofline ratio); project one epoch over 18,500 episodes.")
    train.add_argument("--nodes", type=int, default=400, help="random PRM points (default 400)")
    train.add_argument("--episodes", type=int, default=12, help="episodes to collect and train on (default 12)")
    train.add_argument("--behaviour", default="greedy", help="behaviour that collects them (default greedy)")
    train.add_argument("--batch-transitions", type=int, default=256, help="decisions per batch (default 256)")
    train.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    train.add_argument("--device", default="cpu", help="torch device (default cpu; e.g. cuda)")
    train.add_argument("--repeats", type=int, default=1, help="timed passes, best taken (default 1)")
    train.add_argument("--clock", choices=["cpu", "wall"],
                       help="time in CPU seconds of this process (default with 1 thread on the CPU: rates of the "
                            "core while this process ran, on a machine shared with other work) or wall seconds")
    train.add_argument("--json", action="store_true", help="print one JSON object")
    train.set_defaults(func=_cmd_bench_train)
    fruit = bench.add_parser(
        "fruit3d", help="fruit3d env.step vs its first implementation; GP belief vs a scikit-learn refit",
        description="Play a greedy fruit3d episode, then replay its actions on the env's first implementation "
                    "(offripp.bench.reference_fruit3d) and on today's env, alternately, and print CPU ms per "
                    "env.step of both, the ratio and whether every output is bit-identical; then feed its "
                    "measurements step by step to offripp's incremental belief and to a scikit-learn GP refit on "
                    "all measurements and predicted on the whole pose lattice (the reference system's way), side "
                    "by side in one run; print ms per step, the speed-up and the largest relative difference of "
                    "the trace T.")
    fruit.add_argument("--lattice-size", type=int, default=50,
                       help="lattice points per axis (default 50 = the reference's 500,000-point lattice)")
    fruit.add_argument("--budget", type=float, default=10.0, help="episode budget (default 10)")
    fruit.add_argument("--seed", type=int, default=101, help="reset seed of the episode (default 101)")
    fruit.add_argument("--steps", type=int, default=12,
                       help="greedy steps to replay (default 12; 0 = the whole episode, ~40 at budget 10)")
    fruit.add_argument("--repeats", type=int, default=2, help="timed passes, best taken (default 2)")
    fruit.add_argument("--profile", action="store_true",
                       help="also profile env.step of both envs by part (camera, belief, graph, observation)")
    fruit.add_argument("--json", action="store_true", help="print one JSON object")
    fruit.set_defaults(func=_cmd_bench_fruit3d)
    fruit_data = bench.add_parser(
        "fruit3d-data", help="fruit3d training batches: env replay vs the state cache",
        description="Collect a few greedy fruit3d episodes, then time one pass of the training batches by "
                    "replaying the env from the stored seeds and from the state cache (offripp dataset cache), "
                    "side by side on one core; print both rates, the cache's size per state and the projection "
                    "to an 18,500-episode dataset.")
    fruit_data.add_argument("--episodes", type=int, default=8, help="greedy episodes (default 8)")
    fruit_data.add_argument("--lattice-size", type=int, default=50, help="lattice points per axis (default 50)")
    fruit_data.add_argument("--json", action="store_true", help="print one JSON object")
    fruit_data.set_defaults(func=_cmd_bench_fruit3d_data)
    from offripp.deploy.commands import add_bench_command  # argparse only; handlers import the rest

    add_bench_command(bench)


def _cmd_bench_fruit3d(args: argparse.Namespace) -> int:
    from offripp.bench.fruit3d_bench import format_fruit3d_bench, run_fruit3d_bench

    result = run_fruit3d_bench(lattice_size=args.lattice_size, budget=args.budget, seed=args.seed,
                               steps=args.steps or None, repeats=args.repeats, profile=args.profile)
    print(json.dumps(result) if args.json else format_fruit3d_bench(result))
    return 0


def _cmd_bench_fruit3d_data(args: argparse.Namespace) -> int:
    from offripp.bench.fruit3d_bench import format_fruit3d_data_bench, run_fruit3d_data_bench

    result = run_fruit3d_data_bench(episodes=args.episodes, lattice_size=args.lattice_size)
    print(json.dumps(result) if args.json else format_fruit3d_data_bench(result))
    return 0


def _cmd_bench_raor(args: argparse.Namespace) -> int:
    from offripp.bench.raor_bench import format_raor_bench, run_raor_bench

    result = run_raor_bench(episodes=args.episodes, budget=args.budget, num_nodes=args.nodes,
                            iterations=args.iterations, seed=args.seed)
    print(json.dumps(result) if args.json else format_raor_bench(result))
    return 0


def _cmd_bench_env(args: argparse.Namespace) -> int:
    from offripp.bench.env_bench import format_env_bench, run_env_bench

    result = run_env_bench(episodes=args.episodes, budget=args.budget, num_nodes=args.nodes, seed=args.seed)
    print(json.dumps(result) if args.json else format_env_bench(result))
    return 0


def _add_collect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "collect", help="collect an offline dataset",
        description="Collect episodes with a behaviour into DIR as crash-safe shards (see README, dataset "
                    "format). An interrupted collection (Ctrl-C, kill) resumed with the same command continues "
                    "and produces exactly the dataset an uninterrupted run would have.")
    p.add_argument("--task", choices=list(TASKS), help="task (default: the --config file's, else light)")
    p.add_argument("--behaviour", help="greedy | raor | catnipp:PATH | medium | expert | module:Class (default greedy); "
                                       "fruit3d: greedy | random | catnipp:PATH | medium | expert | module:Class (medium, "
                                       "expert: the shipped fruit3d PPO snapshots, sampling)")
    p.add_argument("--preset", default="quick", help="quick (default; light: 300 episodes, fruit3d: 100 episodes on "
                                                     "lattice 15) or paper (18,500 episodes; fruit3d: lattice 50)")
    p.add_argument("--config", type=Path, help="CollectConfig JSON file (overrides --preset)")
    p.add_argument("--episodes", type=int, help="number of episodes")
    p.add_argument("--seed", type=int, help="base seed (default 0)")
    p.add_argument("--budget-range", nargs=2, type=float, metavar=("LOW", "HIGH"), help="budget range (default 6 8)")
    p.add_argument("--nodes", type=int, help="random PRM points per episode (default 400)")
    p.add_argument("--k", type=int, help="neighbour slots incl. the node itself (default 20)")
    p.add_argument("--field-order", choices=["interleaved", "blocked"],
                   help="light: draw order of each episode's field from its seed: interleaved (default for a new "
                        "dataset, the reference's order) or blocked (offripp's earlier order: resumes or rebuilds "
                        "a dataset collected then; a folder is never continued in the other order)")
    p.add_argument("--lattice-size", type=int,
                   help="fruit3d: points per axis of the GP's high-information lattice (quick 15, paper 50)")
    p.add_argument("--layout", choices=["random", "grid"], help="fruit3d: tree layout of the worlds (default random)")
    p.add_argument("--episodes-per-shard", type=int, help="episodes per shard (default 100; quick 50)")
    p.add_argument("--labeller", metavar="SPEC",
                   help="light: a planner (e.g. raor) that labels every visited state with its own move and "
                        "per-slot route scores, stored beside the behaviour's (a DAgger round: the learned "
                        "planner drives, the solver labels; see docs/datasets.md)")
    p.add_argument("--labeller-drives", type=float, metavar="P",
                   help="probability per decision that the labeller's move is executed instead of the "
                        "behaviour's (default 0)")
    p.add_argument("--workers", type=int, help="local worker processes (0 = one per core, 1 = in-process)")
    p.add_argument("--ray", metavar="ADDRESS", help="run on a Ray cluster: 'auto', an address, or 'local'")
    p.add_argument("--out", type=Path, required=True, help="dataset folder")
    p.add_argument("--state-cache", action="store_true",
                   help="fruit3d: write each shard's state cache while collecting it (what `offripp dataset cache` "
                        "would build afterwards by replaying every episode; the dataset is the same)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_collect)


def _cmd_collect(args: argparse.Namespace) -> int:
    from offripp.config import CollectConfig, collect_preset
    from offripp.collect import collect

    if args.config:
        config = CollectConfig.load(args.config)
        if args.task is not None and args.task != config.task:
            raise ValueError(f"--task {args.task}, but {args.config} is a {config.task} collection")
    else:
        config = collect_preset(args.preset, args.task or "light")
    changes = {name: value for name, value in (("behaviour", args.behaviour), ("episodes", args.episodes),
                                               ("seed", args.seed), ("workers", args.workers),
                                               ("episodes_per_shard", args.episodes_per_shard),
                                               ("labeller", args.labeller), ("labeller_drives", args.labeller_drives))
               if value is not None}
    changes.update(_with_env_flags(args, config))
    config = config.replace(**changes)
    manifest = collect(config, args.out, ray_address=args.ray, progress=not args.quiet,
                       state_cache=args.state_cache)
    done = sum(e["episodes"][1] - e["episodes"][0] for e in manifest["shards"].values())
    print(f"{args.out}: {done} of {config.episodes} episodes in {len(manifest['shards'])} shards"
          + ("" if manifest["complete"] else " (incomplete: run the same command again to resume)"))
    return 0


def _add_dataset(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dataset", help="inspect, validate or export an offline dataset")
    verbs = p.add_subparsers(dest="verb", required=True, metavar="VERB")
    info = verbs.add_parser("info", help="counts, budgets, returns and the behaviour's performance")
    info.add_argument("directory", type=Path)
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(func=_cmd_dataset_info)
    validate = verbs.add_parser("validate", help="verify checksums and structure; non-zero exit on any problem")
    validate.add_argument("directory", type=Path)
    validate.add_argument("--replay", action="store_true",
                          help="also replay every episode and check it against the stored data (slow)")
    validate.set_defaults(func=_cmd_dataset_validate)
    cache = verbs.add_parser(
        "cache", help="write the state cache: ~10x faster training batches for ~5 kB per state on disk",
        description="Replay every episode once (with all of the replay's checks) and store the rebuilt GP and "
                    "budget features beside the dataset in DIR/cache/ (see offripp.data.cache). Training "
                    "iterators then read them instead of replaying; the batches are identical. Resumable: "
                    "shards already cached are kept.")
    cache.add_argument("directory", type=Path)
    cache.add_argument("--workers", type=int, default=1, help="local worker processes (0 = one per core, default 1)")
    cache.add_argument("--rebuild", action="store_true", help="rewrite existing shard caches too")
    cache.add_argument("--quiet", action="store_true", help="no progress bar")
    cache.set_defaults(func=_cmd_dataset_cache)
    plot = verbs.add_parser(
        "plot", help="a picture of the episodes: the behaviour's final trace and metric against the budget, "
                     "lengths and returns",
        description="Draw a dataset's episodes (complete or not; no replay): the final Tr(P) (fruit3d: the "
                    "trace) and the task's metric (light: RMSE; fruit3d: detection rate) against the budget "
                    "with the mean per budget bin and the episodes that did not terminate in red (light: missed the "
                    "destination; fruit3d: stopped at the decision cap), and "
                    "histograms of episode length and return.")
    plot.add_argument("directory", type=Path)
    plot.add_argument("--out", type=Path, help="PNG path (default: DIR/episodes.png)")
    plot.add_argument("--title", help="figure title (default: the folder and its behaviour)")
    plot.add_argument("--bins", type=int, default=8, help="budget bins for the mean line (default 8)")
    plot.set_defaults(func=_cmd_dataset_plot)
    export = verbs.add_parser("export-minari", help="write a Minari dataset (pip install 'offripp[minari]')")
    export.add_argument("directory", type=Path)
    export.add_argument("--id", required=True, help="Minari dataset id, e.g. offripp/light-expert-v0")
    export.add_argument("--root", type=Path, help="Minari datasets folder (default: MINARI_DATASETS_PATH or ~/.minari)")
    export.set_defaults(func=_cmd_dataset_export)


def _cmd_dataset_info(args: argparse.Namespace) -> int:
    from offripp.data.reader import dataset_info, format_dataset_info

    info = dataset_info(args.directory)
    print(json.dumps(info) if args.json else format_dataset_info(info))
    return 0


def _cmd_dataset_plot(args: argparse.Namespace) -> int:
    from offripp.data.codecs import codec
    from offripp.data.reader import episode_columns
    from offripp.eval.plots import plot_dataset

    if args.bins < 1:
        raise ValueError("--bins must be >= 1")
    data, columns = episode_columns(args.directory)
    labels = codec(data.task)
    title = args.title or f"{args.directory} ({data.behaviour}, {len(columns['budget'])} episodes)"
    out = plot_dataset(columns, args.out or args.directory / "episodes.png", metric=labels.metric,
                       metric_axis=labels.metric_axis, trace_label=labels.trace_label,
                       unfinished_label=labels.unfinished_label, title=title, bins=args.bins)
    print(f"wrote {out}")
    return 0


def _cmd_dataset_validate(args: argparse.Namespace) -> int:
    from offripp.data.reader import validate_dataset

    problems = validate_dataset(args.directory, replay=args.replay)
    for problem in problems:
        print(f"offripp: {problem}", file=sys.stderr)
    if problems:
        return 1
    print(f"{args.directory}: valid")
    return 0


def _cmd_dataset_cache(args: argparse.Namespace) -> int:
    from offripp.data.codecs import build_cache
    from offripp.data.reader import OfflineDataset

    result = build_cache(OfflineDataset(args.directory), workers=args.workers, rebuild=args.rebuild,
                         progress=not args.quiet)
    print(f"{args.directory}: cached {result['shards']} shard(s) now ({result['states']} states); "
          f"cache size {result['bytes'] / 1e9:.2f} GB")
    return 0


def _cmd_dataset_export(args: argparse.Namespace) -> int:
    from offripp.data.minari_export import export_minari

    path = export_minari(args.directory, dataset_id=args.id, minari_root=args.root)
    print(f"wrote Minari dataset {args.id} to {path}")
    return 0


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", help="train a policy online (ppo) or from a dataset (offripp, bc, ppo-offline)",
        description="Train a policy. --algo ppo: online PPO of the CAtNIPP network (preset 'fast' = the default, "
                    "'reference' = the CAtNIPP recipe, 'quick' = a small smoke-test run; --task fruit3d: the 3-D "
                    "fruit task's network, presets 'fruit3d' = the reference recipe (default) and 'fruit3d-quick'); "
                    "RUN gets config.json, log.csv, last.pt "
                    "(full state after every round) and snapshots/ep*.pt, and a killed run continues exactly with "
                    "--resume RUN. --algo offripp | bc | ppo-offline --dataset DIR: offline training from a "
                    "collected dataset; RUN gets config.json, log.csv and model.pt.")
    p.add_argument("--algo", default="ppo", choices=["ppo", *OFFLINE_ALGORITHM_NAMES],
                   help="training algorithm (default ppo)")
    p.add_argument("--task", choices=list(TASKS),
                   help="ppo: the task (default: the preset's or --config's; light for the default preset); "
                        "must match the preset, the config file or the resumed run. Offline algorithms: the "
                        "dataset's task (from its manifest); if given, must match it")
    p.add_argument("--dataset", type=Path, nargs="+",
                   help="dataset folder (offline algorithms); several folders of one task and env settings train "
                        "together, their shards shuffled as one dataset (e.g. solver data and its DAgger rounds)")
    p.add_argument("--preset", help="config preset. ppo: fast (default; 2 epochs of 256-transition minibatches, "
                                    "GAE 0.95: more policy per CPU hour), reference (the CAtNIPP recipe) or quick; "
                                    "ppo --task fruit3d: fruit3d (default; the reference recipe, lattice 50, budgets "
                                    "7-9) or fruit3d-quick (lattice 10, budgets 2-3: minutes on one core); "
                                    "offripp and bc: paper (default) or quick (datasets of a few hundred episodes); "
                                    "ppo-offline: the PPO presets (default reference; fruit3d datasets: fruit3d)")
    p.add_argument("--config", type=Path, help="config JSON file of the algorithm (PPOConfig, OffRIPPConfig, BCConfig)")
    p.add_argument("--episodes", type=int, help="total training episodes (ppo)")
    p.add_argument("--epochs", type=float, help="passes over the dataset (offline algorithms; default 1)")
    p.add_argument("--threshold", "--tau", dest="threshold", type=float,
                   help="OffRIPP threshold tau of Eq. 5, in (0, 1) (--tau: its former name)")
    p.add_argument("--threshold-rule", choices=["absolute", "relative"], help="OffRIPP threshold rule")
    p.add_argument("--actions", choices=["action", "solver"],
                   help="BC: imitate the executed moves (action, default) or a labeller's where the data has "
                        "them (solver: the solver_action of labelled collections)")
    p.add_argument("--score-temperature", type=float, metavar="T",
                   help="BC: imitate the solver's per-slot scores where the data has them (soft targets "
                        "exp(-(q / q_min - 1) / T); e.g. 0.05: a move whose best route leaves 5%% more Tr(P) "
                        "gets e^-1 of the best move's weight)")
    p.add_argument("--offset-penalty", type=float, metavar="W",
                   help="BC: weight of a penalty on each decision's mean pointer score before the tanh clip "
                        "(default 0: none); keeps the policy out of the clip's flat part, where it is uniform "
                        "and stops learning (the log's saturated column), e.g. 1.0 for labelled rounds")
    p.add_argument("--weight-average", type=float, metavar="D",
                   help="BC: the model is an exponential moving average of the trained weights with decay D "
                        "(default 0: none), updated after every step; snapshots and the final model hold it. "
                        "Steadier models against noisy targets, e.g. 0.99 (about 100 updates of memory)")
    p.add_argument("--seed", type=int, help="training seed")
    p.add_argument("--threads", type=int, help="torch threads (1 is fastest on a shared machine)")
    p.add_argument("--out", type=Path, help="run folder for a new run")
    p.add_argument("--overwrite", action="store_true",
                   help="offline algorithms: replace the finished model in --out RUN (refused without it)")
    p.add_argument("--resume", type=Path, metavar="RUN",
                   help="continue the run in RUN where its last checkpoint stood (ppo, or an offline run: its "
                        "algorithm, config and dataset path come from RUN/model.pt; --dataset DIR if it moved)")
    p.add_argument("--checkpoint-every", type=float, metavar="MINUTES", default=10.0,
                   help="offline algorithms: write a resumable checkpoint at least this often (default 10); "
                        "running the same command again on an unfinished RUN continues it exactly")
    p.add_argument("--checkpoint-every-steps", type=int, metavar="N",
                   help="offline algorithms: also checkpoint after every N updates")
    p.add_argument("--snapshot-every-steps", type=int, metavar="N",
                   help="offline algorithms: keep the weights after every N updates as RUN/snapshots/stepNNNNNNN.pt "
                        "(to pick one on held-out instances: bc:RUN/snapshots/step0000800.pt); give it again "
                        "with --resume")
    p.add_argument("--in-progress", type=Path, metavar="DIR",
                   help="offline algorithms: also copy every checkpoint (with config and log) to DIR, e.g. "
                        "models/in-progress/NAME, to commit; resumes from it when RUN is gone; removed at the end")
    p.add_argument("--micro-batch-transitions", type=int, default=1, metavar="N",
                   help="offline OffRIPP and BC: accumulate each update's gradient over micro-batches of whole "
                        "episodes of about N decisions (default 1: one episode each, fastest on CPUs; 0: the whole "
                        "batch at once); the gradient is the same up to float32 rounding")
    p.add_argument("--tensorboard", action="store_true",
                   help="offline algorithms: also log to RUN/tensorboard (needs the tensorboard package)")
    p.add_argument("--init-from", metavar="CHECKPOINT",
                   help="ppo or bc, new run: start from this checkpoint's weights (fine-tuning; optimizer and "
                        "schedule start afresh), e.g. models/light/catnipp-expert.pt or models/bc/light-expert/model.pt")
    p.add_argument("--max-rounds", type=int, help="stop after this many rounds (ppo; resume later)")
    p.add_argument("--workers", type=int, default=1,
                   help="ppo: worker processes playing each round's rollouts (0 = one per core; default 1 = "
                        "in this process, lock-step); the episodes do not depend on it")
    p.add_argument("--ray", metavar="ADDRESS", help="ppo: play the rollouts as Ray tasks ('auto', an address or 'local')")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)


def _cmd_train(args: argparse.Namespace) -> int:
    resumed = _offline_checkpoint(args.resume, args.in_progress) if args.resume else None
    if args.algo == "ppo" and resumed is None:
        if args.snapshot_every_steps is not None:
            raise ValueError("--snapshot-every-steps is an option of the offline algorithms; online PPO keeps "
                             "its snapshots by PPOConfig.snapshot_every (episodes)")
        return _train_online_ppo(args)
    from offripp.algos import ALGORITHMS, OFFLINE_ALGOS, algorithm, offline_config, train_offline
    from offripp.algos.trainer import FitOptions
    from offripp.data.reader import OfflineDataset

    if resumed is not None:  # an offline run: everything but speed settings comes from its checkpoint
        if resumed.get("algo") not in OFFLINE_ALGOS:
            raise ValueError(f"{args.resume}/model.pt is not an offline training checkpoint")
        if args.algo != "ppo" and args.algo != resumed["algo"]:
            raise ValueError(f"--algo {args.algo}, but {args.resume} is a {resumed['algo']} run")
        args.algo, args.out = resumed["algo"], args.resume
        recorded = resumed.get("dataset", {})
        args.dataset = args.dataset or [Path(p) for p in recorded.get("paths", [recorded.get("path", "")])]
    if args.dataset is None or args.out is None:
        raise ValueError(f"--algo {args.algo} needs --dataset DIR and --out RUN")
    datasets = [OfflineDataset(path) for path in args.dataset]
    dataset = datasets[0]
    if args.task is not None and args.task != dataset.task:
        raise ValueError(f"--task {args.task}, but {args.dataset[0]} is a {dataset.task} dataset")
    common = {name: value for name, value in (("seed", args.seed), ("threads", args.threads)) if value is not None}
    config = offline_config(args.algo, args.preset, args.config, task=dataset.task)
    if resumed is not None:
        config = type(config).from_dict(resumed["config"])
    elif args.config is None:  # a preset trains on the dataset's task; a config file must name it (checked)
        common["task"] = dataset.task
    spec = algorithm(args.algo)
    # --epochs is every offline algorithm's passes over the data (offline PPO's outside its
    # config, below); the other config flags belong to some algorithms only
    foreign = sorted({name for other in ALGORITHMS.values() for name in other.train_flags}
                     - {"epochs", *spec.train_flags})
    given = [name for name in foreign if getattr(args, name) is not None]
    if given:
        owners = [name for name, other in ALGORITHMS.items() if given[0] in other.train_flags]
        raise ValueError(f"--{given[0].replace('_', '-')} is an option of --algo {' / '.join(owners)}, "
                         f"not of --algo {args.algo}")
    common.update({name: getattr(args, name) for name in spec.train_flags if getattr(args, name) is not None})
    options = FitOptions(checkpoint_every_s=60.0 * args.checkpoint_every,
                         checkpoint_every_steps=args.checkpoint_every_steps,
                         snapshot_every_steps=args.snapshot_every_steps, progress=not args.quiet,
                         overwrite=args.overwrite, in_progress_dir=args.in_progress, tensorboard=args.tensorboard,
                         micro_batch_transitions=args.micro_batch_transitions or None)
    # offline PPO's passes over the data (its config's epochs are PPO epochs per batch)
    passes = float(resumed["passes"]) if resumed is not None and "passes" in resumed else (args.epochs or 1.0)
    path = train_offline(args.algo, datasets if len(datasets) > 1 else dataset, args.out, config.replace(**common),
                         ppo_passes=passes if spec.passes_outside_config else 1.0, options=options)
    if int(os.environ.get("RANK", "0")) == 0:  # one line per run, also under torchrun
        print(f"model: {path}")
    return 0


def _offline_checkpoint(run: Path, in_progress: Path | None) -> dict | None:
    """The checkpoint of the offline training in ``run`` (or, if ``run`` is gone, in its
    in-progress copy), or None when ``run`` is no offline training (an online PPO run)."""
    from offripp.nets.checkpoint import load_checkpoint

    for folder in (run, in_progress):
        if folder is not None and (folder / "model.pt").is_file():
            payload = load_checkpoint(folder / "model.pt")
            return payload if payload.get("algo") not in (None, "ppo") else None
    return None


def _train_online_ppo(args: argparse.Namespace) -> int:
    from offripp.algos.ppo import DEFAULT_PPO_PRESETS, PPOConfig, ppo_preset, train_ppo

    if args.resume:
        if args.init_from:
            raise ValueError("--init-from starts a new run; a resumed run keeps its own weights")
        saved = args.resume / "config.json"
        run_task = PPOConfig.load(saved).task if args.task and saved.exists() else args.task
        if run_task != args.task:
            raise ValueError(f"--task {args.task}, but {args.resume} is a run of task {run_task}")
        last = train_ppo(PPOConfig(), args.resume, resume=True, progress=not args.quiet, max_rounds=args.max_rounds,
                         workers=args.workers, ray_address=args.ray)
    else:
        if args.out is None:
            raise ValueError("give --out RUN for a new run (or --resume RUN to continue one)")
        preset = args.preset or DEFAULT_PPO_PRESETS[args.task or "light"]
        config = PPOConfig.load(args.config) if args.config else ppo_preset(preset)
        if args.task and config.task != args.task:
            source = str(args.config) if args.config else f"preset {preset!r}"
            raise ValueError(f"--task {args.task}, but {source} is for task {config.task}")
        changes = {name: value for name, value in (("total_episodes", args.episodes), ("seed", args.seed),
                                                   ("threads", args.threads), ("init_from", args.init_from))
                   if value is not None}
        config = config.replace(**changes)
        last = train_ppo(config, args.out, progress=not args.quiet, max_rounds=args.max_rounds,
                         workers=args.workers, ray_address=args.ray)
    print(f"checkpoint: {last}")
    return 0


def _add_plot(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="learning curve of a training run, or several runs compared",
                       description="One RUN: draw RUN/learning_curve.png from RUN/log.csv (final Tr(P), return, "
                                   "losses). Several PPO runs: draw their final Tr(P) against training episodes "
                                   "and against wall-clock hours side by side (default FIRST_RUN/comparison.png).")
    p.add_argument("run", type=Path, nargs="+", help="training run folder(s)")
    p.add_argument("--label", nargs="+", help="legend labels of the runs (default: the folder names)")
    p.add_argument("--out", type=Path, help="PNG path")
    p.set_defaults(func=_cmd_plot)


def _add_q_check(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("q-check", help="an OffRIPP run's Q against the dataset's return-to-go, along the episode",
                       description="Replay EPISODES episodes of DATASET through the OffRIPP network of RUN and compare "
                                   "Q(s_t, a_t) of the logged action with the return still to come (x the run's "
                                   "reward_scale) at the first decision, 25%%, 50%%, 75%% of the way and the last "
                                   "decision: mean Q, mean return-to-go, their difference and their correlation. "
                                   "Q that tracks the return at the end but not at the start has not propagated.")
    p.add_argument("run", type=Path, help="OffRIPP run folder (or its model.pt)")
    p.add_argument("--dataset", type=Path, required=True, help="dataset folder (usually the training data)")
    p.add_argument("--episodes", type=int, default=100, help="episodes to check (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the episode order (default 0)")
    p.add_argument("--out", type=Path, help="also write the table as CSV")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1: on a machine busy with trainings more threads mostly wait)")
    p.set_defaults(func=_cmd_q_check)


def _cmd_q_check(args: argparse.Namespace) -> int:
    from offripp.eval.qcheck import format_q_propagation, q_propagation, write_q_propagation_csv

    if args.episodes < 1 or args.threads < 1:
        raise ValueError("--episodes and --threads must be >= 1")
    rows = q_propagation(args.run, args.dataset, episodes=args.episodes, seed=args.seed, threads=args.threads)
    print(format_q_propagation(rows))
    if args.out:
        print(f"wrote {write_q_propagation_csv(rows, args.out)}")
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from offripp.eval.plots import plot_learning_curve, plot_run_comparison

    for run in args.run:
        if not (run / "log.csv").exists():
            raise ValueError(f"{run}: no log.csv (is this a training run folder?)")
    if len(args.run) == 1:
        out = plot_learning_curve(args.run[0] / "log.csv", args.out or args.run[0] / "learning_curve.png",
                                  title=str(args.run[0]))
    else:
        labels = args.label or [run.name for run in args.run]
        if len(labels) != len(args.run):
            raise ValueError(f"{len(labels)} label(s) for {len(args.run)} runs")
        out = plot_run_comparison({label: run / "log.csv" for label, run in zip(labels, args.run)},
                                  args.out or args.run[0] / "comparison.png")
    print(f"wrote {out}")
    return 0


def _cmd_bench_train(args: argparse.Namespace) -> int:
    from offripp.bench.train_bench import format_train_bench, run_train_bench

    result = run_train_bench(num_nodes=args.nodes, episodes=args.episodes, batch_transitions=args.batch_transitions,
                             behaviour=args.behaviour, threads=args.threads, device=args.device,
                             repeats=args.repeats, clock=args.clock)
    print(json.dumps(result) if args.json else format_train_bench(result))
    return 0


def _cmd_bench_policy(args: argparse.Namespace) -> int:
    from offripp.bench.policy_bench import format_policy_bench, run_policy_bench

    result = run_policy_bench(num_nodes=args.nodes, batch=args.batch, ppo_batch=args.ppo_batch,
                              threads=args.threads, device=args.device)
    print(json.dumps(result) if args.json else format_policy_bench(result))
    return 0


def _add_reproduce(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="reproduce Tables I and II, the planning-time comparison and the dataset-size study")
    what = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    for name, task, help_text, description in (
            ("table1", "light", "datasets -> OffRIPP, BC, offline PPO -> one evaluation with greedy and RAOr",
             "Collect (or reuse) a dataset per behaviour, train OffRIPP, BC and offline PPO on each, evaluate all "
             "of them, the behaviours, greedy planning and RAOr on the same instances, and write DIR/table1.md "
             "and DIR/table1.csv (final Tr(P)), DIR/table1.png (our cells beside the paper's) and DIR/paired.md (each "
             "learned row against its behaviour and the other learned rows, instance by instance). A killed run "
             "continues where it stopped."),
            ("table2", "fruit3d", "the same on the 3D fruit task: detection rates of OffRIPP, BC, offline PPO",
             "Table II: collect (or reuse) a fruit3d dataset per behaviour (expert, medium: the shipped fruit3d "
             "PPO snapshots, sampling; greedy planning), train OffRIPP, BC and offline PPO on each, evaluate them "
             "and the behaviours on the same instances, and write DIR/table2.md and DIR/table2.csv (detection "
             "rate in % of the fruit voxels and in % of N) and DIR/table2.png. A killed run continues where it stopped.")):
        table = what.add_parser(name, help=help_text, description=description)
        table.add_argument("--preset", default="quick", help="quick (default, 2 CPU cores) or paper")
        table.add_argument("--config", type=Path, help="ReproduceConfig JSON file (overrides --preset)")
        table.add_argument("--behaviours", nargs="+", help="datasets to use (default: the preset's)")
        table.add_argument("--algos", nargs="+", choices=list(OFFLINE_ALGORITHM_NAMES),
                           help="offline algorithms to train (default: all three)")
        table.add_argument("--seeds", nargs="+", type=int,
                           help="training seeds of the learned rows: one model per seed, cells pool them and show "
                                "the range of the per-seed means (default: the config's seed)")
        table.add_argument("--out", type=Path, default=Path(f"runs/{name}"), help=f"output folder (default runs/{name})")
        table.add_argument("--in-progress", type=Path, metavar="DIR",
                           help="also copy every unfinished training's newest checkpoint to DIR/DATASET-RUN (e.g. "
                                "models/in-progress/table1, to commit); a run whose folder under --out is gone "
                                "resumes from it; each copy is removed when its run finishes")
        table.add_argument("--models", type=Path, metavar="DIR",
                           help="collect and train nothing: the learned rows are the finished models in "
                                "DIR/<algo>/<task>-<dataset> (e.g. --models models: the shipped ones, "
                                "models/offripp/light-expert), evaluated with the behaviours and solvers in one "
                                "evaluation run; a missing model leaves its cells empty")
        table.add_argument("--raor-extra", nargs="+", metavar="SPEC", default=[],
                           help="further RAOr settings as rows of their own (e.g. raor:iterations=16)")
        table.add_argument("--workers", type=int, help="worker processes (default: the config's; 0 = one per core)")
        table.add_argument("--quiet", action="store_true", help="no progress bars")
        table.set_defaults(func=_cmd_reproduce_table, task=task)
    timing = what.add_parser(
        "planning-time", help="planning time per trajectory of OffRIPP, BC and RAOr in one run",
        description="Evaluate the given trained runs and RAOr on the same instances in one process and report "
                    "the total planning time per trajectory (paper: OffRIPP 0.64 s, BC 0.62 s, RAOr 6.11 s).")
    timing.add_argument("--offripp", type=Path, required=True, help="OffRIPP run folder")
    timing.add_argument("--bc", type=Path, required=True, help="BC run folder")
    timing.add_argument("--raor", default="raor", help="RAOr method spec (default raor)")
    timing.add_argument("--budget", type=float, default=8.0)
    timing.add_argument("--episodes", type=int, default=10)
    timing.add_argument("--nodes", type=int, default=400)
    timing.add_argument("--out", type=Path, default=Path("runs/planning-time"))
    timing.add_argument("--quiet", action="store_true")
    timing.set_defaults(func=_cmd_reproduce_planning_time)
    frontier = what.add_parser(
        "frontier", help="final Tr(P) against planning time: RAOr at several iteration counts and the other methods",
        description="Evaluate every method and RAOr at each --raor-iterations on the same instances, one at a time "
                    "on one core, and write DIR/frontier.md (with RAOr's Tr(P) at each method's planning time and "
                    "the fewest iterations at which RAOr is at least as good), frontier.csv and frontier.png. "
                    "Resumable method by method.")
    frontier.add_argument("--methods", nargs="+", metavar="LABEL=SPEC",
                          default=["Greedy planning=greedy", "CAtNIPP expert (arg-max)=catnipp:expert",
                                   "CAtNIPP expert (TS)=catnipp:path=expert,mode=ts"],
                          help="labelled method specs (default: greedy planning, the shipped expert arg-max and "
                               "with trajectory sampling); add e.g. OffRIPP=offripp:RUN BC=bc:RUN")
    frontier.add_argument("--raor-iterations", nargs="+", type=int, default=[1, 2, 4, 8, 16, 32])
    frontier.add_argument("--budgets", nargs="+", type=float, default=[6.0, 8.0, 10.0])
    frontier.add_argument("--episodes", type=int, default=50, help="instances per budget (default 50)")
    frontier.add_argument("--nodes", type=int, default=400)
    frontier.add_argument("--out", type=Path, default=Path("runs/frontier"))
    frontier.add_argument("--quiet", action="store_true")
    frontier.set_defaults(func=_cmd_reproduce_frontier)
    size = what.add_parser(
        "datasize", help="OffRIPP Tr(P) against the number of training episodes, RAOr as a line (PNG)",
        description="Train OffRIPP on the first N episodes of DATASET for every N, evaluate at one budget "
                    "with RAOr, and plot final Tr(P) against N (DIR/datasize.png, DIR/datasize.csv). Resumable.")
    size.add_argument("--dataset", type=Path, required=True, help="dataset folder (the paper uses the expert one)")
    size.add_argument("--sizes", nargs="+", type=int, default=[500, 1000, 2000, 5000, 10000, 18500])
    size.add_argument("--budget", type=float, default=10.0)
    size.add_argument("--episodes", type=int, default=50, help="evaluation instances")
    size.add_argument("--raor", default="raor", help="RAOr method spec (default raor)")
    size.add_argument("--preset", default="paper", help="OffRIPP training preset: paper (default) or quick")
    size.add_argument("--seeds", nargs="+", type=int,
                      help="training seeds: one model per seed and size; error bars = spread over seeds (default 0)")
    size.add_argument("--out", type=Path, default=Path("runs/datasize"))
    size.add_argument("--quiet", action="store_true")
    size.set_defaults(func=_cmd_reproduce_datasize)


def _cmd_reproduce_table(args: argparse.Namespace) -> int:
    from offripp.eval.reproduce import ReproduceConfig, reproduce_preset, reproduce_table

    config = ReproduceConfig.load(args.config) if args.config else reproduce_preset(args.preset, args.task)
    if config.task != args.task:
        raise ValueError(f"{args.config} is a {config.task} reproduction; run it with "
                         f"'offripp reproduce {config.table_name}'")
    if args.behaviours:
        config = config.replace(behaviours=list(args.behaviours))
    if args.algos:
        config = config.replace(algos=list(args.algos))
    if args.seeds:
        config = config.replace(training_seeds=list(args.seeds))
    if args.raor_extra:
        config = config.replace(raor_extra=list(args.raor_extra))
    if args.workers is not None:
        config = config.replace(workers=args.workers)
    if args.models is not None and not args.models.is_dir():
        raise ValueError(f"--models {args.models}: no such folder")
    if args.models is not None and (args.seeds or args.in_progress):
        raise ValueError("--models trains nothing: --seeds and --in-progress do not apply to it")
    path = reproduce_table(config, args.out, progress=not args.quiet, in_progress=args.in_progress,
                           models=args.models)
    print(path.read_text())
    print(f"wrote {path} and {path.with_suffix('.csv')}")
    return 0


def _cmd_reproduce_frontier(args: argparse.Namespace) -> int:
    from offripp.config import LightConfig
    from offripp.eval.reproduce import reproduce_frontier

    methods = {}
    for item in args.methods:
        label, sep, spec = item.partition("=")
        if not sep or not label or not spec:
            raise ValueError(f"--methods takes LABEL=SPEC items, got {item!r}")
        methods[label] = spec
    if args.episodes < 1 or not args.raor_iterations or min(args.raor_iterations) < 1:
        raise ValueError("--episodes and every --raor-iterations must be >= 1")
    path = reproduce_frontier(methods, args.out, raor_iterations=args.raor_iterations, budgets=args.budgets,
                              episodes=args.episodes, env=LightConfig(num_nodes=args.nodes), progress=not args.quiet)
    print(path.read_text())
    print(f"wrote {path}, {path.with_suffix('.csv')} and {path.with_suffix('.png')}")
    return 0


def _cmd_reproduce_planning_time(args: argparse.Namespace) -> int:
    from offripp.config import LightConfig
    from offripp.eval.reproduce import reproduce_planning_time

    methods = {"OffRIPP": f"offripp:{args.offripp}", "BC": f"bc:{args.bc}", "RAOr": args.raor}
    path = reproduce_planning_time(methods, args.out, budget=args.budget, episodes=args.episodes,
                                   env=LightConfig(num_nodes=args.nodes), progress=not args.quiet)
    print(path.read_text())
    return 0


def _cmd_reproduce_datasize(args: argparse.Namespace) -> int:
    from offripp.algos.offripp import offripp_preset
    from offripp.eval.reproduce import ReproduceConfig, reproduce_datasize

    png = reproduce_datasize(args.dataset, args.sizes, args.out, budget=args.budget, episodes=args.episodes,
                             config=ReproduceConfig(raor=args.raor, offripp=offripp_preset(args.preset)),
                             progress=not args.quiet, seeds=args.seeds)
    print((args.out / "datasize.csv").read_text())
    print(f"wrote {png}")
    return 0


def _cmd_bench_collect(args: argparse.Namespace) -> int:
    from offripp.bench.collect_bench import format_collect_bench, run_collect_bench

    result = run_collect_bench(episodes=args.episodes, num_nodes=args.nodes, workers=args.workers,
                               network_episodes=args.network_episodes, checkpoint=args.checkpoint)
    print(json.dumps(result) if args.json else format_collect_bench(result))
    return 0


def _add_sweep(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep", help="OffRIPP threshold sweep over tau and the threshold rule",
        description="Train OffRIPP on DATASET for every tau in --taus and rule in --rules ('absolute' = Eq. 5 as "
                    "written, 'relative' = discrete BCQ), evaluate all on the same instances, write DIR/sweep.md "
                    "and DIR/sweep.csv. Resumable.")
    p.add_argument("--dataset", type=Path, required=True)
    p.add_argument("--taus", nargs="+", type=float, default=[0.05, 0.1, 0.3, 0.5, 0.7, 0.9])
    p.add_argument("--rules", nargs="+", choices=["absolute", "relative"], default=["absolute", "relative"])
    p.add_argument("--budgets", nargs="+", type=float, default=[6.0, 8.0, 10.0])
    p.add_argument("--episodes", type=int, default=10, help="evaluation instances per budget")
    p.add_argument("--preset", default="paper", help="OffRIPP training preset: paper (default) or quick")
    p.add_argument("--epochs", type=float, help="passes over the dataset (default: the preset's)")
    p.add_argument("--seeds", nargs="+", type=int,
                   help="training seeds: one model per seed and setting, pooled per cell (default 0)")
    p.add_argument("--workers", type=int, default=0,
                   help="local worker processes for the trainings and evaluations (0 = one per core, the "
                        "default; 1 = in-process); the models do not depend on it")
    p.add_argument("--out", type=Path, default=Path("runs/sweep"))
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd_sweep)


def _cmd_sweep(args: argparse.Namespace) -> int:
    from offripp.algos.offripp import offripp_preset
    from offripp.eval.reproduce import ReproduceConfig, sweep_tau

    training = offripp_preset(args.preset)
    if args.epochs is not None:
        training = training.replace(epochs=args.epochs)
    path = sweep_tau(args.dataset, args.taus, args.rules, args.out, budgets=args.budgets, episodes=args.episodes,
                     config=ReproduceConfig(offripp=training, workers=args.workers), progress=not args.quiet,
                     seeds=args.seeds)
    print(path.read_text())
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="offripp", description="Offline RL for informative path planning (OffRIPP).",
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n", 1)[1])
    parser.add_argument("--version", action="version", version=f"offripp {__version__}")
    parser.add_argument("--debug", action="store_true",
                        help="show the full traceback of an error instead of its one-line message")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (_add_evaluate, _add_compare, _add_replay, _add_instance, _add_collect, _add_dataset, _add_train,
                _add_plot, _add_q_check, _add_reproduce, _add_sweep, _add_bench):
        add(sub)
    from offripp.deploy.commands import add_commands  # export, serve, sim-robot (argparse only)

    add_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    tune_malloc()  # every command, and the processes it starts: see offripp.parallel.tune_malloc
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("offripp: interrupted", file=sys.stderr)
        return 130
    except (ValueError, RuntimeError, OSError) as err:
        # Our own errors (bad config, instance, route, method, dataset, checkpoint) are
        # ValueErrors with a message meant for the user; missing files are OSErrors, and
        # RuntimeErrors name an unusable setting (no CUDA, a missing extra, a diverged
        # training). Show the message without a traceback; --debug shows it in full, since a
        # RuntimeError or OSError can also be a bug.
        if args.debug:
            raise
        hint = "" if isinstance(err, ValueError) else " (offripp --debug ... shows the traceback)"
        print(f"offripp: error: {err}{hint}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
