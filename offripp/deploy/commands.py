"""The deploy sub-commands of the ``offripp`` CLI: ``export``, ``serve``, ``sim-robot``,
``ros-node``, ``ros-sim-robot`` and ``bench deploy``. Only argparse and the config layer at
import time, so ``offripp --help`` stays fast; each handler imports what it runs."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from offripp.config import ConfigError  # loaded by the CLI anyway (offripp.cli imports offripp.config)

# The paper's planner: OffRIPP trained on the paper-scale expert data (models/offripp/light-expert,
# also in the wheel); it plans about as well as the expert it learned from (docs/results.md).
DEFAULT_MODEL = "offripp:models/offripp/light-expert"

# ``offripp serve``'s limits: flag, ServiceConfig field, type, default, help. The defaults are
# ServiceConfig's (tests/test_serve_robust.py checks): written out here because importing
# the service (FastAPI) would slow every ``offripp`` command down.
SERVE_LIMITS = (
    ("--cached-missions", "cached_missions", int, 128, "missions kept in memory, least recently used dropped first; "
     "others are rebuilt from the log when used (about 6 MB each at 400 nodes)"),
    ("--max-num-nodes", "max_num_nodes", int, 1000, "roadmap points a mission may ask for (memory grows with "
     "their square: about 10 MB a mission at 1000, 43 MB at 2000)"),
    ("--max-open-missions", "max_open_missions", int, 1000, "open missions; creating one more answers 429"),
    ("--mission-expiry", "mission_expiry_s", float, 86400.0, "seconds an open mission may stay idle before it "
     "expires (0: never)"),
    ("--purge-after", "purge_after_s", float, 0.0, "seconds after its end (done, deleted, expired) a mission's "
     "log rows are deleted (0: kept for good)"),
    ("--max-requests-per-mission", "max_requests_per_mission", int, 1000, "measurements requests per mission "
     "(409 beyond)"),
    ("--max-waiting-per-mission", "max_waiting_per_mission", int, 8, "requests queued on one mission (429 beyond)"),
    ("--max-samples-per-request", "max_samples_per_request", int, 10000, "samples in one measurements request "
     "(422 beyond)"),
    ("--max-readings-per-request", "max_readings_per_request", int, 200, "readings one request feeds to the GP; "
     "more are thinned by distance along the path"),
    ("--max-readings-per-mission", "max_readings_per_mission", int, 1000, "readings one mission feeds to the GP"),
    ("--mission-rate", "mission_rate", float, 20.0, "requests per second on one mission (0: no limit; 429 beyond)"),
    ("--mission-burst", "mission_burst", int, 40, "burst of requests on one mission"),
    ("--create-rate", "create_rate", float, 2.0, "new missions per second per client address (0: no limit)"),
    ("--create-burst", "create_burst", int, 100, "burst of new missions per client address"),
    ("--max-inflight-per-client", "max_inflight_per_client", int, 32, "requests one client address may have in "
     "flight at once (429 beyond; 0: no limit)"),
    ("--max-body-bytes", "max_body_bytes", int, 2_000_000, "request body size (413 beyond)"),
    ("--arena-margin", "arena_margin", float, 0.0, "metres outside the arena still accepted (clipped onto it)"),
    ("--value-policy", "value_policy", str, "refuse", "readings outside value_range by more than the tolerance: "
     "refuse (422) or clip (with a warning)"),
    ("--value-tolerance", "value_tolerance", float, 0.5, "fraction of the value range a reading may lie outside "
     "it (sensor noise)"),
    ("--synchronous", "synchronous", str, "FULL", "SQLite synchronous mode: FULL (a commit survives a power loss) "
     "or NORMAL (faster, survives a crash of the service only)"),
)


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``export``, ``serve``, ``sim-robot``, ``ros-node`` and ``ros-sim-robot`` to the CLI's
    sub-command parsers."""
    p = sub.add_parser(
        "export", help="export a trained network's per-decision forward pass (ONNX)",
        description="Write the per-decision network of a checkpoint (catnipp .pt) or a run folder (bc, offripp) "
                    "as ONNX: inputs are one observation and the LSTM state, outputs the log-probabilities, the "
                    "value (policy networks) or Q (OffRIPP runs) and the next LSTM state. Run it without torch "
                    "with OnlinePlanner.from_spec('onnx:MODEL.onnx') (pip install 'offripp[deploy]'). A bc run "
                    "trained with waypoint targets exports every node's score instead: play it as "
                    "waypoint:MODEL.onnx.")
    p.add_argument("path", type=Path, metavar="RUN_OR_CHECKPOINT", help="a .pt checkpoint or a run folder")
    p.add_argument("--format", choices=["onnx"], default="onnx", help="export format (default onnx)")
    p.add_argument("--out", type=Path, required=True, help="file to write, e.g. model.onnx")
    p.add_argument("--check", action="store_true",
                   help="also play one evaluation episode with PyTorch and onnxruntime and compare the decisions")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser(
        "serve", help="planning service for a robot stack (HTTP, FastAPI + uvicorn)",
        description="Serve online planning missions over HTTP (OpenAPI document at /openapi.json; docs/deploy.md). "
                    "Missions choose their planner among the --planner specs (the first is the default), are "
                    "owned by a bearer token, and are logged to SQLite under --state-dir: a restarted service "
                    "(even after kill -9) continues every open mission exactly.")
    p.add_argument("--planner", action="append", metavar="SPEC",
                   help=f"a planner missions may use (repeatable; first = default; default {DEFAULT_MODEL})")
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="TCP port (default 8080)")
    p.add_argument("--state-dir", type=Path, default=Path("runs/serve"), help="SQLite mission log (default runs/serve)")
    p.add_argument("--alpha", type=float, help="GP reading noise variance, normalised units (default 1e-4)")
    p.add_argument("--workers", type=int, default=4,
                   help="decisions computed at once, each in its own thread (default 4): a slow mission's "
                        "decision does not block the others' answers")
    for flag, _, kind, default, text in SERVE_LIMITS:
        p.add_argument(flag, type=kind, default=default, help=f"{text} (default {default})")
    p.add_argument("--admin-token-file", type=Path,
                   help="file holding an admin token (>= 16 characters; or set OFFRIPP_SERVE_ADMIN_TOKEN): "
                        "creating missions then needs 'Authorization: Bearer ADMIN_TOKEN', and /v1/health shows "
                        "planners and open missions only to it (default: no admin token)")
    p.set_defaults(func=_cmd_serve)

    p = sub.add_parser(
        "sim-robot", help="robot-in-the-loop simulation: a unicycle drives the planner's waypoints",
        description="A simulated robot (unicycle with speed and turn-rate limits, noisy odometry, noisy readings "
                    "at a fixed rate) on a seeded light field scaled to the arena drives to each waypoint, in "
                    "process or through a running `offripp serve` (--server). Sweeps reading noise x odometry "
                    "drift; reports final Tr(P) and RMSE against the ground truth, and a plot.")
    p.add_argument("--server", help="URL of an `offripp serve` service (default: plan in-process)")
    p.add_argument("--planner", default=DEFAULT_MODEL, help=f"planner spec (default {DEFAULT_MODEL})")
    p.add_argument("--arena", type=float, default=1.5, help="side of the square arena, metres (default 1.5)")
    p.add_argument("--budget", type=float, default=12.0, help="mission budget, metres (default 12 = 8 units at 1.5 m)")
    p.add_argument("--nodes", type=int, default=400, help="roadmap points (default 400)")
    p.add_argument("--episodes", type=int, default=1, help="seeded instances per sweep cell (default 1)")
    p.add_argument("--seed", type=int, default=0, help="base seed of the instances (default 0)")
    p.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.05, 0.1],
                   help="reading noise std, fraction of the value range (default 0 0.05 0.1)")
    p.add_argument("--drift", type=float, nargs="+", default=[0.0, 0.02, 0.05],
                   help="odometry drift: std of the heading error per metre, rad (default 0 0.02 0.05)")
    p.add_argument("--speed", type=float, default=0.2, help="top speed, m/s (default 0.2)")
    p.add_argument("--turn-rate", type=float, default=2.0, help="top turn rate, rad/s (default 2)")
    p.add_argument("--reading-rate", type=float, default=5.0, help="readings per second (default 5)")
    p.add_argument("--alpha", type=float, default=1e-4,
                   help="GP reading noise variance, normalised units, of in-process missions (default 1e-4; "
                        "e.g. the noise std squared; a service uses its own --alpha)")
    p.add_argument("--out", type=Path, default=Path("runs/sim-robot"), help="folder for sweep.csv, sweep.png")
    p.add_argument("--gif", action="store_true", help="also write a GIF of the first run")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_sim_robot)

    ros_usage = ("ROS 1 (Debian's rospy; bash scripts/install_ros.sh): private parameters as _name:=value, "
                 "remaps as from:=to, as rosrun takes them (docs/deploy.md#deploy-with-ros).")
    p = sub.add_parser(
        "ros-node", help="the online planner as a ROS 1 node (odometry and readings in, /way_point out)",
        description="Run the online planner as a ROS 1 node: subscribes /state_estimation (nav_msgs/Odometry) "
                    "and /illuminance (sensor_msgs/Illuminance), publishes /way_point (geometry_msgs/PointStamped), "
                    "the route, the belief and ~status; services ~start_mission, ~stop_mission, ~get_status. "
                    f"Default planner {DEFAULT_MODEL}. " + ros_usage)
    p.add_argument("ros_args", nargs=argparse.REMAINDER, metavar="ROS_ARG", help="_name:=value or from:=to")
    p.set_defaults(func=_cmd_ros_node)

    p = sub.add_parser(
        "ros-sim-robot", help="the sim-robot unicycle as a ROS 1 node: follows /way_point, publishes odometry, readings",
        description="A simulated robot for the ROS planner node: the sim-robot unicycle (or, with _mode:=exact, a "
                    "perfect robot reading the field where the simulator measures) on the seeded light field, "
                    "following /way_point and publishing /state_estimation and /illuminance. " + ros_usage)
    p.add_argument("ros_args", nargs=argparse.REMAINDER, metavar="ROS_ARG", help="_name:=value or from:=to")
    p.set_defaults(func=_cmd_ros_sim_robot)


def add_bench_command(bench: argparse._SubParsersAction) -> None:
    """Add ``bench deploy`` to the ``bench`` targets."""
    p = bench.add_parser(
        "deploy", help="per-decision latency on one core: belief, observation, network onnxruntime vs PyTorch, HTTP",
        description="On one CPU core at batch 1: the GP belief update, the observation and the network's decision "
                    "with onnxruntime and with PyTorch, side by side in one run, over the decisions of one "
                    "mission; the core's dense float32 matmul GFLOP/s and the network's achieved GFLOP/s; and the "
                    "HTTP round trip of `offripp serve` on loopback on top of the decision.")
    p.add_argument("--checkpoint", default="models/light/catnipp-expert.pt", help="network (default the shipped expert)")
    p.add_argument("--nodes", type=int, default=400, help="roadmap points (default 400 = 402 nodes)")
    p.add_argument("--repeats", type=int, default=3, help="timed passes over the decisions, best taken (default 3)")
    p.add_argument("--no-http", action="store_true", help="skip the HTTP round trip")
    p.add_argument("--waypoint-model", default="models/bc/light-raor-waypoints",
                   help="a waypoint network timed on the same decisions, PyTorch vs onnxruntime (default the shipped "
                        "waypoint student; 'none' skips it)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--load", action="store_true",
                   help="instead: a bounded load test of `offripp serve` on loopback (simulated robots, one thread "
                        "each): latency percentiles, throughput and errors")
    p.add_argument("--load-missions", type=int, default=50, help="robots = missions at once (default 50)")
    p.add_argument("--load-posts", type=int, default=20, help="measurements requests per mission (default 20)")
    p.add_argument("--load-pause", type=float, default=1.0,
                   help="seconds a robot waits between its requests, its drive (default 1)")
    p.add_argument("--load-planner", default=DEFAULT_MODEL, help=f"the service's planner (default {DEFAULT_MODEL})")
    p.set_defaults(func=_cmd_bench_deploy)


def _cmd_export(args: argparse.Namespace) -> int:
    from offripp.deploy.export import check_export, export_onnx

    out = export_onnx(args.path, args.out)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
    if args.check:
        print(json.dumps(check_export(args.path, out)))
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from offripp.deploy.service import ServiceConfig, run_service
    from offripp.deploy.store import StateDirInUse

    admin = os.environ.get("OFFRIPP_SERVE_ADMIN_TOKEN") or None
    if args.admin_token_file is not None:
        admin = args.admin_token_file.read_text().strip()
    limits = {name: getattr(args, flag[2:].replace("-", "_")) for flag, name, *_ in SERVE_LIMITS}
    config = ServiceConfig(planners=tuple(args.planner or [DEFAULT_MODEL]), state_dir=str(args.state_dir),
                           workers=args.workers, admin_token=admin, **limits,
                           **({"alpha": args.alpha} if args.alpha is not None else {}))
    try:
        run_service(config, host=args.host, port=args.port)
    except (StateDirInUse, ConfigError) as err:
        print(f"offripp serve: {err}", file=sys.stderr)
        return 2
    return 0


def _cmd_sim_robot(args: argparse.Namespace) -> int:
    from offripp.deploy.sim_robot import RobotConfig, SweepConfig, run_sweep

    robot = RobotConfig(speed=args.speed, turn_rate=args.turn_rate, reading_rate=args.reading_rate)
    sweep = SweepConfig(planner=args.planner, arena=args.arena, budget=args.budget, num_nodes=args.nodes,
                        episodes=args.episodes, seed=args.seed, noise=tuple(args.noise), drift=tuple(args.drift),
                        server=args.server, alpha=args.alpha)
    table = run_sweep(sweep, robot, args.out, gif=args.gif, progress=not args.quiet)
    print(table)
    return 0


def _ros_node(which: str, args: argparse.Namespace) -> int:
    # rospy (Debian's ROS 1) is loaded only by the ROS subcommands
    from offripp.deploy import ros

    if which == "planner":
        return ros.run_planner_node(args.ros_args, default_planner=DEFAULT_MODEL)
    return ros.run_sim_robot_node(args.ros_args)


def _cmd_ros_node(args: argparse.Namespace) -> int:
    return _ros_node("planner", args)


def _cmd_ros_sim_robot(args: argparse.Namespace) -> int:
    return _ros_node("sim-robot", args)


def _cmd_bench_deploy(args: argparse.Namespace) -> int:
    from offripp.bench.deploy_bench import format_deploy_bench, format_load_test, load_test, run_deploy_bench

    if args.load:
        result = load_test(args.load_planner, missions=args.load_missions, posts=args.load_posts,
                           pause_s=args.load_pause)
        print(json.dumps(result) if args.json else format_load_test(result))
        return 0 if result["errors"] == 0 else 1
    waypoint_model = None if args.waypoint_model.lower() == "none" else args.waypoint_model
    result = run_deploy_bench(args.checkpoint, num_nodes=args.nodes, repeats=args.repeats, http=not args.no_http,
                              waypoint_model=waypoint_model)
    print(json.dumps(result) if args.json else format_deploy_bench(result))
    return 0
