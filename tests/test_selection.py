"""Picking a model on held-out instances (offripp.eval.selection): hand-computed ratios."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _helpers import load_script

from offripp.eval.results import EpisodeResult, write_results_csv
from offripp.eval.selection import rank_methods
from offripp.nets.checkpoint import save_checkpoint

ROOT = Path(__file__).resolve().parent.parent


def row(method: str, budget: float, seed: int, trace: float) -> EpisodeResult:
    return EpisodeResult(method=method, budget=budget, episode=seed, seed=seed, cov_trace=trace, rmse=0.1,
                         success=True, planning_time_s=0.1, steps=10, env_time_s=0.01, path_length=1.0,
                         remaining_budget=0.0, episode_return=0.0)


def table() -> list[EpisodeResult]:
    # reference: budget 6 means 20, budget 10 means 4
    rows = [row("raor:iterations=1", 6, 1, 18), row("raor:iterations=1", 6, 2, 22),
            row("raor:iterations=1", 10, 1, 3), row("raor:iterations=1", 10, 2, 5)]
    # a: 30 / 20 = 1.5 at B6, 4 / 4 = 1.0 at B10 -> 1.25; b: 20 / 20 = 1.0, 6 / 4 = 1.5 -> 1.25 (tie: by name);
    # c: 22 / 20 = 1.1, 4.4 / 4 = 1.1 -> 1.1 (best, though its B = 6 cell is worse than b's)
    for name, cells in {"bc:a.pt": (30, 30, 4, 4), "bc:b.pt": (20, 20, 6, 6), "bc:c.pt": (21, 23, 4.4, 4.4)}.items():
        rows += [row(name, 6, 1, cells[0]), row(name, 6, 2, cells[1]), row(name, 10, 1, cells[2]),
                 row(name, 10, 2, cells[3])]
    return rows


def test_the_lowest_mean_ratio_to_the_reference_wins() -> None:
    ranked = rank_methods(table(), table(), "raor:iterations=1", prefix="bc:")
    assert [c.method for c in ranked] == ["bc:c.pt", "bc:a.pt", "bc:b.pt"]
    assert [c.ratio for c in ranked] == pytest.approx([1.1, 1.25, 1.25])
    assert ranked[0].by_budget == pytest.approx({6: 22.0, 10: 4.4})


def test_other_instances_or_a_missing_reference_are_refused() -> None:
    rows = table() + [row("bc:d.pt", 6, 1, 1.0)]  # one instance only
    with pytest.raises(ValueError, match="other instances"):
        rank_methods(rows, table(), "raor:iterations=1", prefix="bc:")
    with pytest.raises(ValueError, match="no rows of"):
        rank_methods(table(), table(), "raor:iterations=8")
    with pytest.raises(ValueError, match="no method starting"):
        rank_methods(table(), table(), "raor:iterations=1", prefix="offripp:")


def test_the_script_prints_the_pick(tmp_path: Path) -> None:
    write_results_csv(table(), tmp_path / "results.csv")
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "best_method.py"), str(tmp_path / "results.csv"),
                          "--reference", str(tmp_path / "results.csv"), "--reference-method", "raor:iterations=1",
                          "--prefix", "bc:"], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "c.pt" and "1.100" in out.stderr


def test_fruit3d_results_are_refused() -> None:
    fruit = [EpisodeResult(**{**row("bc:a.pt", 8, 1, 30.0).__dict__, "detection_rate": 0.5})]
    with pytest.raises(ValueError, match="detection rate"):
        rank_methods(fruit, table(), "raor:iterations=1", prefix="bc:")


def test_the_script_copies_the_pick_once_with_its_record(tmp_path: Path) -> None:
    write_results_csv(table(), tmp_path / "results.csv")
    for name in ("a", "b", "c"):  # stand-ins for snapshots
        save_checkpoint({"model": {"w": torch.full((3,), float(ord(name)))}, "snapshot": True}, tmp_path / f"{name}.pt")
    rows = [r.__class__(**{**r.__dict__, "method": r.method.replace("bc:", f"bc:{tmp_path}/")}) for r in table()]
    write_results_csv(rows, tmp_path / "candidates.csv")
    command = [sys.executable, str(ROOT / "scripts" / "best_method.py"), str(tmp_path / "candidates.csv"),
               "--reference", str(tmp_path / "results.csv"), "--reference-method", "raor:iterations=1",
               "--prefix", "bc:", "--copy-to", str(tmp_path / "pick")]
    out = subprocess.run(command, capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == str(tmp_path / "c.pt")
    copied = (tmp_path / "pick" / "model.pt").read_bytes()
    assert copied == (tmp_path / "c.pt").read_bytes()
    record = json.loads((tmp_path / "pick" / "pick.json").read_text())
    assert record["source"] == str(tmp_path / "c.pt")
    assert record["sha256"] == hashlib.sha256(copied).hexdigest()
    assert record["held_out_cov_trace"] == pytest.approx({"6": 22.0, "10": 4.4})
    assert [entry["method"].rsplit("/", 1)[1] for entry in record["ranking"]] == ["c.pt", "a.pt", "b.pt"]
    # a pick is kept once made: a later ranking with another winner does not replace it, and
    # stdout names the kept pick
    better = [r.__class__(**{**r.__dict__, "cov_trace": 1.0}) if r.method.endswith("/a.pt") else r for r in rows]
    write_results_csv(better, tmp_path / "candidates.csv")
    out = subprocess.run(command, capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == str(tmp_path / "c.pt") and "keeps its pick" in out.stderr
    assert (tmp_path / "pick" / "model.pt").read_bytes() == copied


def test_a_pick_that_does_not_beat_the_student_it_started_from_is_not_copied(tmp_path: Path) -> None:
    write_results_csv(table(), tmp_path / "results.csv")
    save_checkpoint({"model": {}, "snapshot": True}, tmp_path / "c.pt")
    rows = [r.__class__(**{**r.__dict__, "method": r.method.replace("bc:", f"bc:{tmp_path}/")}) for r in table()]
    write_results_csv(rows, tmp_path / "candidates.csv")
    command = [sys.executable, str(ROOT / "scripts" / "best_method.py"), str(tmp_path / "candidates.csv"),
               "--reference", str(tmp_path / "results.csv"), "--reference-method", "raor:iterations=1",
               "--prefix", "bc:", "--copy-to", str(tmp_path / "pick"), "--must-beat", str(tmp_path / "old.json")]
    # the winner c.pt has ratio 1.1 (test_the_script_prints_the_pick): a student at 1.05 stays
    (tmp_path / "old.json").write_text(json.dumps({"source": "old.pt", "ranking": [{"method": "bc:old.pt",
                                                                                     "ratio": 1.05}]}))
    out = subprocess.run(command, capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "old.pt" and "nothing copied" in out.stderr
    assert not (tmp_path / "pick").exists()
    # one at 1.2 is beaten: the winner is copied
    (tmp_path / "old.json").write_text(json.dumps({"source": "old.pt", "ranking": [{"method": "bc:old.pt",
                                                                                     "ratio": 1.2}]}))
    out = subprocess.run(command, capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == str(tmp_path / "c.pt") and (tmp_path / "pick" / "pick.json").is_file()


def test_the_checkpoint_of_an_unfinished_training_is_never_picked(tmp_path: Path) -> None:
    rows = [r.__class__(**{**r.__dict__, "method": r.method.replace("bc:c.pt", f"bc:{tmp_path}/run")})
            for r in table()]
    write_results_csv(rows, tmp_path / "candidates.csv")
    save_checkpoint({"model": {}, "complete": False, "training": {}}, tmp_path / "run" / "model.pt")
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "best_method.py"), str(tmp_path / "candidates.csv"),
                          "--reference", str(tmp_path / "candidates.csv"), "--reference-method", "raor:iterations=1",
                          "--prefix", "bc:", "--copy-to", str(tmp_path / "pick")], capture_output=True, text=True,
                         cwd=ROOT)
    assert out.returncode != 0 and "unfinished training" in out.stderr
    assert not (tmp_path / "pick" / "pick.json").exists()


def _model_card_script():
    return load_script("model_card")


def test_a_shipped_pick_must_be_the_recorded_weights_of_the_named_run(tmp_path: Path) -> None:
    card = _model_card_script()
    run, other = tmp_path / "runs" / "bc" / "a", tmp_path / "runs" / "bc" / "b"
    for folder in (run, other):
        save_checkpoint({"model": {}, "snapshot": True}, folder / "snapshots" / "step0000400.pt")
    pick = tmp_path / "pick"

    def picked(source: Path, digest: str | None = None) -> None:
        pick.mkdir(exist_ok=True)
        (pick / "model.pt").write_bytes(source.read_bytes())
        digest = digest or hashlib.sha256(source.read_bytes()).hexdigest()
        (pick / "pick.json").write_text(json.dumps({"source": str(source), "sha256": digest}))

    picked(run / "snapshots" / "step0000400.pt")
    assert card.read_pick(pick, run)["source"].endswith("step0000400.pt")
    with pytest.raises(SystemExit, match="not from the run"):
        card.read_pick(pick, other)
    with pytest.raises(SystemExit, match="not from the run"):  # the folder above the run is not the run
        card.read_pick(pick, run.parent)
    picked(run / "snapshots" / "step0000400.pt", digest="0" * 64)
    with pytest.raises(SystemExit, match="SHA-256 differs"):
        card.read_pick(pick, run)
    # a finished model picked from its run folder
    save_checkpoint({"model": {}, "complete": True}, run / "model.pt")
    picked(run / "model.pt")
    assert card.read_pick(pick, run)["source"] == str(run / "model.pt")
    with pytest.raises(SystemExit, match="not from the run"):
        card.read_pick(pick, run.parent)
    assert card.run_of_pick(Path("runs/bc/a/elsewhere.pt")) is None
