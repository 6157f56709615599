"""
The paper's goal families on datasets of Minari's exact structures: AntMaze (the ant's x, y only in achieved_goal)
and Kitchen (goal dicts of one Box per task). What each network sees, and learn / predict / evaluate / save / load.
"""

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_adt import DT, GADT, HIQL, IQL, VADT
from sb3_adt.common.datasets import OfflineData
from sb3_adt.common.policies import HierarchicalTransformerPolicy
from sb3_adt.common.wrappers import FlattenGoalDict, recover_env
from sb3_adt.datasets.kitchen import KitchenEnvError, kitchen_env_works, make_kitchen_structured_dataset

TINY = dict(
    batch_size=8, critic_steps=3, critic_batch_size=16, warmup_steps=1, learning_rate=1e-3, seed=0,
    critic_net_arch=[16, 16],
)  # fmt: skip
TRANSFORMER = dict(policy_kwargs=dict(d_model=16, n_layers=1))
ALGORITHMS = {
    VADT: dict(context_len=4, **TRANSFORMER),
    DT: dict(context_len=4, **TRANSFORMER),
    GADT: dict(context_len=4, way_steps=5, high_level_net_arch=[16], **TRANSFORMER),
    IQL: dict(),
    HIQL: dict(way_steps=5, high_level_net_arch=[16]),
}


def tiny(algorithm, dataset, **kwargs):
    kwargs = {**TINY, **ALGORITHMS[algorithm], **kwargs}
    if algorithm is DT:
        for key in ("critic_steps", "critic_batch_size", "critic_net_arch"):
            kwargs.pop(key)
    return algorithm(dataset=dataset, **kwargs)


@pytest.fixture(scope="module")
def antmaze(minari_root):
    from sb3_adt.datasets.antmaze import make_antmaze_dataset

    return {
        maze: make_antmaze_dataset(maze, n_steps=n, seed=0, dataset_id=f"test/antmaze-{maze}-v0", n_ref_episodes=1)
        for maze, n in (("umaze", 800), ("medium", 1100))
    }


def ant_obs(data: OfflineData, row: int, xy: tuple[float, float]) -> dict[str, np.ndarray]:
    """A dataset observation with the ant moved to ``xy``: only achieved_goal changes."""
    obs = {key: data.parts[key][row].astype(np.float32) for key in ("observation", "achieved_goal", "desired_goal")}
    obs["achieved_goal"] = np.asarray(xy, dtype=np.float32)
    return obs


@pytest.mark.parametrize("algorithm", list(ALGORITHMS), ids=lambda a: a.__name__)
def test_every_network_sees_the_ants_position(antmaze, algorithm):
    """AntMaze's observation lacks the ant's x, y: moving the ant, and nothing else, must change what it does."""
    dataset = antmaze["umaze"]
    model = tiny(algorithm, dataset).learn(2, log_interval=None)
    data, policy = OfflineData.from_minari(dataset), model.policy
    assert data.observation_space["observation"].shape == (27,)
    here, there = ant_obs(data, 100, (0.0, 0.0)), ant_obs(data, 100, (4.0, 8.0))
    start = np.array([True])
    (a1, s1), (a2, s2) = model.predict(here, episode_start=start), model.predict(there, episode_start=start)
    assert np.abs(a1 - a2).max() > 1e-4, "the action ignores the ant's position"
    if algorithm in (VADT, GADT, HIQL):
        if algorithm is HIQL:  # its predict returns no state, as SB3's MLP policies: the context of the base's
            s1, s2 = (HierarchicalTransformerPolicy.predict(policy, o, None, start)[1] for o in (here, there))
        assert np.abs(s1.prompts - s2.prompts).max() > 1e-4, "the prompt ignores the ant's position"
    with th.no_grad():
        obs = [policy.obs_to_tensor(o)[0] for o in (here, there)]
        if algorithm in (VADT, IQL):
            values = [policy.critic.value(policy.obs_to_state(o)) for o in obs]
        elif algorithm in (GADT, HIQL):
            robot = [th.cat([o["observation"], o["achieved_goal"]], dim=-1).float() for o in obs]
            goal = policy.normalize_goal(obs[0]["desired_goal"].float())
            values = [policy.critic.value(policy.normalize_observation(r), goal) for r in robot]
        else:
            # DT has no critic: its one network is the transformer, and its state token must carry the position.
            assert getattr(policy, "critic", None) is None
            values = [policy.obs_to_state(o) for o in obs]
    assert (values[0] - values[1]).abs().max() > 1e-5, "the critic (DT: the state token) ignores the ant's position"


def test_gadt_subgoals_are_whole_robot_states_and_the_low_level_sees_no_goal(antmaze):
    model = tiny(GADT, antmaze["umaze"])
    policy = model.policy
    # [observation ; achieved_goal]: the subgoal carries a position, as HIQL's AntMaze subgoals do.
    assert policy.robot_keys == ("observation", "achieved_goal")
    assert policy.high_level.prompt_dim == 27 + 2
    assert policy.state_dim == 27 + 2  # pi(a | s, subgoal): no desired_goal
    with_goal = tiny(GADT, antmaze["umaze"], low_level_goal=True)
    assert with_goal.policy.state_dim == 27 + 2 + 2 and with_goal.policy.high_level.prompt_dim == 27 + 2


@pytest.mark.parametrize("maze", ["umaze", "medium"])
@pytest.mark.parametrize("algorithm", [VADT, GADT], ids=lambda a: a.__name__)
def test_antmaze_learn_predict_evaluate_save_load(antmaze, maze, algorithm, tmp_path):
    dataset = antmaze[maze]
    model = tiny(algorithm, dataset).learn(3, log_interval=None)
    env = make_vec_env(lambda: recover_env(dataset, max_episode_steps=15), n_envs=2, seed=0)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=2)
    assert np.isfinite(mean)
    model.save(tmp_path / "model.zip")
    loaded = algorithm.load(tmp_path / "model.zip", env=env)
    obs = env.reset()
    state_a = state_b = None
    for t in range(5):
        starts = np.array([t == 0] * 2)
        action_a, state_a = model.predict(obs, state_a, episode_start=starts)
        action_b, state_b = loaded.predict(obs, state_b, episode_start=starts)
        np.testing.assert_array_equal(action_a, action_b)
        obs, *_ = env.step(action_a)


# ---- Kitchen: nested goal dicts -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def kitchen(minari_root):
    return make_kitchen_structured_dataset("test/kitchen-complete-v0", n_episodes=4, episode_length=40, seed=0)


def test_kitchen_goals_are_flattened_in_gymnasiums_order(kitchen):
    data = OfflineData.from_minari(kitchen)
    tasks = list(kitchen.observation_space["desired_goal"].spaces)
    assert tasks == sorted(tasks)  # gymnasium sorts a Dict's keys: kettle, light switch, microwave, slide cabinet
    assert data.observation_space["desired_goal"].shape == (7 + 2 + 1 + 1,)
    episode = next(iter(kitchen.iterate_episodes([0])))
    for key in ("achieved_goal", "desired_goal"):
        expected = np.concatenate([episode.observations[key][task] for task in tasks], axis=1)[:-1]
        np.testing.assert_array_equal(data.parts[key][: len(expected)], expected.astype(np.float32))
        flat = [
            gym_flatten(kitchen.observation_space[key], {task: episode.observations[key][task][t] for task in tasks})
            for t in range(3)
        ]
        np.testing.assert_allclose(data.parts[key][:3], np.stack(flat), rtol=1e-6)


def gym_flatten(space, value):
    import gymnasium as gym

    return gym.spaces.flatten(space, value)


@pytest.mark.parametrize("algorithm", [VADT, GADT], ids=lambda a: a.__name__)
def test_kitchen_learn_predict_save_load(kitchen, algorithm, tmp_path):
    model = tiny(algorithm, kitchen).learn(3, log_interval=None)
    goal_dim = 11
    if algorithm is VADT:
        assert model.policy.state_dim == 59 + goal_dim + goal_dim
    else:
        assert model.policy.observation_dim == 59 + goal_dim and model.policy.goal_dim == goal_dim
    data = OfflineData.from_minari(kitchen)
    obs = {key: data.parts[key][:3] for key in ("observation", "achieved_goal", "desired_goal")}
    actions, _ = model.predict(obs)
    assert actions.shape == (3, 9) and np.all(np.abs(actions) <= 1.0)
    model.save(tmp_path / "kitchen.zip")
    loaded = algorithm.load(tmp_path / "kitchen.zip")
    np.testing.assert_array_equal(loaded.predict(obs)[0], actions)


def nested_goals(space, flat):
    """Kitchen's raw observation (a Box per task under each goal key) from the flat arrays, in the env's key order."""
    from gymnasium import spaces

    nested, sizes = {}, {key: [int(np.prod(leaf.shape)) for leaf in part.spaces.values()]
                         for key, part in space.spaces.items() if isinstance(part, spaces.Dict)}  # fmt: skip
    for key, value in flat.items():
        if key not in sizes:
            nested[key] = value
            continue
        pieces = np.split(value, np.cumsum(sizes[key])[:-1], axis=-1)
        # Reversed: the dict's own order must not matter, only its keys (gymnasium flattens them sorted).
        nested[key] = dict(reversed(list(zip(space[key].spaces, pieces, strict=True))))
    return nested


@pytest.mark.parametrize("algorithm", [VADT, HIQL], ids=lambda a: a.__name__)
def test_predict_flattens_kitchens_nested_goal_dicts_as_the_dataset(kitchen, algorithm):
    """FrankaKitchen-v1's raw observations (nested goal dicts) failed inside numpy's float()."""
    model = tiny(algorithm, kitchen).learn(2, log_interval=None)
    data = OfflineData.from_minari(kitchen)
    flat = {key: data.parts[key][:3] for key in ("observation", "achieved_goal", "desired_goal")}
    raw = nested_goals(kitchen.observation_space, flat)
    assert isinstance(raw["desired_goal"], dict) and len(raw["desired_goal"]) == 4
    starts = np.ones(3, dtype=bool)
    actions = model.predict(flat, episode_start=starts)[0]
    np.testing.assert_array_equal(model.predict(raw, episode_start=starts)[0], actions)
    one = nested_goals(kitchen.observation_space, {key: value[0] for key, value in flat.items()})
    np.testing.assert_allclose(model.predict(one, episode_start=starts[:1])[0], actions[0], rtol=0, atol=1e-6)
    raw["desired_goal"].popitem()  # a task missing: not the dataset's structure
    with pytest.raises(ValueError, match=r"observation\['desired_goal'\].*FlattenGoalDict"):
        model.predict(raw, episode_start=starts)


@pytest.mark.skipif(kitchen_env_works(), reason="FrankaKitchen-v1 works here: the evaluation test runs instead")
def test_kitchen_evaluation_names_the_versions_that_work(kitchen):
    with pytest.raises(KitchenEnvError, match=r"mujoco>=3\.3,<3\.12.*sb3_adt\[kitchen\]|sb3_adt\[kitchen\].*<3\.12"):
        recover_env(kitchen)


@pytest.mark.skipif(not kitchen_env_works(), reason="FrankaKitchen-v1 cannot be made with this mujoco (>= 3.12)")
@pytest.mark.parametrize("algorithm", [VADT, GADT], ids=lambda a: a.__name__)
def test_kitchen_evaluate_policy_on_the_real_env(kitchen, algorithm, tmp_path):
    model = tiny(algorithm, kitchen).learn(3, log_interval=None)
    env = make_vec_env(lambda: recover_env(kitchen, max_episode_steps=10), n_envs=2, seed=0)
    assert env.observation_space == model.observation_space
    mean, _ = evaluate_policy(model, env, n_eval_episodes=2)
    assert np.isfinite(mean)
    # The env's own observation, flattened by the wrapper, is what the dataset's flattening gives.
    raw = kitchen.recover_environment()
    obs, _ = raw.reset(seed=0)
    flat = FlattenGoalDict(raw).observation(obs)
    for key in ("achieved_goal", "desired_goal"):
        tasks = list(raw.observation_space[key].spaces)
        np.testing.assert_array_equal(flat[key], np.concatenate([obs[key][task] for task in tasks]))
    # A single env with nested goals is flattened for the model; loading with it works.
    model.save(tmp_path / "kitchen.zip")
    algorithm.load(tmp_path / "kitchen.zip", env=kitchen.recover_environment())


def test_gadt_policy_prompts_are_the_prompts_of_prediction(antmaze):
    """train_prompt="policy": each step is prompted in training with the subgoal predict() would propose there."""
    model = tiny(GADT, antmaze["umaze"], train_prompt="policy").learn(1, log_interval=None)
    policy, data = model.policy, model.data
    rows = np.array([0, 5, 123, 700])
    obs = {key: th.as_tensor(data.parts[key][rows]) for key in ("observation", "achieved_goal", "desired_goal")}
    with th.no_grad():
        expected = policy.observation_prompt(obs, policy.obs_to_state(obs))
    th.testing.assert_close(model._segment_sampler.prompts[rows], expected)
    # The goal point of an observation-space subgoal is its achieved_goal part, normalized as goals.
    robot = th.cat([obs["observation"], obs["achieved_goal"]], dim=-1)
    with th.no_grad():
        point = policy.prompt_goal_point(policy.normalize_observation(robot))
    th.testing.assert_close(point, policy.normalize_goal(obs["achieved_goal"]))
