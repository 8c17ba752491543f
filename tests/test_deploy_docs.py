"""docs/deploy.md: its robot loop runs, and every offripp command in it parses."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

from offripp.cli import build_parser

DOC = Path(__file__).resolve().parents[1] / "docs" / "deploy.md"


def test_the_robot_loop_example_runs(capsys) -> None:
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
    assert len(blocks) == 1, "docs/deploy.md should hold one Python example"
    exec(compile(blocks[0], "docs/deploy.md (robot loop)", "exec"), {"__name__": "docs"})
    assert "decisions, Tr(P)" in capsys.readouterr().out


def test_every_offripp_command_in_the_guide_parses() -> None:
    text = DOC.read_text().replace("\\\n", " ")
    commands = [line.strip() for block in re.findall(r"```bash\n(.*?)```", text, re.S)
                for line in block.splitlines() if line.strip().startswith(".venv/bin/offripp")]
    assert len(commands) >= 4
    parser = build_parser()
    for command in commands:
        parser.parse_args(shlex.split(command)[1:])
