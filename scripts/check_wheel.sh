#!/usr/bin/env bash
# Builds the wheel, installs it into a fresh virtual environment outside the checkout and
# evaluates a shipped policy from there: the installed package must find its policies
# without the repository's models/ folder.
# Usage: bash scripts/check_wheel.sh   (uses .venv's pip to build; leaves nothing behind)
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$PWD
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
PYTHON=${PYTHON:-python3}
.venv/bin/pip wheel --quiet --no-deps --no-build-isolation --wheel-dir "$WORK/dist" . 2>&1 | grep -v "^WARNING: Location" || true
WHEEL=$(ls "$WORK"/dist/offripp-*.whl)
"$PYTHON" -m venv "$WORK/venv"
# The pinned CPU build first (see install.sh), then the wheel and its dependencies.
"$WORK/venv/bin/pip" install --quiet --disable-pip-version-check "torch==2.13.0" 2>&1 | grep -v "^WARNING: Location" || true
"$WORK/venv/bin/pip" install --quiet --disable-pip-version-check "$WHEEL" 2>&1 | grep -v "^WARNING: Location" || true
cd "$WORK"  # outside the checkout: nothing of the repository is importable or readable from here
"$WORK/venv/bin/python" - "$REPO" <<'PY'
import sys
from pathlib import Path
import offripp.shipped as shipped
repo = Path(sys.argv[1]).resolve()
assert repo not in Path(shipped.__file__).resolve().parents, f"offripp imported from the checkout: {shipped.__file__}"
folder = shipped.models_dir()
assert folder == shipped.PACKAGE_MODELS, folder
for name, relative in shipped.NAMED_POLICIES.items():
    assert (folder / relative).is_file(), (name, folder / relative)
print(f"wheel: {len(list(folder.rglob('*.pt')))} policies in {folder}")
from offripp.eval.paired import PUBLISHED_DIR, load_published
assert repo not in PUBLISHED_DIR.parents and load_published("generalization_analysis", 8.0, "greedy_400_20") is not None
PY
# The ROS package of `offripp ros-node` ships with executable node wrappers (roslaunch runs them).
"$WORK/venv/bin/python" -c "
import os, offripp.deploy as d
ros = os.path.join(os.path.dirname(d.__file__), 'offripp_ros')
assert os.path.isfile(os.path.join(ros, 'package.xml')) and os.path.isfile(os.path.join(ros, 'launch', 'sim.launch')), ros
assert all(os.access(os.path.join(ros, 'nodes', n), os.X_OK) for n in ('planner_node', 'sim_robot_node')), ros
"
"$WORK/venv/bin/offripp" evaluate --methods catnipp:expert catnipp:models/light/catnipp-medium.pt --budgets 4 \
  --episodes 1 --nodes 100 --no-pictures --quiet --out "$WORK/eval"
grep -q "catnipp:expert" "$WORK/eval/summary.md"
# A shipped offline-trained run, by its documented path, from the wheel.
"$WORK/venv/bin/offripp" evaluate --methods offripp:models/offripp/light-expert --budgets 4 --episodes 1 --nodes 100 \
  --no-pictures --quiet --out "$WORK/eval-offripp"
grep -q "offripp:models/offripp/light-expert" "$WORK/eval-offripp/summary.md"
"$WORK/venv/bin/offripp" collect --behaviour expert --episodes 2 --nodes 50 --workers 1 --out "$WORK/data" --quiet
echo "wheel check passed: $(basename "$WHEEL") ($(du -h "$WHEEL" | cut -f1)) evaluates and collects with its shipped policies"
