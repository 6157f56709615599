"""sb3_adt.plots: each picture is a PNG of the figure's size, drawn from what the model actually proposed."""

import json

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("matplotlib")
import matplotlib.image  # noqa: E402

from sb3_adt import GADT, VADT  # noqa: E402
from sb3_adt.plots import (  # noqa: E402
    plot_learning_curves,
    plot_subgoals,
    plot_value_prompt,
    rollout_subgoals,
    value_prompt_along,
)


@pytest.fixture(scope="module")
def gadt_umaze(tmp_path_factory):
    from sb3_adt.datasets import make_pointmaze_dataset

    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(tmp_path_factory.mktemp("minari")))
        dataset = make_pointmaze_dataset("umaze", n_steps=3000, episode_length=150)
        model = GADT(dataset=dataset, critic_steps=30, critic_batch_size=64, batch_size=8, context_len=4,
                     way_steps=10, warmup_steps=2, seed=0, policy_kwargs=dict(d_model=16, n_layers=1))  # fmt: skip
        model.learn(3)
        yield model, dataset


@pytest.fixture(scope="module")
def vadt_pendulum(tmp_path_factory):
    from sb3_adt.datasets.pendulum import make_pendulum_dataset

    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(tmp_path_factory.mktemp("minari")))
        dataset = make_pendulum_dataset("sb3_adt/pendulum-plots-v0", n_episodes=3, seed=0)
        model = VADT(dataset=dataset, critic_steps=30, critic_batch_size=64, batch_size=8, context_len=4,
                     warmup_steps=2, reward_scale=0.1, reward_shift=0.5, value_prompt_scale=0.1, seed=0,
                     policy_kwargs=dict(d_model=16, n_layers=1))  # fmt: skip
        model.learn(3)
        yield model, dataset


def _png_shape(path):
    assert path.is_file() and path.stat().st_size > 1000
    return matplotlib.image.imread(path).shape[:2]


def test_plot_subgoals_writes_the_maze_picture_of_a_gadt_rollout(gadt_umaze, tmp_path):
    model, dataset = gadt_umaze
    env = dataset.recover_environment(eval_env=True)
    path = tmp_path / "subgoals.png"
    plot_subgoals(model, env, path=path, max_steps=40, every=5, dpi=50)
    assert _png_shape(path) == (round(5.5 * 50), round(5.5 * 50))
    env.close()


def test_the_drawn_subgoals_are_the_prompts_the_transformer_followed(gadt_umaze):
    """Each subgoal is the goal point of the prompt in the context at that step, in the maze's x, y."""
    import torch as th

    model, dataset = gadt_umaze
    env = dataset.recover_environment(eval_env=True)
    rollout = rollout_subgoals(model, env, seed=3, max_steps=12)
    assert rollout["subgoals"].shape == (12, 2) and rollout["positions"].shape == (13, 2)
    # The same prompt from the policy's high level on the first observation.
    observation, _ = env.reset(seed=3)
    obs = {k: th.as_tensor(v[None], dtype=th.float32) for k, v in observation.items()}
    policy = model.policy
    with th.no_grad():
        prompt = policy.observation_prompt(obs, policy.obs_to_state(obs))
        point = policy.prompt_goal_point(prompt) * policy.goal_std + policy.goal_mean
    np.testing.assert_allclose(rollout["subgoals"][0], point[0].numpy(), rtol=1e-5, atol=1e-5)
    env.close()


def test_plot_value_prompt_writes_v_beside_the_returns_of_a_dataset_episode(vadt_pendulum, tmp_path):
    model, dataset = vadt_pendulum
    episode = next(dataset.iterate_episodes())
    path = tmp_path / "value.png"
    plot_value_prompt(model, episode, path=path, dpi=50)
    assert _png_shape(path) == (round(3.8 * 50), round(7.0 * 50))
    import matplotlib.pyplot as plt
    import torch as th

    t = len(episode.rewards)
    fig = plot_value_prompt(model, episode)
    value_line, returns_line = fig.axes[0].get_lines()
    plt.close(fig)
    assert len(value_line.get_ydata()) == len(returns_line.get_ydata()) == t
    # The drawn V is the prompt the policy feeds its transformer, from the episode's own observations, unscaled.
    policy = model.policy
    with th.no_grad():
        obs = th.as_tensor(episode.observations[:-1], dtype=th.float32)
        prompt = policy.observation_prompt(obs, policy.obs_to_state(obs))[:, 0].numpy()
    np.testing.assert_allclose(value_line.get_ydata() * model.value_prompt_scale, prompt, rtol=1e-5, atol=1e-6)
    # The drawn return is the discounted sum of the critic's rewards (scaled by 0.1, shifted by 0.5) from each step
    # on, summed here.
    scaled = episode.rewards * 0.1 + 0.5
    returns = [sum(model.gamma**k * r for k, r in enumerate(scaled[i:])) for i in range(t)]
    np.testing.assert_allclose(returns_line.get_ydata(), returns, rtol=1e-6)


def test_plot_value_prompt_rolls_out_on_an_env_and_refuses_both_sources(vadt_pendulum, tmp_path):
    model, dataset = vadt_pendulum
    env = gym.make("Pendulum-v1", max_episode_steps=15)
    along = value_prompt_along(model, env=env)
    assert along["value"].shape == (15,)
    plot_value_prompt(model, env=env, path=tmp_path / "rollout.png", dpi=40)
    assert _png_shape(tmp_path / "rollout.png") == (round(3.8 * 40), round(7.0 * 40))
    with pytest.raises(ValueError, match="either a dataset episode"):
        value_prompt_along(model, next(dataset.iterate_episodes()), env=env)


def test_plot_learning_curves_reads_a_benchmark_folder(tmp_path):
    runs = [
        {"algorithm": a, "dataset": "stitch", "seed": s, "steps": [10, 20], "normalized": [v, v + 5],
         "mean_returns": [0.0, 1.0], "error": None}
        for a, v in (("vadt", 50.0), ("dt", 20.0)) for s in (0, 1)
    ]  # fmt: skip
    (tmp_path / "results.json").write_text(json.dumps(runs))
    fig = plot_learning_curves(tmp_path, path=tmp_path / "curves.png", dpi=40)
    assert _png_shape(tmp_path / "curves.png") == (round(3.6 * 40), round(5 * 40))
    labels = [line.get_label() for line in fig.axes[0].get_lines()]
    assert labels == ["vadt (2)", "dt (2)"]


def test_an_algorithm_keeps_its_color_in_every_panel(tmp_path):
    # pointmaze has G-ADT where hopper has DT: by plotting order they would share a color.
    runs = [
        {"algorithm": a, "dataset": d, "seed": 0, "steps": [10, 20], "normalized": [1.0, 2.0],
         "mean_returns": [0.0, 1.0], "error": None}
        for d, algorithms in (("hopper", ("vadt", "dt")), ("pointmaze", ("vadt", "gadt", "dt"))) for a in algorithms
    ]  # fmt: skip
    fig = plot_learning_curves(runs, path=tmp_path / "curves.png", dpi=40)
    colors = [{line.get_label().split()[0]: line.get_color() for line in ax.get_lines()} for ax in fig.axes[:2]]
    assert colors[0]["dt"] == colors[1]["dt"] and colors[0]["vadt"] == colors[1]["vadt"]
    assert len(set(colors[1].values())) == 3
