"""The documentation's Python examples run as written: the README's offline-pipeline
quickstart (collect, train, deploy), the light environment example of docs/tasks.md and the
fruit3d greedy episode of docs/fruit3d.md."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TASKS = ROOT / "docs" / "tasks.md"
FRUIT3D = ROOT / "docs" / "fruit3d.md"


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


def test_the_offline_quickstart_runs(tmp_path, monkeypatch, capsys):
    blocks = [block for block in _python_blocks(README) if "train_offline(" in block]
    assert len(blocks) == 1, "the README should hold one offline-pipeline quickstart"
    monkeypatch.chdir(tmp_path)
    exec(compile(blocks[0], "README.md (offline quickstart)", "exec"), {"__name__": "readme"})
    printed = capsys.readouterr().out.split()
    assert printed[0] == "runs/py-offripp/model.pt" and (tmp_path / printed[0]).is_file()
    cov_trace, remaining_budget = float(printed[1]), float(printed[2])
    assert 0 < cov_trace < 900 and remaining_budget >= 0  # 900: the prior's trace on 900 grid points
    # running it again refuses to overwrite the finished model, and loses nothing
    with pytest.raises(ValueError, match="already holds a trained model"):
        exec(compile(blocks[0], "README.md (offline quickstart)", "exec"), {"__name__": "readme"})


def test_the_light_env_example_runs(capsys):
    blocks = [block for block in _python_blocks(TASKS)
              if "offripp/LightIntensity-v0" in block and "env.step" in block]
    assert len(blocks) == 1, "docs/tasks.md should hold one light environment example"
    exec(compile(blocks[0], "docs/tasks.md (light example)", "exec"), {"__name__": "docs"})
    cov_trace, rmse, remaining_budget, success = capsys.readouterr().out.split()
    assert 0 < float(cov_trace) < 900 and 0 < float(rmse) and float(remaining_budget) >= 0
    assert success == "True"


def test_the_fruit3d_example_runs(capsys):
    blocks = [block for block in _python_blocks(FRUIT3D) if "offripp/Fruit3D-v0" in block and "env.step" in block]
    assert len(blocks) == 1, "docs/fruit3d.md should hold one fruit3d example"
    exec(compile(blocks[0], "docs/fruit3d.md (fruit3d example)", "exec"), {"__name__": "docs"})
    rate, remaining_budget, steps = capsys.readouterr().out.split()
    assert 0 < float(rate) <= 1 and 0 <= float(remaining_budget) < 0.05 and int(steps) > 0
