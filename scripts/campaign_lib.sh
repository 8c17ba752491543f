# Shared by the campaign scripts (scripts/*_campaign.sh), sourced from the repository root after
# PYTHON is set: whether a training or a collection is done.

finished() {  # RUN_DIR: true when RUN_DIR/model.pt is a finished training
    "$PYTHON" - "$1" <<'EOF'
import sys
from pathlib import Path

from offripp.nets.checkpoint import load_checkpoint, training_finished

model = Path(sys.argv[1]) / "model.pt"
sys.exit(0 if model.is_file() and training_finished(load_checkpoint(model)) else 1)
EOF
}

complete() {  # DATASET_DIR: true when its manifest says complete
    "$PYTHON" -c 'import json, sys; sys.exit(0 if json.load(open(sys.argv[1]))["complete"] else 1)' \
        "$1/manifest.json" 2>/dev/null
}
