"""Small helpers shared by several test files (tests/ is on sys.path under pytest)."""

from __future__ import annotations

import importlib
import importlib.util
import os
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
# float32 machine epsilon: the unit of every cross-CPU tolerance below.
FLOAT32_EPS = float(torch.finfo(torch.float32).eps)


def in_ci() -> bool:
    """True under CI (``CI=true``), where a missing prerequisite is a failure, not a skip."""
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


def shared_file(relative: str) -> Path:
    """A file of the project's shared folder (``shared/`` beside the checkout, i.e.
    ``REPO_ROOT/../shared``; ``OFFRIPP_SHARED_DIR`` overrides it). Missing, it fails the test
    in CI with a message naming the path, and skips it elsewhere (a user's clone has no
    shared folder)."""
    root = Path(os.environ.get("OFFRIPP_SHARED_DIR", REPO_ROOT.parent / "shared"))
    path = root / relative
    if not path.is_file():
        message = f"{path} is missing (the shared folder is looked for at {root}; set OFFRIPP_SHARED_DIR)"
        if in_ci():
            pytest.fail(message)
        pytest.skip(message, allow_module_level=True)
    return path


def load_script(name: str) -> ModuleType:
    """The module of ``scripts/NAME.py`` (the scripts are not a package), executed once per call."""
    spec = importlib.util.spec_from_file_location(name, REPO_ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def require_module(name: str) -> ModuleType:
    """``pytest.importorskip`` that fails instead of skipping in CI, which installs every
    optional extra the suite tests (scripts/install.sh installs ``.[dev]``)."""
    try:
        return importlib.import_module(name)
    except ImportError as err:
        if in_ci():
            pytest.fail(f"{name} is not installed ({err}); CI installs it with the dev extra")
        pytest.skip(f"{name} is not installed", allow_module_level=True)


def assert_float32_close(actual: torch.Tensor, expected: torch.Tensor, ulps: float, what: str = "") -> None:
    """``actual`` equals ``expected`` up to float32 rounding: max |actual - expected| is at
    most ``ulps`` float32 epsilons times max |expected| (an infinity-norm relative error).

    Norm-relative rather than element-relative so that entries near zero (LSTM states,
    centred features) get the tensor's scale instead of a zero one, and rather than an
    absolute tolerance so that the test means the same on outputs of magnitude 0.1 and 1e4.
    Size ``ulps`` from the depth of the computation: each float32 stage rounds by about one
    epsilon and another CPU kernel (default / AVX2 / AVX-512) may order its sums differently.
    """
    actual, expected = torch.as_tensor(actual), torch.as_tensor(expected)
    assert actual.shape == expected.shape, f"{what}: shape {tuple(actual.shape)} != {tuple(expected.shape)}"
    scale = float(expected.abs().max()) if expected.numel() else 0.0
    error = float((actual.double() - expected.double()).abs().max()) if expected.numel() else 0.0
    bound = ulps * FLOAT32_EPS * max(scale, np.finfo(np.float32).tiny)
    assert error <= bound, (f"{what}: max error {error:.3g} exceeds {ulps:g} float32 epsilons x max |expected| "
                            f"{scale:.3g} = {bound:.3g} (relative error {error / max(scale, 1e-300):.3g})")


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
