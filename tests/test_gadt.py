"""G-ADT: goal relabeling, the HIQL critic, the subgoal prompt, prediction, save/load, and learning on PointMaze."""

import os

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch as th
from minari.data_collector import EpisodeBuffer
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_adt import GADT, OfflineData
from sb3_adt.common.samplers import GoalSampler, episode_last_rows, hindsight_subgoal_rows
from sb3_adt.common.wrappers import SuccessInfoWrapper
from sb3_adt.critics.hiql import GaussianSubgoalPolicy
from sb3_adt.datasets.pointmaze import MazePlanner, WaypointController

ENV_ID = "PointMaze_UMaze-v3"
# The U corridor of PointMaze_UMaze-v3, cell by cell from one end to the other.
CORRIDOR = [(1, 1), (1, 2), (1, 3), (2, 3), (3, 3), (3, 2), (3, 1)]
SMALL = dict(policy_kwargs=dict(d_model=32, n_layers=1), batch_size=16, critic_batch_size=64, critic_net_arch=[32])


def make_play_dataset(dataset_id: str, n_episodes: int, episode_length: int = 200, seed: int = 0):
    """
    Undirected ("play") PointMaze UMaze data: a noisy BFS + PD controller heads for targets of its own, drawn at
    random and replaced when reached; the recorded ``desired_goal`` is the env's goal, which it ignores.

    Behavior cloning of such data wanders; reaching a given goal needs goal relabeling, the point of G-ADT.
    """
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    env = gym.make(ENV_ID, continuing_task=True, reset_target=False, max_episode_steps=episode_length)
    maze = env.unwrapped.maze
    controller = WaypointController(maze)
    rng = np.random.default_rng(seed)
    free_cells = np.argwhere(np.array(maze.maze_map) != 1)

    def new_target():
        return maze.cell_rowcol_to_xy(free_cells[rng.integers(len(free_cells))]) + rng.uniform(-0.25, 0.25, 2)

    keys = ("observation", "achieved_goal", "desired_goal")
    buffers = []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        observations = {key: [obs[key]] for key in keys}
        actions, rewards, target = [], [], new_target()
        for _ in range(episode_length):
            if np.linalg.norm(obs["achieved_goal"] - target) < 0.3:
                target = new_target()
            action = controller({"observation": obs["observation"], "desired_goal": target})
            action = np.clip(action + 0.3 * rng.standard_normal(2), -1.0, 1.0).astype(np.float32)
            obs, reward, _, _, _ = env.step(action)
            for key in keys:
                observations[key].append(obs[key])
            actions.append(action)
            rewards.append(reward)
        truncations = np.zeros(episode_length, dtype=bool)
        truncations[-1] = True
        buffers.append(
            EpisodeBuffer(
                id=episode,
                seed=seed + episode,
                observations={key: np.stack(value) for key, value in observations.items()},
                actions=np.stack(actions),
                rewards=np.asarray(rewards, dtype=np.float64),
                terminations=np.zeros(episode_length, dtype=bool),
                truncations=truncations,
                infos={},
            )
        )
    with pytest.warns(UserWarning):  # Minari asks for an author, a permalink, ...: not for a test dataset
        minari.create_dataset_from_buffers(
            dataset_id=dataset_id, buffer=buffers, env=env, algorithm_name="noisy BFS + PD wanderer",
            data_format="hdf5",
        )  # fmt: skip
    env.close()
    return OfflineData.from_minari(dataset_id)


@pytest.fixture(scope="session")
def play_data(minari_root):
    return make_play_dataset("test/pointmaze-umaze-play-v0", n_episodes=200)


@pytest.fixture(scope="session")
def trained_gadt(play_data, tmp_path_factory):
    """
    G-ADT trained with a test-sized budget (about 30 s on one thread): 2k critic steps, 500 transformer steps.

    Under pytest-xdist the first worker to get here trains and saves the model in the run's shared temporary
    folder, and the others load it, so that the run trains it once.
    """

    def train():
        model = GADT(
            dataset=play_data, critic_steps=2000, critic_net_arch=[128, 128], critic_learning_rate=1e-3,
            critic_polyak=0.05, batch_size=64, learning_rate=3e-4, warmup_steps=200,
            policy_kwargs=dict(d_model=64, n_layers=2), seed=0,
        )  # fmt: skip
        return model.learn(500, log_interval=None)

    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        return train()
    from filelock import FileLock

    # The parent of a worker's base temporary folder belongs to this run only and is shared by its workers.
    path = tmp_path_factory.getbasetemp().parent / "gadt-pointmaze-umaze-play.zip"
    with FileLock(f"{path}.lock"):
        if path.is_file():
            return GADT.load(path)
        model = train()
        model.save(path)
        return model


@pytest.fixture(scope="module")
def maze():
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make(ENV_ID).unwrapped.maze


def eval_venv(seed: int = 123):
    # continuing_task=False ends an episode when its goal is reached, so success = a positive sparse return.
    return make_vec_env(ENV_ID, n_envs=4, seed=seed, env_kwargs=dict(continuing_task=False))


def success_rate(model, n_episodes: int = 40) -> float:
    returns, _ = evaluate_policy(model, eval_venv(), n_eval_episodes=n_episodes, return_episode_rewards=True)
    return float(np.mean(np.asarray(returns) > 0))


def point_obs(position, goal):
    position, goal = np.asarray(position, dtype=np.float64), np.asarray(goal, dtype=np.float64)
    return {"observation": np.concatenate([position, [0.0, 0.0]]), "achieved_goal": position, "desired_goal": goal}


# ---- goal relabeling ------------------------------------------------------------------------------------------


def make_goal_sampler(lengths, **kwargs):
    n = int(np.sum(lengths))
    rows = np.arange(n, dtype=np.float32)[:, None]
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    # Every point is its row number, so a batch shows which rows it came from.
    return GoalSampler(
        observations=rows, next_observations=rows + 1, goals=rows, achieved_goals=rows, subgoal_points=rows,
        episode_starts=starts, episode_lengths=np.asarray(lengths), seed=0, **kwargs,
    )  # fmt: skip


def test_high_level_targets_are_clamped_at_the_high_level_goal():
    """HIQL: the high-level goal is a uniform later state of the same episode, the target min(t + k, goal)."""
    lengths = [50, 30, 80]
    sampler = make_goal_sampler(lengths, way_steps=7)
    batch = sampler.sample(20000)
    rows = batch.observations[:, 0].numpy().astype(np.int64)
    goals = batch.high_goals[:, 0].numpy().astype(np.int64)
    last = sampler.last_rows[rows]
    at_end = rows == last
    assert np.all((goals > rows) & (goals <= last) | at_end & (goals == rows))
    target = np.minimum(rows + 7, goals)
    np.testing.assert_array_equal(batch.subgoal_observations[:, 0].numpy(), target)
    np.testing.assert_array_equal(batch.subgoal_targets[:, 0].numpy(), target - rows)
    # Near goals clamp the target: some targets are fewer than k steps ahead although the episode goes on.
    assert np.any((target - rows < 7) & (rows + 7 <= last))
    # Uniform between t + 1 and the end of the episode.
    far = last - rows >= 20
    share = (goals[far] - rows[far] - 1) / (last[far] - rows[far] - 1)
    assert share.mean() == pytest.approx(0.5, abs=0.02)
    # The value's goals are another draw: the current-step share of 20% is the value's, not the high level's.
    assert np.mean(batch.goals[:, 0].numpy() == rows) == pytest.approx(0.2, abs=0.02)


def test_goal_sampler_proportions_and_offsets():
    lengths = [1000] * 20
    sampler = make_goal_sampler(lengths, way_steps=5, p_curr=0.2, p_traj=0.5, p_random=0.3, gamma=0.9)
    last = episode_last_rows(np.arange(20) * 1000, np.asarray(lengths))
    np.testing.assert_array_equal(last, sampler.last_rows)
    rows = sampler.rng.integers(0, sampler.n, size=200_000)
    goals, kinds = sampler.sample_goals(rows)
    fractions = np.bincount(kinds, minlength=3) / len(kinds)
    np.testing.assert_allclose(fractions, [0.2, 0.5, 0.3], atol=0.01)
    assert np.all(goals[kinds == GoalSampler.CURRENT] == rows[kinds == GoalSampler.CURRENT])
    traj = kinds == GoalSampler.TRAJECTORY
    assert np.all(goals[traj] <= last[rows[traj]]), "a future goal never leaves its episode"
    assert np.all(goals[traj] >= rows[traj]) and np.all(goals[traj] // 1000 == rows[traj] // 1000)
    # Away from the episode end the offset is geometric: P(j) = (1 - gamma) gamma^(j - 1), mean 1 / (1 - gamma).
    free = traj & (last[rows] - rows > 200)
    offsets = goals[free] - rows[free]
    assert offsets.min() == 1
    assert offsets.mean() == pytest.approx(10.0, rel=0.05)
    assert np.mean(offsets == 1) == pytest.approx(0.1, abs=0.01)
    # At the last row of an episode the future goal is clamped to that row.
    at_end = traj & (rows == last[rows])
    assert np.all(goals[at_end] == rows[at_end])
    # Random goals come from the whole dataset.
    random_goals = goals[kinds == GoalSampler.RANDOM]
    assert len(np.unique(random_goals // 1000)) == 20


def test_goal_sampler_rewards_masks_and_subgoals():
    lengths = [50, 30, 80]
    sampler = make_goal_sampler(lengths, way_steps=7, goal_radius=0.45, high_level_goals="value")
    batch = sampler.sample(5000)
    rows = batch.observations[:, 0].numpy().astype(np.int64)
    # Points are one apart, so only the row itself lies within the radius: success = (goal == current step).
    success = batch.goals[:, 0].numpy() == rows
    np.testing.assert_array_equal(batch.rewards.numpy(), success - 1.0)
    np.testing.assert_array_equal(batch.masks.numpy(), 1.0 - success)
    assert success.mean() == pytest.approx(0.2, abs=0.03)
    np.testing.assert_array_equal(batch.next_observations[:, 0].numpy(), rows + 1)
    subgoal = hindsight_subgoal_rows(rows, sampler.last_rows, 7)
    np.testing.assert_array_equal(batch.subgoal_observations[:, 0].numpy(), subgoal)
    np.testing.assert_array_equal(batch.subgoal_targets[:, 0].numpy(), subgoal - rows)
    np.testing.assert_array_equal(hindsight_subgoal_rows(np.array([0, 45, 49, 50, 75]), sampler.last_rows, 7),
                                  [7, 49, 49, 57, 79])  # fmt: skip


def test_goal_sampler_checks_its_arguments():
    with pytest.raises(ValueError, match="sum to 1"):
        make_goal_sampler([10], way_steps=3, p_curr=0.5, p_traj=0.5, p_random=0.5)
    with pytest.raises(ValueError, match="gamma"):
        make_goal_sampler([10], way_steps=3, gamma=1.0)


# ---- construction -------------------------------------------------------------------------------------------


def test_needs_goal_observations(pendulum_dataset):
    # The dataset path (the env path is in tests/test_validation.py).
    why = rf"Dataset '{pendulum_dataset.id}' has .* G-ADT needs goal dict observations.*V-ADT"
    with pytest.raises(ValueError, match=why):
        GADT(dataset=pendulum_dataset.id)


def test_argument_checks(play_data):
    with pytest.raises(ValueError, match="sum to 1"):
        GADT(dataset=play_data, p_curr=0.5, p_traj=0.5, p_random=0.5)
    with pytest.raises(ValueError, match="prompt_space"):
        GADT(dataset=play_data, prompt_space="latent")


def test_high_level_policy_is_not_squashed():
    # A k-step jump of normalized states can exceed 1, so no tanh squashes it, in training or at prediction.
    policy = GaussianSubgoalPolicy(4, 2, 4, net_arch=[8])
    with th.no_grad():
        policy.mean_net[-1].bias.fill_(3.0)
    assert th.all(policy(th.zeros(5, 4), th.zeros(5, 2)) > 2.0)


@pytest.mark.parametrize("prompt_space", ["observation", "goal"])
def test_relabel_with_hindsight_subgoals(play_data, prompt_space):
    model = GADT(dataset=play_data, critic_steps=5, way_steps=30, prompt_space=prompt_space, seed=0, **SMALL)
    model.learn(1, log_interval=None)
    sampler = model._segment_sampler
    data, policy = play_data, model.policy
    rows = np.array([0, 150, 199, 200])  # the episodes are 200 steps: the subgoal is clamped at the end
    subgoal_rows = np.array([30, 180, 199, 230])
    # An observation-space subgoal is a whole robot state, [observation ; achieved_goal].
    robot = np.concatenate([data.parts["observation"], data.parts["achieved_goal"]], axis=1)
    raw = th.as_tensor((robot if prompt_space == "observation" else data.parts["achieved_goal"])[subgoal_rows])
    expected = policy.normalize_observation(raw) if prompt_space == "observation" else policy.normalize_goal(raw)
    th.testing.assert_close(sampler.prompts[rows], expected)
    assert policy.high_level.prompt_dim == (6 if prompt_space == "observation" else 2)
    # Goal-space points share the achieved goals' statistics (a one-goal dataset has no desired-goal spread).
    np.testing.assert_allclose(policy.goal_mean.numpy(), data.parts["achieved_goal"].mean(0), rtol=1e-5)
    assert th.all(sampler.weights > 0) and th.all(sampler.weights <= 100.0)
    # Prediction: the subgoal of the current point plus the high-level jump towards the desired goal.
    obs = point_obs([-1.0, 1.0], [-1.0, -1.0])
    obs_t, _ = policy.obs_to_tensor(obs)
    with th.no_grad():
        state = policy.obs_to_state(obs_t)
        achieved, desired = (policy.normalize_goal(obs_t[key].float()) for key in ("achieved_goal", "desired_goal"))
        here = state[:, :6] if prompt_space == "observation" else achieved
        expected = here + policy.critic.subgoal_jump(state[:, :6], desired)
        th.testing.assert_close(policy.observation_prompt(obs_t, state), expected)


# ---- the learned critic -------------------------------------------------------------------------------------


def test_value_orders_goals_along_the_corridor(trained_gadt, maze):
    policy = trained_gadt.policy
    points = th.as_tensor(np.array([maze.cell_rowcol_to_xy(np.array(cell)) for cell in CORRIDOR]), dtype=th.float32)
    for end in (0, len(CORRIDOR) - 1):
        observation = th.cat([points[end], th.zeros(2), points[end]]).repeat(len(points), 1)
        with th.no_grad():
            values = policy.critic.value(policy.normalize_observation(observation), policy.normalize_goal(points))
        values = values.numpy() if end == 0 else values.numpy()[::-1]
        # Goals farther along the corridor (in maze distance, not straight-line) have lower values.
        assert np.all(np.diff(values) < 0), f"values from cell {CORRIDOR[end]}: {np.round(values, 1)}"
        assert values[0] > -2.0


def test_subgoal_points_towards_the_goal(trained_gadt, maze):
    policy, planner = trained_gadt.policy, MazePlanner(maze.maze_map)
    cosines = []
    for start in CORRIDOR:
        for goal in CORRIDOR:
            if goal == start:
                continue
            here = maze.cell_rowcol_to_xy(np.array(start))
            # The first move of a shortest path through the maze (not the straight line through a wall).
            towards = maze.cell_rowcol_to_xy(np.array(planner.next_cell(start, goal))) - here
            obs_t, _ = policy.obs_to_tensor(point_obs(here, maze.cell_rowcol_to_xy(np.array(goal))))
            with th.no_grad():
                subgoal = policy.observation_prompt(obs_t, policy.obs_to_state(obs_t))[0, :2]
            jump = (subgoal * policy.state_std[:2] + policy.state_mean[:2]).numpy() - here
            cosines.append(jump @ towards / (np.linalg.norm(jump) * np.linalg.norm(towards)))
    assert min(cosines) > 0.0, np.round(cosines, 2)
    assert np.mean(cosines) > 0.8


def test_gadt_beats_random_and_behavior_cloning(trained_gadt, play_data):
    # Behavior cloning of the same data with the same transformer and budget: no prompt, unweighted regression.
    bc = GADT(
        dataset=play_data, critic_steps=0, low_level_loss="regression", batch_size=64, learning_rate=3e-4,
        warmup_steps=200, policy_kwargs=dict(d_model=64, n_layers=2, prompt="none"), seed=0,
    ).learn(500, log_interval=None)  # fmt: skip

    class RandomPolicy:
        def __init__(self):
            self.space = gym.spaces.Box(-1.0, 1.0, (2,), seed=0)

        def predict(self, obs, state=None, episode_start=None, deterministic=True):
            return np.stack([self.space.sample() for _ in range(len(obs["observation"]))]), None

    gadt, behavior_cloning, random = success_rate(trained_gadt), success_rate(bc), success_rate(RandomPolicy())
    # Measured with these seeds: G-ADT 1.0, behavior cloning 0.7, random 0.125 (40 episodes each).
    assert gadt >= 0.8
    assert gadt > behavior_cloning + 0.1
    assert gadt > random + 0.5


# ---- prediction, evaluation, save / load --------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_gadt(play_data):
    return GADT(dataset=play_data, critic_steps=20, seed=0, **SMALL).learn(20, log_interval=None)


def test_predict_single_and_batched_dict_observations(small_gadt):
    obs = point_obs([-1.0, 1.0], [1.0, -1.0])
    action, state = small_gadt.predict(obs)
    assert action.shape == (2,) and np.all(np.abs(action) <= 1.0)
    batch = {key: np.stack([value] * 3) for key, value in obs.items()}
    actions, states = small_gadt.predict(batch, episode_start=np.ones(3, dtype=bool))
    assert actions.shape == (3, 2)
    np.testing.assert_allclose(actions, np.stack([action] * 3), atol=1e-6)
    actions, states = small_gadt.predict(batch, state=states, episode_start=np.zeros(3, dtype=bool))
    assert states.lengths.tolist() == [2, 2, 2]


def test_eval_callback_reports_success_rate(play_data, tmp_path):
    eval_env = make_vec_env(
        ENV_ID, n_envs=2, seed=0, env_kwargs=dict(continuing_task=False, max_episode_steps=50),
        wrapper_class=SuccessInfoWrapper,
    )  # fmt: skip
    # SB3's callbacks need the model to hold an env; offline it is only used for evaluation.
    model = GADT(dataset=play_data, env=eval_env, critic_steps=5, seed=0, **SMALL)
    callback = EvalCallback(eval_env, n_eval_episodes=2, eval_freq=3, log_path=str(tmp_path), verbose=0)
    model.learn(3, callback=callback, log_interval=None)
    # EvalCallback fills this list, and logs eval/success_rate, only when infos carry "is_success".
    assert len(callback.evaluations_successes) == 1 and len(callback.evaluations_successes[0]) == 2


def test_success_info_wrapper():
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    env = SuccessInfoWrapper(gym.make(ENV_ID))
    env.reset(seed=0)
    _, _, _, _, info = env.step(env.action_space.sample())
    assert info["is_success"] is bool(info["success"]) is False


def test_save_load_identical_actions(small_gadt, tmp_path):
    path = tmp_path / "gadt.zip"
    small_gadt.save(path)
    loaded = GADT.load(path)
    for name in ("v_nets", "v_targets", "high_level_policy"):
        for a, b in zip(
            getattr(small_gadt.policy.critic, name).state_dict().values(),
            getattr(loaded.policy.critic, name).state_dict().values(),
            strict=True,
        ):
            th.testing.assert_close(a, b)
    for name in ("value_optimizer", "high_level_optimizer"):
        saved, restored = (getattr(m.policy.critic, name).state_dict()["state"] for m in (small_gadt, loaded))
        assert saved.keys() == restored.keys() and len(saved) > 0
        th.testing.assert_close(saved[0]["exp_avg"], restored[0]["exp_avg"])
    assert loaded.critic_pretrained and loaded.way_steps == small_gadt.way_steps
    venv = eval_venv(seed=7)
    obs = venv.reset()
    states = [None, None]
    starts = np.ones(4, dtype=bool)
    for _ in range(15):
        a1, states[0] = small_gadt.predict(obs, state=states[0], episode_start=starts)
        a2, states[1] = loaded.predict(obs, state=states[1], episode_start=starts)
        np.testing.assert_array_equal(a1, a2)
        obs, _, dones, _ = venv.step(a1)
        starts = dones


def test_segment_ends_are_the_default_and_starts_stay_reachable(small_gadt, play_data):
    # Drawn segment ends became G-ADT's default (measured in RESULTS.md); starts, the paper's sampling, remain.
    assert small_gadt.segment_anchor == "end" and small_gadt._segment_sampler.anchor == "end"
    starts = GADT(dataset=play_data, critic_steps=2, segment_anchor="start", **SMALL).learn(1, log_interval=None)
    assert starts._segment_sampler.anchor == "start"


def test_the_context_drops_past_actions_by_default_and_keeps_them_on_request(small_gadt, play_data):
    # Without past actions G-ADT scored higher on the large maze (RESULTS.md); the paper's tokens remain.
    transformer = small_gadt.policy.transformer
    assert small_gadt.context_actions is False and transformer.context_actions is False
    with_actions = GADT(dataset=play_data, critic_steps=2, context_actions=True, **SMALL)
    assert with_actions.policy.transformer.context_actions is True
    # The argument is the one way; a call of before it, through policy_kwargs, still works and says so.
    settings = {**SMALL, "policy_kwargs": {**SMALL["policy_kwargs"], "context_actions": True}}
    with pytest.warns(FutureWarning, match=r"pass GADT\(context_actions=True\), G-ADT's own argument"):
        old_call = GADT(dataset=play_data, critic_steps=2, **settings)
    assert old_call.context_actions is True and old_call.policy.transformer.context_actions is True
    assert "context_actions" not in old_call.policy_kwargs
