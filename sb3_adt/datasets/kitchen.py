"""
FrankaKitchen datasets with the structure of Minari's D4RL/kitchen/{complete,partial,mixed}-v2.

Minari's kitchen datasets record ``FrankaKitchen-v1`` made with ``remove_task_when_completed=False`` and
``terminate_on_tasks_completed=False``: the reward of a step is the number of goal tasks satisfied after it
(0 to 4, paid again on every step a task stays done), episodes never terminate and end by truncation.
Observations are nested dicts: ``observation`` (59,) and, per goal task, ``achieved_goal[task]`` and
``desired_goal[task]``, all float64; actions are (9,) float64 in [-1, 1].

``FrankaKitchen-v1`` of gymnasium-robotics cannot be made with mujoco>=3.12 (an assertion on joint types in
``gymnasium_robotics.utils.mujoco_utils`` fails), so two recipes are given: :func:`make_kitchen_dataset` steps
the real env where it can be made, and :func:`make_kitchen_structured_dataset` writes a dataset with exactly the
same structure and recorded env spec, whose numbers are not physics, for the machines where it cannot.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.metadata
import shutil
import warnings
from typing import cast

import gymnasium as gym
import minari
import numpy as np
from gymnasium.envs.registration import EnvSpec
from minari.data_collector import EpisodeBuffer
from minari.storage import get_dataset_path

from sb3_adt.datasets._writer import (
    AUTHOR,
    CODE_PERMALINK,
    check_can_write,
    dataset_exists,
    evaluate_returns,
    recipe,
    record_recipe,
    truncated_episode,
    write_dataset,
)
from sb3_adt.datasets.antmaze import CorrelatedNoisePolicy
from sb3_adt.datasets.pointmaze import _register_maze_envs

KITCHEN_ENV_ID = "FrankaKitchen-v1"
#: variant -> goal tasks, as in Minari's D4RL/kitchen datasets (in this order)
KITCHEN_TASKS: dict[str, list[str]] = {
    "complete": ["microwave", "kettle", "light switch", "slide cabinet"],
    "partial": ["microwave", "kettle", "light switch", "slide cabinet"],
    "mixed": ["microwave", "kettle", "bottom burner", "light switch"],
}
#: variant -> time limit recorded in Minari's D4RL/kitchen env specs
KITCHEN_MAX_EPISODE_STEPS: dict[str, int] = {"complete": 280, "partial": 450, "mixed": 450}
DEFAULT_N_EPISODES = 20
#: Observation size of FrankaKitchen-v1: robot qpos (9) and qvel (9), object qpos (21) and qvel (20).
OBSERVATION_DIM = 59
#: Offset from an index of ``data.qpos`` (gymnasium-robotics' OBS_ELEMENT_INDICES) to the same entry of the
#: observation: object positions start at observation index 18 and at qpos index 9.
QPOS_TO_OBSERVATION = 9
#: Control period of FrankaKitchen-v1 (frame_skip 40 x timestep 0.002 s).
KITCHEN_DT = 0.08
#: Initial joint positions of FrankaKitchen-v1 (``KitchenEnv.__init__``): 9 robot joints, then the objects.
KITCHEN_INIT_QPOS = np.array(
    [
        1.48388023e-01, -1.76848573e00, 1.84390296e00, -2.47685760e00, 2.60252026e-01, 7.12533105e-01,
        1.59515394e00, 4.79267505e-02, 3.71350919e-02, -2.66279850e-04, -5.18043486e-05, 3.12877220e-05,
        -4.51199853e-05, -3.90842156e-06, -4.22629655e-05, 6.28065475e-05, 4.04984708e-05, 4.62730939e-04,
        -2.26906415e-04, -4.65501369e-04, -6.44129196e-03, -1.77048263e-03, 1.08009684e-03, -2.69397440e-01,
        3.50383255e-01, 1.61944683e00, 1.00618764e00, 4.06395120e-03, -6.62095997e-03, -2.68278933e-04,
    ]
)  # fmt: skip
#: mujoco versions with which FrankaKitchen-v1 can be made (pip requirement)
WORKING_MUJOCO = "mujoco>=3.3,<3.12"


class KitchenEnvError(RuntimeError):
    """Raised when ``FrankaKitchen-v1`` cannot be made with the installed gymnasium-robotics and mujoco."""


def _check_variant(variant: str) -> None:
    if variant not in KITCHEN_TASKS:
        raise ValueError(f"Unknown kitchen variant {variant!r}, choose one of {sorted(KITCHEN_TASKS)}")


def kitchen_env_kwargs(variant: str) -> dict:
    """
    Keyword arguments of ``gym.make("FrankaKitchen-v1", ...)`` for a variant, as in Minari's D4RL/kitchen.

    :param variant: ``"complete"``, ``"partial"`` or ``"mixed"``
    :return: ``tasks_to_complete``, ``remove_task_when_completed=False``, ``terminate_on_tasks_completed=False``
        and ``max_episode_steps`` (280 complete, 450 partial and mixed)
    """
    _check_variant(variant)
    return {
        "tasks_to_complete": list(KITCHEN_TASKS[variant]),
        "remove_task_when_completed": False,
        "terminate_on_tasks_completed": False,
        "max_episode_steps": KITCHEN_MAX_EPISODE_STEPS[variant],
    }


def kitchen_env_spec(variant: str) -> EnvSpec:
    """
    The spec that ``gym.make("FrankaKitchen-v1", **kitchen_env_kwargs(variant))`` gives, without making the env.

    :param variant: ``"complete"``, ``"partial"`` or ``"mixed"``
    :return: the env spec, with the variant's kwargs and time limit
    """
    _register_maze_envs()  # registers all gymnasium-robotics envs, FrankaKitchen-v1 among them
    kwargs = kitchen_env_kwargs(variant)
    max_episode_steps = kwargs.pop("max_episode_steps")
    registered = gym.spec(KITCHEN_ENV_ID)
    return dataclasses.replace(registered, kwargs={**registered.kwargs, **kwargs}, max_episode_steps=max_episode_steps)


def _task_goals() -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], float]:
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import BONUS_THRESH, OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES

    return OBS_ELEMENT_INDICES, OBS_ELEMENT_GOALS, float(BONUS_THRESH)


def kitchen_spaces(tasks: list[str]) -> tuple[gym.spaces.Dict, gym.spaces.Box]:
    """
    Observation and action spaces of ``FrankaKitchen-v1`` with these goal tasks, built without making the env.

    :param tasks: goal tasks (keys of gymnasium-robotics' ``OBS_ELEMENT_INDICES``)
    :return: ``(observation_space, action_space)``; goal dicts are keyed by task with one entry per joint of the
        task's object (microwave 1, kettle 7, light switch 2, slide cabinet 1, burners 2, hinge cabinet 2)
    """
    indices, _, _ = _task_goals()
    unknown = set(tasks) - set(indices)
    if unknown:
        raise ValueError(f"Unknown kitchen tasks {sorted(unknown)}, choose among {sorted(indices)}")

    def goal_space() -> gym.spaces.Dict:
        # Built from plain dicts like the env does, so that keys are sorted the same way at both levels.
        return gym.spaces.Dict(
            {task: gym.spaces.Box(-np.inf, np.inf, shape=indices[task].shape, dtype=np.float64) for task in tasks}
        )

    observation_space = gym.spaces.Dict(
        dict(
            desired_goal=goal_space(),
            achieved_goal=goal_space(),
            observation=gym.spaces.Box(-np.inf, np.inf, shape=(OBSERVATION_DIM,), dtype=np.float64),
        )
    )
    action_space = gym.spaces.Box(low=-1.0, high=1.0, shape=(9,), dtype=np.float64)
    return observation_space, action_space


@functools.lru_cache(maxsize=1)
def _kitchen_make_error() -> str | None:
    """The AssertionError raised by making FrankaKitchen-v1 here (None when it can be made), checked once."""
    _register_maze_envs()
    try:
        env = gym.make(KITCHEN_ENV_ID, **kitchen_env_kwargs("complete"))
    except AssertionError as error:
        return str(error)
    env.close()
    return None


def kitchen_env_works() -> bool:
    """
    Whether ``FrankaKitchen-v1`` can be made with the installed gymnasium-robotics and mujoco.

    :return: True if ``gym.make("FrankaKitchen-v1")`` succeeds
    """
    return _kitchen_make_error() is None


def check_kitchen_env() -> None:
    """
    Fail with a clear message when ``FrankaKitchen-v1`` cannot be made here.

    :raises KitchenEnvError: (a RuntimeError) making the env fails on gymnasium-robotics' joint-type assertion,
        as it does with mujoco>=3.12
    """
    error = _kitchen_make_error()
    if error is None:
        return
    import mujoco

    robotics = importlib.metadata.version("gymnasium-robotics")
    raise KitchenEnvError(
        f"{KITCHEN_ENV_ID} of gymnasium-robotics {robotics} cannot be made with mujoco {mujoco.__version__} "
        f"(an assertion on joint types in gymnasium_robotics.utils.mujoco_utils fails with mujoco>=3.12"
        f"{': ' + error if error else ''}); install `pip install 'sb3_adt[kitchen]'` ({WORKING_MUJOCO}), or use "
        "make_kitchen_structured_dataset for a dataset with the same structure."
    )


def _copy_obs(obs: dict) -> dict:
    # The env hands out the same goal dict (and arrays) on every step: store copies.
    return {
        "observation": np.array(obs["observation"], dtype=np.float64),
        "achieved_goal": {task: np.array(v, dtype=np.float64) for task, v in obs["achieved_goal"].items()},
        "desired_goal": {task: np.array(v, dtype=np.float64) for task, v in obs["desired_goal"].items()},
    }


def _stack_obs(observations: list[dict]) -> dict:
    stacked: dict = {"observation": np.stack([o["observation"] for o in observations])}
    for key in ("achieved_goal", "desired_goal"):
        stacked[key] = {task: np.stack([o[key][task] for o in observations]) for task in observations[0][key]}
    return stacked


def _episode(
    episode_id: int, observations: dict, actions: np.ndarray, rewards: np.ndarray, seed: int | None
) -> EpisodeBuffer:
    """Episode buffer in Minari's D4RL/kitchen layout: no terminations, truncated at its last step."""
    n = len(rewards)
    if len(observations["observation"]) != n + 1 or len(actions) != n:
        raise ValueError(f"Episode {episode_id}: need T+1 observations and T actions, T = {n}")
    return truncated_episode(episode_id, observations, np.asarray(actions, dtype=np.float64), rewards, seed)


def _ref_max_score(variant: str) -> float:
    # Every goal task satisfied on every step: the largest return an episode can have.
    return float(len(KITCHEN_TASKS[variant]) * KITCHEN_MAX_EPISODE_STEPS[variant])


@recipe
def make_kitchen_dataset(
    variant: str = "complete",
    n_episodes: int = DEFAULT_N_EPISODES,
    seed: int = 0,
    dataset_id: str | None = None,
    overwrite: bool = False,
    progress: bool = False,
    action_noise: float = 0.3,
    n_ref_episodes: int = 2,
) -> minari.MinariDataset:
    """
    Make a FrankaKitchen dataset in the layout of Minari's D4RL/kitchen/<variant>-v2 by stepping the real env.

    The env is ``FrankaKitchen-v1`` with :func:`kitchen_env_kwargs` (its spec is recorded); each episode starts
    from a reset seeded ``seed + index`` and runs to the time limit (280 / 450 steps) under temporally
    correlated Gaussian joint-velocity actions (not the human demonstrations of D4RL: tasks are rarely done).
    Rewards are the env's (number of goal tasks satisfied), terminations are all False and the last step of
    each episode is truncated. Reference scores: min = mean return of uniform random actions over
    ``n_ref_episodes`` episodes (measured); max = number of tasks x time limit, the return of an agent with
    every task satisfied on every step (an upper bound, not a measured expert).

    :param variant: ``"complete"``, ``"partial"`` or ``"mixed"``
    :param n_episodes: number of episodes
    :param seed: seed of the resets and of the actions
    :param dataset_id: Minari id; default ``sb3_adt/kitchen-<variant>-v0``
    :param overwrite: replace an existing dataset with this id
    :param progress: show a progress bar
    :param action_noise: stationary std of the correlated Gaussian actions
    :param n_ref_episodes: episodes averaged by the random reference score
    :return: the dataset
    :raises KitchenEnvError: the env cannot be made with the installed mujoco (see :func:`check_kitchen_env`)
    """
    from tqdm.auto import tqdm

    _check_variant(variant)
    if n_episodes < 1:
        raise ValueError("n_episodes must be positive")
    dataset_id = dataset_id or f"sb3_adt/kitchen-{variant}-v0"
    existing = check_can_write(dataset_id, overwrite)
    if existing is not None:
        return existing
    check_kitchen_env()

    env = gym.make(KITCHEN_ENV_ID, **kitchen_env_kwargs(variant))
    policy = CorrelatedNoisePolicy(cast(gym.spaces.Box, env.action_space), sigma=action_noise, seed=seed)
    episodes = []
    for index in tqdm(range(n_episodes), desc="kitchen", disable=not progress, unit="episode"):
        obs, _ = env.reset(seed=seed + index)
        policy.reset()
        observations, actions, rewards = [_copy_obs(obs)], [], []
        truncated = False
        while not truncated:
            action = policy(obs)
            obs, reward, terminated, truncated, _ = env.step(action)
            if terminated:  # pragma: no cover - terminate_on_tasks_completed=False
                raise RuntimeError("FrankaKitchen terminated although terminate_on_tasks_completed=False")
            observations.append(_copy_obs(obs))
            actions.append(action)
            rewards.append(float(reward))
        episodes.append(_episode(index, _stack_obs(observations), np.stack(actions), np.array(rewards), seed + index))

    ref_min = evaluate_returns(env, None, n_ref_episodes, seed=seed + n_episodes, progress=progress, desc="random ref")
    description = (
        f"FrankaKitchen-v1 '{variant}' layout of D4RL/kitchen (tasks {KITCHEN_TASKS[variant]}, tasks not removed "
        f"when completed, no termination): {n_episodes} episodes of {KITCHEN_MAX_EPISODE_STEPS[variant]} steps "
        f"under AR(1) Gaussian actions (std {action_noise}), not human demonstrations. Reference scores: random "
        f"actions over {n_ref_episodes} episodes (min); every task satisfied on every step (max, an upper bound). "
        f"Seed {seed}."
    )
    dataset = write_dataset(
        dataset_id,
        episodes,
        env=env,
        eval_env=env,
        ref_min_score=float(ref_min.mean()),
        ref_max_score=_ref_max_score(variant),
        algorithm_name="AR(1) correlated Gaussian actions",
        description=description,
        num_episodes_average_score=n_ref_episodes,
        overwrite=overwrite,
    )
    env.close()
    return dataset


def _structured_episode(
    rng: np.random.Generator, tasks: list[str], episode_length: int
) -> tuple[dict, np.ndarray, np.ndarray]:
    """Observations (T+1), actions and rewards (T) of one episode of smooth random motion, not physics."""
    indices, goals, threshold = _task_goals()
    n = episode_length
    # Robot joints: velocities are a smooth AR(1) process, positions their integral, and the action is the
    # velocity the env's controller would be asked for (actions scale to +-2 rad/s, franka_env.act_rng).
    rho = 0.95
    velocities = np.zeros((n + 1, 9))
    velocities[0] = 0.1 * rng.standard_normal(9)
    for t in range(n):
        velocities[t + 1] = rho * velocities[t] + np.sqrt(1 - rho**2) * 0.3 * rng.standard_normal(9)
    robot_qpos = KITCHEN_INIT_QPOS[:9] + np.cumsum(np.vstack([np.zeros(9), velocities[1:] * KITCHEN_DT]), axis=0)
    actions = np.clip(velocities[1:] / 2.0, -1.0, 1.0)

    # Objects: a small random walk around the initial state, and a random number of the goal tasks (in order)
    # moved smoothly from their initial to their goal joint values over consecutive windows of the episode.
    object_qpos = np.tile(KITCHEN_INIT_QPOS[9:], (n + 1, 1))
    object_qpos += np.cumsum(1e-3 * rng.standard_normal(object_qpos.shape), axis=0)
    n_done = int(rng.integers(0, len(tasks) + 1))
    bounds = np.sort(rng.uniform(0, n, size=2 * n_done)).reshape(-1, 2) if n_done else np.zeros((0, 2))
    steps = np.arange(n + 1)
    for task, (start, stop) in zip(tasks[:n_done], bounds, strict=True):
        progress = np.clip((steps - start) / max(stop - start, 1.0), 0.0, 1.0)
        progress = progress * progress * (3 - 2 * progress)  # smoothstep: no jump in position or velocity
        columns = indices[task] - 9
        start_values = KITCHEN_INIT_QPOS[indices[task]]
        object_qpos[:, columns] += progress[:, None] * (goals[task] - start_values)
    # Velocities of the 14 one-dof object joints and of the kettle's position are finite differences; the
    # kettle's angular velocity (3 entries, no one-to-one match with its quaternion) is left at zero.
    object_qvel = np.zeros((n + 1, 20))
    differences = np.vstack([np.zeros((1, 21)), np.diff(object_qpos, axis=0)]) / KITCHEN_DT
    object_qvel[:, :17] = differences[:, :17]

    observation = np.hstack([robot_qpos, velocities, object_qpos, object_qvel])
    achieved = {task: observation[:, indices[task] + QPOS_TO_OBSERVATION].copy() for task in tasks}
    desired = {task: np.tile(np.asarray(goals[task], dtype=np.float64), (n + 1, 1)) for task in tasks}
    satisfied = [np.linalg.norm(achieved[task][1:] - desired[task][1:], axis=1) < threshold for task in tasks]
    rewards = np.sum(satisfied, axis=0).astype(np.float64)
    observations = {"observation": observation, "achieved_goal": achieved, "desired_goal": desired}
    return observations, actions, rewards


@recipe
def make_kitchen_structured_dataset(
    dataset_id: str,
    n_episodes: int,
    episode_length: int,
    seed: int = 0,
    variant: str = "complete",
    overwrite: bool = False,
) -> minari.MinariDataset:
    """
    A Minari dataset with exactly the structure of D4RL/kitchen/<variant>-v2, made without the env.

    **Its numbers are not physics.** Observations are a smooth random walk: robot joint velocities are an AR(1)
    process and positions their integral; the objects wander slightly around FrankaKitchen-v1's initial state
    while a random number of the goal tasks, in order, move smoothly from their initial to their goal values.
    ``achieved_goal[task]`` is the task's entries of the observation (gymnasium-robotics ``OBS_ELEMENT_INDICES``),
    ``desired_goal[task]`` the task's goal, the reward of a step the number of tasks within 0.3 of their goal after
    it (the env's rule), and the action the robot joint velocity / 2 (the env's velocity-control scale). Use it to
    exercise data pipelines and loaders where FrankaKitchen-v1 cannot be made (see :func:`check_kitchen_env`),
    never to train or evaluate policies.

    Structure: spaces of :func:`kitchen_spaces` (nested dict observations, stored by Minari as nested groups;
    float64 everywhere), terminations all False, the last step of each episode truncated, and the env spec of
    ``FrankaKitchen-v1`` with :func:`kitchen_env_kwargs` recorded, so ``recover_environment()`` targets the right
    env (where it can be made). No evaluation spec, as in Minari's kitchen datasets. Reference scores: 0 (min;
    random actions complete no task) and number of tasks x time limit (max, an upper bound).

    :param dataset_id: Minari dataset id
    :param n_episodes: number of episodes
    :param episode_length: steps per episode
    :param seed: seed of the random walk
    :param variant: ``"complete"``, ``"partial"`` or ``"mixed"`` (goal tasks and recorded kwargs)
    :param overwrite: replace an existing dataset with this id
    :return: the dataset, as loaded by Minari
    """
    _check_variant(variant)
    if n_episodes < 1 or episode_length < 1:
        raise ValueError("n_episodes and episode_length must be positive")
    existing = check_can_write(dataset_id, overwrite)
    if existing is not None:
        return existing
    tasks = KITCHEN_TASKS[variant]
    observation_space, action_space = kitchen_spaces(tasks)
    spec = kitchen_env_spec(variant)
    rng = np.random.default_rng(seed)
    episodes = [
        _episode(index, *_structured_episode(rng, tasks, episode_length), seed=None) for index in range(n_episodes)
    ]

    if dataset_exists(dataset_id):
        shutil.rmtree(get_dataset_path(dataset_id))
    description = (
        f"Structure of D4RL/kitchen/{variant}-v2 (FrankaKitchen-v1, tasks {tasks}) with synthetic numbers that are "
        f"NOT physics: a smooth random walk of the joints in which a random number of the tasks move to their goals. "
        f"{n_episodes} episodes of {episode_length} steps. For testing data pipelines only. Seed {seed}."
    )
    with warnings.catch_warnings():
        # Minari warns that there is no env, eval env or author e-mail: the spec is recorded just below.
        warnings.simplefilter("ignore", UserWarning)
        dataset = minari.create_dataset_from_buffers(
            dataset_id=dataset_id,
            buffer=episodes,
            env=None,
            observation_space=observation_space,
            action_space=action_space,
            algorithm_name="synthetic smooth random walk (not physics)",
            author=AUTHOR,
            code_permalink=CODE_PERMALINK,
            description=description,
            data_format="hdf5",
        )
    # Minari records env_spec only from an env it can make; it stores the same JSON (EnvSpec.to_json) here.
    dataset.storage.update_metadata(
        {
            "env_spec": spec.to_json(),
            "ref_min_score": 0.0,
            "ref_max_score": _ref_max_score(variant),
        }
    )
    record_recipe(dataset)
    return minari.load_dataset(dataset_id)
