"""Rendering and plotting: frames, env.render(), PNG/GIF output and the quality-vs-time plot."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from PIL import Image

from offripp.envs.light import Instance, LightIntensityEnv
from offripp.envs.light.render import grid_image, render_frame
from offripp.eval.plots import budget_bin_means, dataset_figure, plot_episode, plot_quality_vs_time, save_gif
from offripp.planners.greedy import GreedyPlanner


@pytest.fixture(scope="module")
def episode():
    """A small env and the frames of its first few greedy steps (rendered once per module)."""
    inst = Instance.sample(101, 60, budget=3, start=(0, 0), destination=(1, 1))
    env = LightIntensityEnv.from_instance(inst, render_mode="rgb_array")
    obs, _ = env.reset()
    planner = GreedyPlanner()
    planner.reset(obs, env)
    frames = [render_frame(env, title="greedy")]
    for _ in range(3):
        obs, _, terminated, truncated, _ = env.step(planner.act(obs))
        frames.append(render_frame(env, title="greedy"))
        if terminated or truncated:
            break
    return env, frames


def test_frame_shape_dtype_and_fixed_size(episode):
    env, frames = episode
    assert len(frames) == 4
    for frame in frames:
        assert frame.dtype == np.uint8
        assert frame.ndim == 3 and frame.shape[2] == 3
        assert frame.shape == frames[0].shape
        assert frame.flags.c_contiguous
    height, width, _ = frames[0].shape
    assert width > 2 * height > 200
    # Not a blank canvas.
    assert frames[0].std() > 10


def test_frames_after_different_states_differ(episode):
    env, frames = episode
    assert env.gp.count > 0, "the greedy moves should have taken measurements"
    for before, after in zip(frames, frames[1:]):
        assert np.any(before != after)
    # Same state, same picture (deterministic rendering).
    assert np.array_equal(render_frame(env, title="greedy"), frames[-1])


def test_env_render_returns_frame(episode):
    env, frames = episode
    image = env.render()
    assert isinstance(image, np.ndarray)
    assert image.shape == frames[0].shape and image.dtype == np.uint8


def test_render_before_reset_raises():
    env = LightIntensityEnv(num_nodes=30, render_mode="rgb_array")
    with pytest.raises(RuntimeError):
        render_frame(env)


def test_grid_image_orientation():
    # x-major grid (index = 30 i + j, x = axis[i], y = axis[j]) -> image[row = y, col = x].
    side = 30
    i, j = np.meshgrid(np.arange(side), np.arange(side), indexing="ij")
    values = (10 * i + j).ravel().astype(float)  # x dominates
    image = grid_image(values)
    assert image.shape == (side, side)
    assert image[0, side - 1] == 10 * (side - 1)  # bottom row (y = 0), right column (x = 1)
    assert image[side - 1, 0] == side - 1  # top row (y = 1), left column (x = 0)


def test_plot_episode_writes_png(episode, tmp_path):
    env, _ = episode
    path = plot_episode(env, tmp_path / "sub" / "episode.png", title="greedy")
    assert path == tmp_path / "sub" / "episode.png" and path.is_file()
    with Image.open(path) as image:
        assert image.format == "PNG"
        assert image.size[0] > 2 * image.size[1] > 200


def test_save_gif_frame_count(episode, tmp_path):
    _, frames = episode
    path = save_gif(frames, tmp_path / "episode.gif", fps=5)
    with Image.open(path) as image:
        assert image.format == "GIF"
        assert image.n_frames == len(frames)
        assert image.size == (frames[0].shape[1], frames[0].shape[0])
        durations = []
        for index in range(image.n_frames):
            image.seek(index)
            durations.append(image.info["duration"])
    assert durations[:-1] == [200] * (len(frames) - 1)
    assert durations[-1] > durations[0]


def test_save_gif_rejects_bad_frames(episode, tmp_path):
    _, frames = episode
    with pytest.raises(ValueError):
        save_gif([], tmp_path / "empty.gif")
    with pytest.raises(ValueError):
        save_gif([frames[0], frames[0][:-1]], tmp_path / "misaligned.gif")
    with pytest.raises(ValueError):
        save_gif([frames[0].astype(np.float32)], tmp_path / "float.gif")


def test_plot_quality_vs_time(tmp_path):
    rng = np.random.default_rng(0)
    rows = [
        {"method": method, "budget": budget, "cov_trace": float(rng.uniform(1, 30)),
         "planning_time_s": scale * budget * float(rng.uniform(0.5, 1.5)), "seed": seed}
        for method, scale in (("greedy", 1e-3), ("raor-100", 0.5), ("raor-1000", 5.0))
        for budget in (6.0, 8.0)
        for seed in range(3)
    ]
    rows.append({"method": "greedy", "budget": 6.0, "cov_trace": float("nan"), "planning_time_s": 0.1})
    path = plot_quality_vs_time(rows, tmp_path / "quality.png")
    with Image.open(path) as image:
        assert image.format == "PNG"
    with pytest.raises(ValueError):
        plot_quality_vs_time([], tmp_path / "none.png")


def test_table_vs_paper_draws_each_cell_where_its_numbers_are(tmp_path):
    from offripp.eval.plots import plot_table_vs_paper, table_vs_paper_figure

    records = [  # two blocks; one cell without a paper number, one without ours (not trained yet)
        {"dataset": "expert", "model": "OffRIPP", "budget": 6.0, "mean_cov_trace": 20.5, "paper_mean": 23.28},
        {"dataset": "expert", "model": "OffRIPP", "budget": 8.0, "mean_cov_trace": 8.4, "paper_mean": 7.83},
        {"dataset": "expert", "model": "BC", "budget": 6.0, "mean_cov_trace": "", "paper_mean": 30.84},
        {"dataset": "solver", "model": "RAOr (16)", "budget": 6.0, "mean_cov_trace": 11.0, "paper_mean": ""},
    ]
    fig = table_vs_paper_figure(records)
    expert, solver = fig.axes
    assert [t.get_text() for t in expert.get_xticklabels()] == ["OffRIPP", "BC"]
    assert expert.get_yscale() == "log" and solver.get_title() == "non-learning solvers"
    points = sorted((line.get_marker(), round(float(line.get_ydata()[0]), 2)) for line in expert.lines
                    if line.get_marker() in ("o", "D"))
    assert points == [("D", 7.83), ("D", 23.28), ("D", 30.84), ("o", 8.4), ("o", 20.5)]
    # a gap line joins ours and the paper's only where both exist
    gaps = [sorted(map(float, line.get_ydata())) for line in expert.lines if line.get_linestyle() == "-"]
    assert sorted(gaps) == [[7.83, 8.4], [20.5, 23.28]]
    assert [float(line.get_ydata()[0]) for line in solver.lines] == [11.0]
    with Image.open(plot_table_vs_paper(records, tmp_path / "t.png")) as image:
        assert image.format == "PNG"
    with pytest.raises(ValueError):
        table_vs_paper_figure([])


def test_budget_bin_means_by_hand():
    # two bins over [6, 8]: edges 6, 7, 8; the largest budget (8) falls in the last bin
    centres, means = budget_bin_means(np.array([6.0, 6.5, 7.5, 8.0]), np.array([1.0, 3.0, 10.0, 20.0]), 2)
    assert centres.tolist() == [6.5, 7.5] and means.tolist() == [2.0, 15.0]
    # an empty bin is left out; a non-finite value is left out of its bin's mean
    centres, means = budget_bin_means(np.array([6.0, 6.1, 8.0]), np.array([4.0, np.nan, 2.0]), 4)
    assert centres.tolist() == [6.25, 7.75] and means.tolist() == [4.0, 2.0]
    # one budget: one point at it
    centres, means = budget_bin_means(np.array([7.0, 7.0]), np.array([1.0, 2.0]), 8)
    assert centres.tolist() == [7.0] and means.tolist() == [1.5]


def test_dataset_figure_draws_every_episode_and_marks_the_unfinished_ones():
    columns = {"budget": np.array([6.0, 6.5, 7.0, 7.5, 8.0]), "terminated": np.array([True, True, False, True, True]),
               "final_cov_trace": np.array([9.0, 8.0, 50.0, 0.0, 5.0]),  # a 0 cannot go on the log axis
               "final_rmse": np.array([0.1, 0.09, 0.3, 0.07, np.nan]),
               "length": np.array([60, 61, 256, 62, 70]), "return": np.array([4.0, 4.1, -9.0, 4.3, 4.6])}
    fig = dataset_figure(columns, "final_rmse", "final RMSE", unfinished_label="did not reach the destination",
                         title="t", bins=2)
    trace, metric, lengths, returns = fig.axes
    # (finished, unfinished) points per panel: the trace drops its 0, the metric its nan
    assert [len(c.get_offsets()) for c in trace.collections] == [3, 1]
    assert [len(c.get_offsets()) for c in metric.collections] == [3, 1]
    assert "did not reach the destination (1)" in [t.get_text() for t in trace.get_legend().get_texts()]
    assert trace.get_yscale() == "log" and metric.get_yscale() == "linear"
    # the bin means of the trace's points: [6, 7) holds 9 and 8; [7, 8] holds 50 (at the edge 7) and 5
    line = trace.get_lines()[0]
    assert list(line.get_xdata()) == [6.5, 7.5] and list(line.get_ydata()) == [8.5, 27.5]
    assert sum(p.get_height() for p in lengths.patches) == 5 and sum(p.get_height() for p in returns.patches) == 5
    with pytest.raises(ValueError, match="no episodes"):
        dataset_figure({key: np.empty(0) for key in columns}, "final_rmse", "final RMSE")


def test_env_checker_with_render():
    from gymnasium.utils.env_checker import check_env

    env = LightIntensityEnv(num_nodes=40, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3


def test_log_axis_labels_thin_out_over_many_decades():
    """Minor ticks of a log Tr(P) axis: all labelled over up to 1.5 decades (10-70: 30 too),
    only the 2s and 5s beyond (3-800: 20, 50, 200, not 30 or 300)."""
    from offripp.eval.plots import _minor_log_label

    assert [_minor_log_label(v, (10.0, 70.0)) for v in (20.0, 30.0, 60.0)] == ["20", "30", "60"]
    assert [_minor_log_label(v, (3.0, 800.0)) for v in (5.0, 20.0, 30.0, 200.0, 300.0, 500.0)] == \
        ["5", "20", "", "200", "", "500"]
