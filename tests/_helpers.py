"""Small helpers shared by several test files (tests/ is on sys.path under pytest)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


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


def assert_same_observations(expected: list[dict], rebuilt: list[dict]) -> None:
    """The two observation lists are equal key by key: same types, dtypes, shapes and values."""
    assert len(expected) == len(rebuilt)
    for t, (a, b) in enumerate(zip(expected, rebuilt)):
        assert list(a) == list(b), t
        for key in a:
            assert type(a[key]) is type(b[key]), (t, key)
            if isinstance(a[key], np.ndarray):
                assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, (t, key)
            assert np.array_equal(a[key], b[key]), (t, key)


def perturb_layer_norms(model: torch.nn.Module) -> torch.nn.Module:
    """Move every LayerNorm away from its (identical) default weight 1 and bias 0, so that
    swapping one for another would show; returns ``model``."""
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, torch.nn.LayerNorm):
                module.weight.uniform_(0.5, 1.5)
                module.bias.normal_(0.0, 0.1)
    return model


def lstm_states(batch: int, dim: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Seeded non-zero LSTM states (hidden, cell) of shape (batch, dim)."""
    g = torch.Generator().manual_seed(seed)
    return 0.3 * torch.randn(batch, dim, generator=g), 0.3 * torch.randn(batch, dim, generator=g)
