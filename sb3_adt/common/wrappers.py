"""Gymnasium wrappers that make goal-conditioned environments speak SB3's conventions."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import minari
import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from sb3_adt.common.datasets import flatten_goal_space, is_nested_goal_space, load_minari


class SuccessInfoWrapper(gym.Wrapper):
    """
    Copy ``info["success"]`` (PointMaze, AntMaze) into ``info["is_success"]``, the key SB3 reads.

    ``EvalCallback`` logs ``eval/success_rate`` from ``info["is_success"]`` at the end of each evaluation
    episode. Steps without ``"success"`` in their info are left unchanged.

    :param env: the environment to wrap
    """

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if "success" in info:
            info = {**info, "is_success": bool(info["success"])}
        return obs, reward, terminated, truncated, info


class FlattenGoalDict(gym.ObservationWrapper):
    """
    Flatten the parts of a goal dict observation that are dicts themselves (Kitchen's ``achieved_goal`` and
    ``desired_goal`` map each task to a Box) into Boxes, in the order of ``gymnasium.spaces.flatten`` (the dict's
    sorted keys), the order in which sb3_adt flattens a dataset of that env
    (:func:`~sb3_adt.common.datasets.flatten_goal_space`). SB3's vectorized envs refuse nested dicts; a flat goal
    dict passes. Other observations are left unchanged.

    :param env: the environment to wrap
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._nested = {
            key: space for key, space in env.observation_space.spaces.items() if isinstance(space, gym.spaces.Dict)
        } if isinstance(env.observation_space, gym.spaces.Dict) else {}  # fmt: skip
        self.observation_space = flatten_goal_space(env.observation_space)

    def observation(self, observation: Any) -> Any:
        if not self._nested:
            return observation
        flat = dict(observation)
        for key, space in self._nested.items():
            flat[key] = gym.spaces.flatten(space, observation[key])
        return flat


def flatten_goal_part(value: dict[str, Any], size: int, name: str) -> np.ndarray:
    """
    One nested part of a goal dict observation (Kitchen's ``desired_goal``: a Box per task) as the flat array that
    :class:`FlattenGoalDict` gives: the leaves in the order of their sorted keys (gymnasium's), each in C order.
    A batch of such dicts (each leaf with a leading n_envs axis) gives an (n_envs, size) array.

    :param value: the nested dict (of one observation or of a batch)
    :param size: the flat part's size in the model's observation space
    :param name: the part's name, for the error
    """
    leaves = [np.asarray(value[key], dtype=np.float32) for key in sorted(value)]
    if sum(leaf.size for leaf in leaves) == size:
        return np.concatenate([leaf.ravel() for leaf in leaves])
    n = {len(leaf) if leaf.ndim else 0 for leaf in leaves}
    if len(n) == 1 and (n_envs := n.pop()) > 0 and sum(leaf.size for leaf in leaves) == n_envs * size:
        return np.concatenate([leaf.reshape(n_envs, -1) for leaf in leaves], axis=1)
    raise ValueError(
        f"predict() got a nested dict for {name} with {sum(leaf.size for leaf in leaves)} values, which does not "
        f"flatten to the model's {size}: wrap the env in sb3_adt.common.wrappers.FlattenGoalDict (the flattening "
        "its dataset got) and pass its observations."
    )


def flatten_nested_goals(env: gym.Env | VecEnv) -> gym.Env | VecEnv:
    """
    ``env`` as SB3's vectorized envs take it, which refuse nested dicts: a single env with nested goal dicts
    (Kitchen) gets :class:`FlattenGoalDict`, the flattening that its dataset got; a VecEnv with them is an error (it
    must have been made with :class:`FlattenGoalDict`). Other envs are returned unchanged.

    :param env: an env or a VecEnv
    """
    if not isinstance(env, VecEnv) and is_nested_goal_space(env.observation_space):
        env = FlattenGoalDict(env)
    elif isinstance(env, VecEnv) and is_nested_goal_space(env.observation_space):
        raise ValueError(
            f"The env has nested dict observations {env.observation_space}, which SB3's VecEnvs do not support: "
            "make each env with sb3_adt.common.wrappers.FlattenGoalDict "
            "(make_vec_env(..., wrapper_class=FlattenGoalDict)), which flattens them as the dataset is."
        )
    return env


def recover_env(dataset: str | minari.MinariDataset, eval_env: bool = True, **kwargs: Any) -> gym.Env:
    """
    The env of a Minari dataset (``dataset.recover_environment``) as sb3_adt models and SB3 take it: nested goal
    dicts flattened (:class:`FlattenGoalDict`) and ``info["is_success"]`` set (:class:`SuccessInfoWrapper`).

    ``FrankaKitchen-v1`` (the Kitchen datasets) of gymnasium-robotics 1.4 cannot be made with mujoco >= 3.12; that is
    an error naming the versions that work (``pip install 'sb3_adt[kitchen]'``), not an assertion deep inside it.

    Success and normalized scores need different envs. The maze datasets record a continuing task
    (``continuing_task=True``): the episode runs on at the goal until the time limit, so ``info["is_success"]`` at
    its end is only where the agent was then. For a success rate pass ``continuing_task=False``, which ends the
    episode at the goal (``recover_env(dataset, continuing_task=False)``). For ``minari.get_normalized_score`` keep
    the env as recorded: the reference scores were measured on it.

    :param dataset: a Minari dataset id or a ``MinariDataset``
    :param eval_env: the dataset's evaluation env (its data env when it has none)
    :param kwargs: passed to ``recover_environment`` and on to ``gym.make`` (e.g. ``render_mode``,
        ``continuing_task=False``, ``max_episode_steps``)
    """
    ds = load_minari(dataset)
    spec = ds.spec.env_spec
    if spec is not None and spec.id == "FrankaKitchen-v1":
        from sb3_adt.datasets.kitchen import check_kitchen_env

        check_kitchen_env()
    return SuccessInfoWrapper(FlattenGoalDict(ds.recover_environment(eval_env=eval_env, **kwargs)))
