"""offripp.io: atomic writes leave the old file or the new one; a folder held by one process
is refused to another with the holder's pid, and freed by the kernel however the holder ends
(kill -9 included), so a stale lock file never blocks a resume."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from offripp.io import LOCK_FILE, FolderBusyError, atomic_write, atomic_write_bytes, exclusive_folder

HOLDER = """
import sys, time
from offripp.io import exclusive_folder
with exclusive_folder(sys.argv[1], "tests"):
    print("held", flush=True)
    time.sleep(120)
"""


def _hold(folder: Path) -> subprocess.Popen:
    child = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder)], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "held"
    return child


def test_a_held_folder_is_refused_with_the_holders_pid_until_the_holder_is_killed(tmp_path):
    folder = tmp_path / "run"
    child = _hold(folder)
    try:
        with pytest.raises(FolderBusyError, match=rf"pid {child.pid}\) tests it"):
            with exclusive_folder(folder):
                pass
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    assert (folder / LOCK_FILE).exists()  # a killed holder leaves the file behind, not the lock
    with exclusive_folder(folder) as held:
        assert held == folder
        assert (folder / LOCK_FILE).read_text().split()[0] == str(os.getpid())
    assert not (folder / LOCK_FILE).exists()  # a folder nobody holds has no lock file


def test_one_process_takes_a_folder_again_after_leaving_it_and_others_after_it(tmp_path):
    folder = tmp_path / "data" / "nested"
    with exclusive_folder(folder):
        assert folder.is_dir()
    with exclusive_folder(folder):
        pass
    child = _hold(folder)  # free again for another process
    child.send_signal(signal.SIGTERM)
    child.wait(timeout=30)


def test_an_atomic_write_that_fails_leaves_the_old_file(tmp_path):
    target = atomic_write_bytes(tmp_path / "f.bin", b"old")

    def broken(handle):
        handle.write(b"half of the new")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(target, broken)
    assert target.read_bytes() == b"old"
    assert [path.name for path in tmp_path.iterdir()] == ["f.bin"]
