"""Diagnostics of a solver's soft targets (``solver_scores``) in a light dataset: what BC's
``--score-temperature`` targets say, whether the stored labels are what the labeller computes,
and how much they depend on the labeller's own randomness.

    python scripts/label_diagnostics.py targets runs/data/light-raor600-round1
    python scripts/label_diagnostics.py relabel runs/data/light-raor600-round1 --shard 0 --episodes 0,1,2
    python scripts/label_diagnostics.py noise runs/data/light-raor600-round1 --shard 2 --episodes 0,1,2,3 --labellers 4
    python scripts/label_diagnostics.py policy runs/data/light-raor600-round1 --model runs/bc/light-raor600-soft
    python scripts/label_diagnostics.py border runs/data/light-raor --model runs/bc/light-raor expert
    python scripts/label_diagnostics.py routes raor:iterations=1 bc:runs/bc/light-raor --budget 6

``targets``: per bucket of budget left (fraction of the episode's budget, before the move), the
soft targets of :func:`offripp.data.sequences.score_targets`: scored slots, entropy (nats),
largest probability, the median relative gap between the best and second-best score, how often
the best slot is a node visited before (the start included), the target mass and the score rank
(0 best, 1 worst) of the move back to the previous node, and how often the executed move (and,
in a labelled collection, the label) is the best slot.

``relabel``: replays stored episodes (the collection's env, reset with the episode's seed, the
stored moves) with a fresh labeller (or, for a solver's own collection, a fresh solver) of the
collection's seed and counts the steps whose label and per-slot scores differ from the stored
ones: a collection is deterministic, so every count must be 0.

``policy``: networks (CAtNIPP checkpoints or run folders) on the first ``--episodes`` episodes
of the dataset (its stored order): the cross-entropy against the soft targets, the policy's
entropy and largest probability, the mean pointer score before the clip and the fraction of
saturated ones (beyond :data:`offripp.algos.bc.SATURATED_SCORE`), both pooled over every
allowed slot of the decisions (BC's logged ``saturated`` averages per decision instead, so the
two differ where decisions have different numbers of allowed slots), and the derivative of the cross-entropy
with respect to a common shift of all the scores (negative: descent raises the common offset,
which flattens the policy through the clip).

``moves``: plays a planner spec on held-out instances (:func:`offripp.eval.runner.evaluation_instance`,
base seed ``--seed``) and reports its final Tr(P), how often it moves to the nearest neighbour
(slot 1), to a node it visited before, back to the previous node and to a node within
:data:`BORDER` of the square's edge.

``border``: replays the first ``--episodes`` episodes of shard 0 and reports how much of the
data points near the border (the scored slots, the soft targets' mass, the executed moves),
and for each ``--model``, its LSTM following the stored route: its probability mass on
border slots, how often its arg-max is a border slot, the executed move and the target's
best slot.

``routes``: plays planner specs on the same held-out instances and draws their routes side by
side on each instance's final high-information area (a PNG, ``--out``).

``noise``: labels every ``--every``-th state of stored episodes with ``--labellers`` fresh
planners of the labeller's spec (seeds ``--seed``, ``--seed`` + 1, ...; no warm start) and
reports, per budget bucket, how often two of them agree on the best slot, the total variation
between their targets, the mean entropy of one target and the entropy of their average (the
average is what cross-entropy training converges to: it is linear in the target).
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch

from offripp.algos.bc import SATURATED_SCORE, init_checkpoint
from offripp.collect import labeller_seed, make_collect_env
from offripp.config import CollectConfig, LightConfig
from offripp.envs.light import LightIntensityEnv, evaluation_seed
from offripp.eval.runner import evaluation_instance
from offripp.data.reader import OfflineDataset
from offripp.data.sequences import dataset_sequences, score_targets
from offripp.nets import observations_to_input
from offripp.nets.batch import make_sequence_batch
from offripp.envs.light.graph import PRMGraph
from offripp.envs.light.render import grid_image
from offripp.planners import make_planner
from offripp.planners.catnipp import load_catnipp

BUCKETS = ((0.75, 1.0), (0.5, 0.75), (0.25, 0.5), (0.0, 0.25))
# "near the border": a node within this distance of the unit square's edge (the moves report)
BORDER = 0.1


def entropy(probs: np.ndarray) -> np.ndarray:
    """Entropy in nats of each row of ``probs`` (..., k); zeros contribute nothing."""
    p = np.asarray(probs, dtype=np.float64)
    return -np.where(p > 0, p * np.log(np.where(p > 0, p, 1.0)), 0.0).sum(axis=-1)


def bucket_of(fraction: float) -> int:
    """Index in :data:`BUCKETS` of a fraction of the budget left (1.0 falls in the first)."""
    for i, (lo, hi) in enumerate(BUCKETS):
        if lo <= fraction <= hi:
            return i
    raise ValueError(f"budget fraction {fraction} outside [0, 1]")


def step_stats(scores: np.ndarray, temperature: float, revisit: np.ndarray, back: np.ndarray,
               action: int, label: int | None) -> dict[str, float]:
    """The ``targets`` report's numbers for one decision: ``scores`` (k,) (NaN = not scored),
    ``revisit`` / ``back`` (k,) bool (the slot's node was visited / is the previous node)."""
    q = np.asarray(scores, dtype=np.float64)
    scored = np.isfinite(q)
    target = score_targets(q[None, :], temperature)[0].astype(np.float64)
    best = int(np.argmax(target))
    ordered = np.sort(q[scored])
    gap = ordered[1] / ordered[0] - 1.0 if len(ordered) > 1 and ordered[0] > 0 else np.nan
    back_scored = back & scored
    if back_scored.any() and scored.sum() > 1:
        rank = float((ordered < q[back_scored][0]).sum() / (scored.sum() - 1))
    else:
        rank = np.nan
    return {"scored": float(scored.sum()), "entropy": float(entropy(target)), "p_max": float(target.max()),
            "gap": gap, "best_revisits": float(revisit[best]), "back_mass": float(target[back].sum()),
            "back_rank": rank, "action_best": float(action == best),
            "label_best": np.nan if label is None else float(label == best)}


def _dataset(directory: Path) -> OfflineDataset:
    """The finished shards of a (possibly still growing) collection, as stored."""
    return OfflineDataset(directory, verify=False, allow_incomplete=True)


def _config(directory: Path) -> CollectConfig:
    return _dataset(directory).config


def _episodes(directory: Path, shard: int | None = None,
              episodes: list[int] | None = None) -> Iterator[tuple[dict[str, np.ndarray], int]]:
    """(shard arrays, episode index within the shard) of the finished shards' episodes."""
    data = _dataset(directory)
    for entry in data.shards if shard is None else [data.shards[shard]]:
        arrays = data.load_shard(entry)
        if "solver_scores" not in arrays:
            raise SystemExit(f"{data.directory / entry['file']}: no solver_scores (collect with "
                             "--behaviour raor:score_moves=true or a --labeller)")
        for j in range(len(arrays["episode_index"])) if episodes is None else episodes:
            yield arrays, j


def _replay(config: CollectConfig, arrays: dict[str, np.ndarray], j: int) -> Iterator[tuple[Any, dict, int]]:
    """(env, observation, t) at each decision t of stored episode j, played as collected."""
    env = make_collect_env(config)
    obs, _ = env.reset(seed=int(arrays["episode_seed"][j]))
    s0, s1 = arrays["step_offsets"][j:j + 2]
    for t in range(s1 - s0):
        yield env, obs, t
        obs, *_ = env.step(int(arrays["action"][s0 + t]))


def targets_report(directory: Path, temperature: float) -> list[str]:
    """The ``targets`` report's lines (no replay: the roadmap's neighbour rows suffice)."""
    rows: list[list[dict[str, float]]] = [[] for _ in BUCKETS]
    config = _config(directory)
    count = 0
    for arrays, j in _episodes(directory):
        count += 1
        n0, n1 = arrays["node_offsets"][j:j + 2]
        s0, s1 = arrays["step_offsets"][j:j + 2]
        graph = PRMGraph(arrays["node_coords"][n0:n1], k=config.env.k, all_pairs=False)
        budget = float(arrays["budget"][j])
        current, visited, previous, used = 1, {1}, -1, 0.0
        for t in range(s1 - s0):
            row = graph.neighbors[current]
            action = int(arrays["action"][s0 + t])
            if int(row[action]) != int(arrays["node"][s0 + t]):
                raise SystemExit(f"episode {arrays['episode_index'][j]} step {t}: the stored move's node is not "
                                 "the neighbour its slot names")
            label = int(arrays["solver_action"][s0 + t]) if "solver_action" in arrays else None
            stats = step_stats(arrays["solver_scores"][s0 + t], temperature,
                               np.array([int(v) in visited for v in row]), row == previous, action, label)
            rows[bucket_of(max(budget - used, 0.0) / budget)].append(stats)
            nxt = int(row[action])
            used += float(np.hypot(*(graph.coords[nxt] - graph.coords[current])))
            previous, current = current, nxt
            visited.add(nxt)
    steps = sum(len(r) for r in rows)
    lines = [f"{directory}: {count} episodes, {steps} decisions, temperature {temperature}",
             "budget left  decisions scored entropy p_max gap(median) best_revisits back_mass back_rank "
             "action_best label_best"]
    for (lo, hi), bucket in zip(BUCKETS + ((0.0, 1.0),), rows + [sum(rows, [])]):
        if not bucket:
            continue
        mean = {key: np.nanmean([r[key] for r in bucket]) if not all(np.isnan(r[key]) for r in bucket) else np.nan
                for key in bucket[0]}
        gap = np.nanmedian([r["gap"] for r in bucket])
        lines.append(f"{lo:.2f}-{hi:.2f}    {len(bucket):9d} {mean['scored']:6.1f} {mean['entropy']:7.3f} "
                     f"{mean['p_max']:5.3f} {gap:12.3f} {mean['best_revisits']:13.3f} {mean['back_mass']:9.3f} "
                     f"{mean['back_rank']:9.3f} {mean['action_best']:11.3f} {mean['label_best']:10.3f}")
    return lines


def relabel_report(directory: Path, shard: int, episodes: list[int]) -> list[str]:
    """The ``relabel`` report's lines: per episode, steps whose label or scores differ."""
    config = _config(directory)
    lines = []
    for arrays, j in _episodes(directory, shard, episodes):
        labelled = "solver_action" in arrays
        seed = int(arrays["episode_seed"][j])
        s0 = int(arrays["step_offsets"][j])
        planner = None
        label_diff = score_diff = steps = 0
        for env, obs, t in _replay(config, arrays, j):
            if planner is None:
                spec = config.labeller if labelled else config.behaviour
                planner = make_planner(spec, seed=labeller_seed(seed) if labelled else seed, task=config.task)
                planner.reset(obs, env)
            label = planner.act(obs)
            stored = arrays["solver_action"][s0 + t] if labelled else arrays["action"][s0 + t]
            label_diff += int(label != stored)
            score_diff += int(not np.array_equal(np.asarray(planner.last_slot_scores, dtype=np.float32),
                                                 arrays["solver_scores"][s0 + t], equal_nan=True))
            steps += 1
        lines.append(f"episode {int(arrays['episode_index'][j])} (seed {seed}): {steps} decisions, "
                     f"{label_diff} labels and {score_diff} score rows differ from the stored ones")
    return lines


def noise_report(directory: Path, shard: int, episodes: list[int], labellers: int, every: int,
                 temperature: float, seed: int, spec: str | None = None) -> list[str]:
    """The ``noise`` report's lines (see the module docstring)."""
    if labellers < 2:
        raise SystemExit("--labellers must be at least 2")
    config = _config(directory)
    spec = spec or config.labeller or config.behaviour
    rows: list[list[tuple[float, float, float, float]]] = [[] for _ in BUCKETS]
    for arrays, j in _episodes(directory, shard, episodes):
        for env, obs, t in _replay(config, arrays, j):
            if t % every:
                continue
            scores = []
            for i in range(labellers):
                planner = make_planner(spec, seed=seed + i, task=config.task)
                planner.reset(obs, env)
                planner.act(obs)
                scores.append(planner.last_slot_scores)
            target = score_targets(np.stack(scores), temperature).astype(np.float64)
            pairs = list(itertools.combinations(range(labellers), 2))
            agree = np.mean([target[a].argmax() == target[b].argmax() for a, b in pairs])
            tv = np.mean([0.5 * np.abs(target[a] - target[b]).sum() for a, b in pairs])
            fraction = env.remaining_budget / env.total_budget
            rows[bucket_of(min(max(fraction, 0.0), 1.0))].append(
                (agree, tv, float(entropy(target).mean()), float(entropy(target.mean(axis=0)))))
    lines = [f"{directory} shard {shard} episodes {episodes}: {labellers} fresh {spec!r} planners per state "
             f"(seeds {seed}..{seed + labellers - 1}), temperature {temperature}",
             "budget left  states agree    TV  entropy(one)  entropy(average)"]
    for (lo, hi), bucket in zip(BUCKETS + ((0.0, 1.0),), rows + [sum(rows, [])]):
        if bucket:
            m = np.mean(bucket, axis=0)
            lines.append(f"{lo:.2f}-{hi:.2f}    {len(bucket):6d} {m[0]:5.3f} {m[1]:5.3f} {m[2]:13.3f} {m[3]:17.3f}")
    return lines


def policy_report(directory: Path, models: list[str], episodes: int, temperature: float) -> list[str]:
    """The ``policy`` report's lines, one per model (see the module docstring)."""
    dataset = OfflineDataset(directory, allow_incomplete=True)
    sequences = [s for _, s in zip(range(episodes), dataset_sequences(dataset, 0, shuffle=False, actions="solver",
                                                                      score_temperature=temperature))]
    batch = make_sequence_batch(sequences)
    valid = batch.step_valid.reshape(-1)
    mask = batch.x.action_mask[valid]
    targets = batch.target_probs.reshape(-1, mask.shape[1])[valid]
    lines = [f"{directory}: first {len(sequences)} episodes, {int(valid.sum())} decisions, temperature {temperature}",
             "model  CE  entropy  p_max  mean_score  saturated  dCE/dshift"]
    for name in models:
        net = load_catnipp(init_checkpoint(name))
        with torch.no_grad():
            out = net.trunk.forward_sequence(batch.x, batch.steps, batch.encoded_rows, batch.encoded_index)
            scores = net.pointer.scores(out.decision[valid], out.slots[valid])
        shift = torch.zeros((), requires_grad=True)
        log_probs = net.pointer.log_probs(scores + shift, mask)
        ce = -torch.where(targets > 0, targets * log_probs, torch.zeros_like(log_probs)).sum(dim=1).mean()
        ce.backward()
        probs = log_probs.detach().exp()
        allowed = scores[mask]
        lines.append(f"{name}  {ce.item():.3f}  {entropy(probs.numpy()).mean():.3f}  {probs.max(dim=1).values.mean():.3f}"
                     f"  {allowed.mean():.3f}  {(allowed.abs() > SATURATED_SCORE).float().mean():.3f}"
                     f"  {shift.grad.item():+.4f}")
    return lines


def near_border(coords: np.ndarray) -> np.ndarray:
    """True for each point within :data:`BORDER` of the unit square's edge."""
    return np.min(np.minimum(coords, 1.0 - coords), axis=-1) < BORDER


def border_report(directory: Path, models: list[str], episodes: int, temperature: float) -> list[str]:
    """The ``border`` report's lines (see the module docstring)."""
    config = _config(directory)
    nets = [load_catnipp(init_checkpoint(name)) for name in models]
    counts = {"decisions": 0, "scored": 0.0, "target": 0.0, "move": 0.0}
    per_model = [{"mass": 0.0, "argmax": 0.0, "move": 0.0, "best": 0.0} for _ in models]
    for arrays, j in itertools.islice(_episodes(directory, 0), episodes):
        s0 = int(arrays["step_offsets"][j])
        states = [net.initial_state(1) for net in nets]
        for env, obs, t in _replay(config, arrays, j):
            row = obs["neighbors"][obs["current_node"]]
            border = near_border(env.graph.coords[row])
            scores = arrays["solver_scores"][s0 + t]
            target = score_targets(scores[None], temperature)[0]
            action = int(arrays["action"][s0 + t])
            scored = np.isfinite(scores)
            counts["decisions"] += 1
            counts["scored"] += border[scored].mean() if scored.any() else 0.0
            counts["target"] += target[border].sum()
            counts["move"] += border[action]
            for i, net in enumerate(nets):
                with torch.no_grad():
                    log_probs, _, out = net(observations_to_input([obs], *states[i]))
                states[i] = (out.hidden, out.cell)
                probs = log_probs[0].exp().numpy()
                choice = int(probs.argmax())
                stats = per_model[i]
                stats["mass"] += probs[border].sum()
                stats["argmax"] += border[choice]
                stats["move"] += choice == action
                stats["best"] += choice == int(target.argmax())
    n = max(counts["decisions"], 1)
    lines = [f"{directory}: first {episodes} episodes of shard 0, {counts['decisions']} decisions, temperature "
             f"{temperature}; near the border = within {BORDER:g} of the edge",
             f"the data: {counts['scored'] / n:.3f} of the scored slots near the border, target mass there "
             f"{counts['target'] / n:.3f}, the executed move there {counts['move'] / n:.3f}",
             "model  mass_near_border  argmax_near_border  argmax=move  argmax=target_best"]
    for name, stats in zip(models, per_model):
        lines.append(f"{name}  {stats['mass'] / n:.3f}  {stats['argmax'] / n:.3f}  {stats['move'] / n:.3f}  "
                     f"{stats['best'] / n:.3f}")
    return lines


def play_route(spec: str, budget: float, episode: int, seed: int) -> tuple[list[int], dict[str, Any], LightIntensityEnv]:
    """Play ``spec`` on held-out instance ``episode`` (base seed ``seed``) at ``budget`` with the
    observation it was trained on, as offripp evaluate builds it; the route (nodes, the start
    included), the final info and the env at the end."""
    config = LightConfig()
    kwargs = {key: value for key, value in config.env_kwargs().items() if key not in ("num_nodes", "budget_range")}
    planner = make_planner(spec, seed=evaluation_seed(seed, episode))
    env = LightIntensityEnv.from_instance(evaluation_instance(config, budget, episode, seed),
                                          invalid_action="raise", **kwargs,
                                          include_pos_encoding=getattr(planner, "uses_pos_encoding", True))
    obs, _ = env.reset(seed=evaluation_seed(seed, episode))
    planner.reset(obs, env)
    while True:
        obs, _, terminated, truncated, info = env.step(planner.act(obs))
        if terminated or truncated:
            return list(env.route), info, env


def moves_report(spec: str, budget: float, episodes: int, seed: int) -> list[str]:
    """The ``moves`` report's lines (see the module docstring)."""
    finals, nearest, revisits, backs, steps, edge = [], 0, 0, 0, 0, 0
    for episode in range(episodes):
        route, info, env = play_route(spec, budget, episode, seed)
        coords = env.graph.coords
        for t in range(1, len(route)):
            node = route[t]
            nearest += node == env.graph.neighbors[route[t - 1], 1]
            revisits += node in route[:t]
            backs += t > 1 and node == route[t - 2]
            edge += bool(near_border(coords[node]))
        steps += len(route) - 1
        finals.append(info["cov_trace"])
    return [f"{spec} at budget {budget:g} on {episodes} instances (seed {seed}): final Tr(P) {np.mean(finals):.2f}; "
            f"{steps / episodes:.0f} moves per episode, {nearest / steps:.0%} to the nearest neighbour, "
            f"{revisits / steps:.0%} to a visited node, {backs / steps:.0%} back to the previous node, "
            f"{edge / steps:.0%} to a node within {BORDER:g} of the border"]


def routes_figure(specs: list[str], budget: float, episodes: list[int], seed: int, out: Path) -> list[str]:
    """The ``routes`` figure: one row per held-out instance, one column per spec, each route drawn
    on the instance's high-information area at the episode's end (grey)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(episodes), len(specs), figsize=(3.2 * len(specs), 3.2 * len(episodes)),
                             squeeze=False)
    lines = []
    for row, episode in enumerate(episodes):
        for col, spec in enumerate(specs):
            route, info, env = play_route(spec, budget, episode, seed)
            coords = env.graph.coords
            ax = axes[row, col]
            ax.imshow(grid_image(env.high_info), origin="lower", extent=(0, 1, 0, 1), cmap="Greys",
                      vmin=0, vmax=2.5)
            ax.plot(coords[route, 0], coords[route, 1], "-", color="tab:blue", lw=1.2)
            ax.plot(*coords[route[0]], "o", color="tab:green", ms=6)
            ax.plot(*coords[0], "s", color="tab:red", ms=6)
            ax.set(xlim=(0, 1), ylim=(0, 1), xticks=[], yticks=[])
            ax.set_title(f"{spec if len(spec) <= 28 else '...' + spec[-25:]}\ninstance {episode}: Tr(P) "
                         f"{info['cov_trace']:.1f}", fontsize=8)
            lines.append(f"{spec} instance {episode}: Tr(P) {info['cov_trace']:.2f}, {len(route) - 1} moves")
    fig.suptitle(f"Routes at budget {budget:g} (held-out seed {seed}); grey: high-information area at the end",
                 fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return lines + [f"wrote {out}"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    moves = sub.add_parser("moves")
    moves.add_argument("spec", help="a planner spec, e.g. bc:runs/bc/light-raor600-round1")
    moves.add_argument("--budget", type=float, default=6.0)
    moves.add_argument("--episodes", type=int, default=3)
    moves.add_argument("--seed", type=int, default=50)
    routes = sub.add_parser("routes")
    routes.add_argument("specs", nargs="+", help="planner specs, one column each")
    routes.add_argument("--budget", type=float, default=6.0)
    routes.add_argument("--episodes", default="0,3,7", help="held-out instances, comma-separated (one row each)")
    routes.add_argument("--seed", type=int, default=50)
    routes.add_argument("--out", type=Path, default=Path("runs/diagnostics/routes.png"))
    for name in ("targets", "relabel", "noise", "policy", "border"):
        p = sub.add_parser(name)
        p.add_argument("dataset", type=Path)
        p.add_argument("--temperature", type=float, default=0.05)
        if name in ("policy", "border"):
            p.add_argument("--model", nargs="+", required=name == "policy", default=[],
                           help="CAtNIPP checkpoints or run folders")
            p.add_argument("--episodes", type=int, default=24 if name == "policy" else 20,
                           help="the dataset's first N episodes" + (" (of shard 0)" if name == "border" else ""))
        elif name != "targets":
            p.add_argument("--shard", type=int, default=0)
            p.add_argument("--episodes", default="0", help="episode positions within the shard, comma-separated")
        if name == "noise":
            p.add_argument("--labellers", type=int, default=4)
            p.add_argument("--every", type=int, default=5, help="label every N-th decision")
            p.add_argument("--seed", type=int, default=10_000, help="the first fresh labeller's seed")
            p.add_argument("--spec", help="planner spec of the fresh labellers (default: the collection's)")
    args = parser.parse_args(argv)
    if args.command == "moves":
        lines = moves_report(args.spec, args.budget, args.episodes, args.seed)
    elif args.command == "routes":
        lines = routes_figure(args.specs, args.budget, [int(e) for e in args.episodes.split(",")], args.seed, args.out)
    elif args.command == "targets":
        lines = targets_report(args.dataset, args.temperature)
    elif args.command == "policy":
        lines = policy_report(args.dataset, args.model, args.episodes, args.temperature)
    elif args.command == "border":
        lines = border_report(args.dataset, args.model, args.episodes, args.temperature)
    else:
        episodes = [int(e) for e in args.episodes.split(",")]
        if args.command == "relabel":
            lines = relabel_report(args.dataset, args.shard, episodes)
        else:
            lines = noise_report(args.dataset, args.shard, episodes, args.labellers, args.every, args.temperature,
                                 args.seed, args.spec)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
