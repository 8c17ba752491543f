"""Helper for tests/test_dataset.py: run one collection in a separate process (to be killed).

Usage: python tests/_collect_child.py OUT_DIR CONFIG_JSON
"""

from __future__ import annotations

import json
import sys

from offripp.data.collect import CollectConfig, collect

if __name__ == "__main__":
    collect(CollectConfig.from_dict(json.loads(sys.argv[2])), sys.argv[1], progress=False)
