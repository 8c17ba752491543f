"""How far fruit3d's rewards and trace move when only the summation order of one product changes.

    python benchmarks/fruit3d_summation_order.py [--lattice-size 50] [--budget 8] [--episodes 3]

Plays the same greedy episodes on :class:`~offripp.envs.fruit3d.Fruit3DEnv` and on a copy
whose lattice GP sums the projection row's matrix-vector product ``lower @ proj[:m]`` in
sequential order (row by row in float32) instead of OpenBLAS's order. Nothing else changes,
the result is the same posterior up to float32 rounding. Prints the largest reward
difference, the largest relative difference of T, and the number of lattice points that fall
in or out of the high-information area, against the datasets' replay tolerance
(``offripp.data.format.REPLAY_TOLERANCE``). This is why the faster env keeps every operation
of the first one (benchmarks/README.md, "Fruit3d").
"""

from __future__ import annotations

import argparse

import numpy as np

from offripp.data.format import REPLAY_TOLERANCE
from offripp.envs.fruit3d import Fruit3DEnv
from offripp.envs.fruit3d.belief import LatticeGP
from offripp.parallel import blas_controller
from offripp.planners.greedy import GreedyPlanner


class SequentialSumGP(LatticeGP):
    """:class:`LatticeGP` with the projection product summed row by row."""

    def _update_targets(self, m, target_cov, lower, diag, whitened):
        cast = self.dtype.type
        row, work = self._proj[m], self._work
        work[:] = 0
        for i, coefficient in enumerate(lower.astype(self.dtype)):
            work += coefficient * self._proj[i]
        np.subtract(target_cov, work, out=row)
        np.divide(row, cast(diag), out=row)
        np.multiply(row, cast(whitened), out=work)
        np.add(self.mean, work, out=self.mean)
        np.multiply(row, row, out=work)
        np.subtract(self._var, work, out=self._var)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--lattice-size", type=int, default=50)
    parser.add_argument("--budget", type=float, default=8.0)
    parser.add_argument("--episodes", type=int, default=3, help="greedy episodes, reset seeds 0, 1, ...")
    args = parser.parse_args()
    envs = [Fruit3DEnv(lattice_size=args.lattice_size, budget=args.budget, invalid_action="raise") for _ in range(2)]
    gp = envs[1].belief.gp
    envs[1].belief.gp = SequentialSumGP(args.lattice_size, gp.length_scale, gp.alpha, dtype=gp.dtype)
    worst_reward = worst_trace = 0.0
    flips = steps = 0
    with blas_controller().limit(limits=1, user_api="blas"):
        for seed in range(args.episodes):
            obs, _ = envs[0].reset(seed=seed)
            envs[1].reset(seed=seed)
            planner = GreedyPlanner()
            planner.reset(obs, envs[0])
            done = False
            while not done:
                action = planner.act(obs)
                (obs, reward, terminated, truncated, info), other = (env.step(action) for env in envs)
                steps += 1
                worst_reward = max(worst_reward, abs(reward - other[1]))
                worst_trace = max(worst_trace, abs(info["cov_trace"] - other[4]["cov_trace"]) / info["cov_trace"])
                flips += int(np.count_nonzero(envs[0].belief.high_info != envs[1].belief.high_info))
                done = terminated or truncated
    print(f"lattice {args.lattice_size}, budget {args.budget:g}, {args.episodes} greedy episodes, {steps} steps: "
          f"max |reward difference| {worst_reward:.2e}, max relative T difference {worst_trace:.2e}, "
          f"{flips} high-information flips (replay tolerance {REPLAY_TOLERANCE['fruit3d']:g})")


if __name__ == "__main__":
    main()
