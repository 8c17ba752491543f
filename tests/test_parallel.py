"""run_tasks: in this process (workers=1) the tasks see one torch thread, as worker processes do."""

import torch

from offripp.parallel import run_tasks


def _threads(tag: int) -> tuple[int, int]:
    return tag, torch.get_num_threads()


def test_in_process_tasks_run_single_threaded_and_restore_the_setting():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        results = sorted(run_tasks(_threads, [(0,), (1,), (2,)], workers=1))
        assert results == [(0, 1), (1, 1), (2, 1)]
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_worker_processes_run_single_threaded():
    results = sorted(run_tasks(_threads, [(0,), (1,)], workers=2))
    assert results == [(0, 1), (1, 1)]
