"""Small real Minari datasets built with Minari's own API, for the tests."""

from __future__ import annotations

import gymnasium as gym
import minari
import numpy as np
from minari.data_collector import EpisodeBuffer


def random_rollouts(env_id: str, n_episodes: int, max_steps: int, seed: int = 0, **make_kwargs) -> list[EpisodeBuffer]:
    """Episodes of a uniform random policy on a real env, as Minari episode buffers."""
    env = gym.make(env_id, max_episode_steps=max_steps, **make_kwargs)
    env.action_space.seed(seed)
    buffers = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        observations, actions, rewards, terms, truncs = [obs], [], [], [], []
        done = False
        while not done:
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(float(reward))
            terms.append(bool(terminated))
            truncs.append(bool(truncated))
            done = terminated or truncated
        if isinstance(observations[0], dict):
            stacked = {k: np.stack([o[k] for o in observations]) for k in observations[0]}
        else:
            stacked = np.stack(observations)
        buffers.append(EpisodeBuffer(observations=stacked, actions=np.stack(actions), rewards=rewards,
                                     terminations=terms, truncations=truncs, infos={}))  # fmt: skip
    env.close()
    return buffers


def make_dataset(dataset_id: str, env_id: str, buffers: list[EpisodeBuffer]) -> minari.MinariDataset:
    return minari.create_dataset_from_buffers(
        dataset_id=dataset_id, buffer=buffers, env=env_id, author="tests", author_email="tests@example.org",
        code_permalink="https://example.org/tests", algorithm_name="random", data_format="hdf5",
    )  # fmt: skip


#: Tiny budgets and transformer of the inference tests (ONNX export, the traced predict).
TINY = dict(batch_size=8, warmup_steps=2, seed=0)
TRANSFORMER = dict(d_model=16, n_layers=2)
INFERENCE_ALGORITHMS = ("vadt", "gadt", "dt", "iql", "hiql")


def tiny_model(name: str, datasets: dict):
    """A barely trained model of each algorithm: on Pendulum (V-ADT, DT, IQL) or PointMaze umaze (G-ADT, HIQL)."""
    from sb3_adt import DT, GADT, HIQL, IQL, VADT

    if name == "vadt":
        return VADT(dataset=datasets["pendulum"], context_len=5, critic_steps=20, reward_scale=0.1,
                    value_prompt_scale=0.1, policy_kwargs=TRANSFORMER, **TINY)  # fmt: skip
    if name == "dt":
        return DT(dataset=datasets["pendulum"], context_len=5, return_scale=0.01, policy_kwargs=TRANSFORMER, **TINY)
    if name == "iql":
        return IQL(dataset=datasets["pendulum"], critic_steps=20, reward_scale=0.1, batch_size=8, seed=0)
    if name == "gadt":
        return GADT(dataset=datasets["maze"], context_len=4, critic_steps=20, critic_batch_size=64, way_steps=10,
                    policy_kwargs=TRANSFORMER, **TINY)  # fmt: skip
    return HIQL(dataset=datasets["maze"], critic_steps=20, critic_batch_size=64, way_steps=10, batch_size=8, seed=0)


def load_study(name: str):
    """A script of ``studies/`` imported as a module (registered first: its dataclasses look their module up)."""
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "studies" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"studies_{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module
