"""Helper for the dataset tests: run one collection in a separate process (to be killed).

Usage: python tests/_collect_child.py OUT_DIR CONFIG_JSON

:func:`kill_after_first_shard` starts it and SIGKILLs it once the manifest lists a finished
shard (the light and the fruit3d resume tests).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from offripp.config import CollectConfig
from offripp.collect import collect


def kill_after_first_shard(directory: Path, config: CollectConfig, timeout: float = 60.0) -> None:
    """Collect ``config`` into ``directory`` in a child process and SIGKILL it as soon as a
    shard is entered in the manifest (asserts it was still running then)."""
    from offripp.data.format import DatasetError, read_manifest

    child = subprocess.Popen([sys.executable, __file__, str(directory), json.dumps(config.to_dict())],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and child.poll() is None:
            try:
                if read_manifest(directory)["shards"]:
                    break
            except DatasetError:  # not written yet
                pass
            time.sleep(0.005)
        assert child.poll() is None, child.communicate()
        os.kill(child.pid, signal.SIGKILL)
    finally:
        if child.poll() is None:
            child.kill()
        child.communicate()
    assert child.returncode == -signal.SIGKILL


if __name__ == "__main__":
    collect(CollectConfig.from_dict(json.loads(sys.argv[2])), sys.argv[1], progress=False)
