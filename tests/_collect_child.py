"""Helper for the dataset tests: run one collection in a separate process (to be killed).

Usage: python tests/_collect_child.py OUT_DIR CONFIG_JSON

:func:`kill_after_first_shard` starts it and SIGKILLs it once the manifest lists a finished
shard (the light and the fruit3d resume tests); the child waits there to be killed.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
from pathlib import Path

from offripp.config import CollectConfig
from offripp.collect import collect


def kill_after_first_shard(directory: Path, config: CollectConfig, timeout: float = 120.0) -> None:
    """Collect ``config`` into ``directory`` in a child process and SIGKILL it once a shard is
    entered in the manifest. The child stops itself right after writing that manifest and says
    so on stdout, so it is killed at that point on any machine, however fast or loaded."""
    child = subprocess.Popen([sys.executable, __file__, str(directory), json.dumps(config.to_dict())],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([child.stdout], [], [], timeout)
        line = child.stdout.readline() if ready else ""
        assert line.strip() == "stopped after a shard", (line, child.poll())
        assert child.poll() is None
        os.kill(child.pid, signal.SIGKILL)
    finally:
        if child.poll() is None:
            child.kill()
        child.communicate()
    assert child.returncode == -signal.SIGKILL


def _stop_after_the_first_shard() -> None:
    """In the child: once a manifest listing a shard is written, say so and wait to be killed."""
    import offripp.collect as collect_module

    write = collect_module.write_manifest

    def write_then_stop(directory, manifest):
        write(directory, manifest)
        if manifest["shards"] and not manifest["complete"]:
            print("stopped after a shard", flush=True)
            while True:
                signal.pause()

    collect_module.write_manifest = write_then_stop


if __name__ == "__main__":
    _stop_after_the_first_shard()
    collect(CollectConfig.from_dict(json.loads(sys.argv[2])), sys.argv[1], progress=False)
