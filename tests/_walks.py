"""A random feasible walk through any offripp env, for tests that need varied observations."""

from __future__ import annotations

from typing import Any

import numpy as np


def random_walk(env: Any, seed: int, steps: int) -> list[dict]:
    """Observations s_0, s_1, ... of up to ``steps`` uniformly random allowed actions after
    ``env.reset(seed=seed)`` (the terminal observation is left out)."""
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs]
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(int(rng.choice(np.flatnonzero(obs["action_mask"]))))
        if terminated or truncated:
            break
        out.append(obs)
    return out
