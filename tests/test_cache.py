"""The optional state cache: identical batches, resumable builds, damaged or stale caches refused."""

import shutil
from dataclasses import fields

import numpy as np
import pytest
import torch

from offripp.cli import main
from offripp.data.cache import cache_path
from offripp.data.codecs import build_cache
from offripp.data.reader import DatasetError, OfflineDataset, validate_dataset
from offripp.data.sequences import dataset_sequences
from offripp.nets.batch import episode_batches


@pytest.fixture
def cached_copy(tiny_greedy_dataset, tmp_path):
    directory = tmp_path / "data"
    shutil.copytree(tiny_greedy_dataset, directory)
    dataset = OfflineDataset(directory)
    result = build_cache(dataset, progress=False)
    assert result["shards"] == len(dataset.shards) and result["states"] == dataset.num_transitions + len(dataset)
    return dataset


def assert_batches_equal(first, second):
    assert len(first) == len(second) > 0
    for a, b in zip(first, second):
        assert a.keys() == b.keys()
        for key in a:
            if a[key] is None:
                assert b[key] is None, key
            else:
                assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), key


@pytest.mark.parametrize("batch_size, buffer, seed", [(7, 3, 0), (64, None, 1), (5, 1, 2)])
def test_cached_transition_batches_equal_the_replayed_ones(cached_copy, batch_size, buffer, seed):
    def batches(use_cache):
        return list(cached_copy.iter_transitions(batch_size, seed=seed, buffer_episodes=buffer,
                                                 use_cache=use_cache))

    assert_batches_equal(batches(False), batches(True))
    assert_batches_equal(batches(False), batches(None))  # the default reads the cache when it is there


def test_cached_episode_sequences_equal_the_replayed_ones(cached_copy):
    replayed = list(episode_batches(dataset_sequences(cached_copy, epoch=1, seed=3, use_cache=False), 20))
    cached = list(episode_batches(dataset_sequences(cached_copy, epoch=1, seed=3, use_cache=True), 20))
    lazy = list(episode_batches(dataset_sequences(cached_copy, epoch=1, seed=3, lazy=True), 20))
    for other in (cached, lazy):
        assert len(other) == len(replayed) > 0
        for a, b in zip(replayed, other):
            for field in fields(a.x):
                x, y = getattr(a.x, field.name), getattr(b.x, field.name)
                assert (x is None and y is None) or torch.equal(x, y), field.name
            for name in ("actions", "rewards", "step_valid", "terminated", "lengths"):
                assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_build_cache_resumes_and_rebuilds(cached_copy):
    assert build_cache(cached_copy, progress=False)["shards"] == 0  # everything cached already
    first = cached_copy.shards[0]
    cache_path(cached_copy.directory, first).unlink()
    assert build_cache(cached_copy, progress=False)["shards"] == 1
    assert build_cache(cached_copy, rebuild=True, progress=False)["shards"] == len(cached_copy.shards)


def test_a_damaged_cache_is_an_error_naming_the_file(cached_copy):
    path = cache_path(cached_copy.directory, cached_copy.shards[1])
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte inside an array: the zip CRC catches it
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=path.name):
        list(cached_copy.iter_transitions(16))
    problems = validate_dataset(cached_copy.directory)
    assert len(problems) == 1 and path.name in problems[0]
    # Replaying still works and gives the data: the shards themselves are intact.
    assert sum(len(b["action"]) for b in cached_copy.iter_transitions(16, use_cache=False)) == cached_copy.num_transitions


def test_a_truncated_cache_is_an_error(cached_copy):
    path = cache_path(cached_copy.directory, cached_copy.shards[0])
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(DatasetError, match="unreadable state cache"):
        list(dataset_sequences(cached_copy, epoch=0))


def test_a_cache_built_from_other_data_is_refused(cached_copy):
    first, second = (cache_path(cached_copy.directory, e) for e in cached_copy.shards[:2])
    shutil.copyfile(second, first)
    with pytest.raises(DatasetError, match="built from other data"):
        list(cached_copy.iter_transitions(16))


def test_requiring_a_missing_cache_is_an_error(tiny_greedy_dataset):
    dataset = OfflineDataset(tiny_greedy_dataset)
    with pytest.raises(DatasetError, match="offripp dataset cache"):
        list(dataset.iter_transitions(16, use_cache=True))
    with pytest.raises(ValueError, match="verify_encoding"):
        list(dataset.iter_transitions(16, use_cache=True, verify_encoding=True))


def test_cli_dataset_cache(tiny_greedy_dataset, tmp_path, capsys):
    directory = tmp_path / "data"
    shutil.copytree(tiny_greedy_dataset, directory)
    assert main(["dataset", "cache", str(directory), "--quiet"]) == 0
    assert "cached 2 shard(s)" in capsys.readouterr().out
    assert all(cache_path(directory, e).is_file() for e in OfflineDataset(directory).shards)
    assert main(["dataset", "validate", str(directory)]) == 0


def test_dataset_info_reports_the_cache(cached_copy, tiny_greedy_dataset):
    from offripp.data.reader import dataset_info, format_dataset_info

    info = dataset_info(cached_copy.directory)
    assert info["cached_shards"] == len(cached_copy.shards)
    assert info["cache_bytes"] == sum(cache_path(cached_copy.directory, e).stat().st_size for e in cached_copy.shards)
    plain = dataset_info(tiny_greedy_dataset)
    assert plain["cached_shards"] == 0 and "offripp dataset cache" in format_dataset_info(plain)
