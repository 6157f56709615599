"""
The rollout of :meth:`~sb3_adt.common.online.OnlineFineTuning.learn_online` between env steps: the envs'
observations, the policy's context, the episodes in progress, and how every episode starts.

An env's state cannot be saved, so every episode starts from a reset with a seed of its own (from the run's seed,
the env's index and the episode's number), and the actions sent to the env are kept until the episode ends. A run
resumed from a checkpoint (:mod:`sb3_adt.common.online_checkpoint`) rebuilds each env's episode in progress by
that reset and those actions: the env is where the interrupted run left it whenever its dynamics are a function of
its reset seed and the actions, as MuJoCo's and Gymnasium's classic control's are. The replay is checked against
the saved observations, and an env where it differs starts a new episode (:meth:`Rollout.replay`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecCheckNan, VecEnv, VecEnvWrapper, VecMonitor

from sb3_adt.common.context import TransformerContext


def with_taken_actions(context: Any, scaled_actions: np.ndarray) -> Any:
    """
    ``predict``'s new context with the action actually taken (noisy, scaled to [-1, 1]) in place of the predicted
    one at each env's last position: the transformer's action tokens must be the actions the env received.
    A Markov policy's state (None) is returned as it is.
    """
    if not isinstance(context, TransformerContext):
        return context
    window = context.window.clone()
    rows = np.arange(context.n_envs)
    action_dim = scaled_actions.shape[-1]
    window[rows, context.lengths - 1, window.shape[-1] - action_dim :] = th.as_tensor(
        scaled_actions.reshape(context.n_envs, -1), dtype=window.dtype, device=window.device
    )
    return TransformerContext(
        context.owner, window, context.window_timesteps, context.lengths.copy(), context.steps.copy()
    )


def episode_seed(base: int, env_index: int, episode: int) -> int:
    """The reset seed of episode ``episode`` (counted from 0) of env ``env_index`` of a rollout seeded ``base``."""
    return int(np.random.SeedSequence([base, env_index, episode]).generate_state(1)[0])


def rollout_base_seed(seed: int | None, num_timesteps: int) -> int:
    """
    The seed of a new rollout's episodes: from the model's seed and the env steps so far (a later ``learn_online``
    call in a new env does not repeat the first call's episodes), or drawn from the OS without a model seed.
    """
    sequence = np.random.SeedSequence() if seed is None else np.random.SeedSequence([seed, num_timesteps])
    return int(sequence.generate_state(1)[0])


def seedable(env: VecEnv) -> bool:
    """
    Whether the envs inside ``env`` can be reset with a seed and stepped one at a time, their observations reaching
    the policy as they leave the env: a DummyVecEnv or a SubprocVecEnv, under VecMonitor or VecCheckNan at most,
    whose envs' Monitor (if any) allows early resets. A wrapper that changes observations (frame stacking, say)
    would see none of those resets and steps.
    """
    while isinstance(env, VecEnvWrapper):
        if not isinstance(env, (VecMonitor, VecCheckNan)):
            return False
        env = env.venv
    if not isinstance(env, (DummyVecEnv, SubprocVecEnv)):
        return False
    try:  # a Monitor that refuses early resets would refuse the seeded reset that follows the VecEnv's own
        return all(env.get_attr("allow_early_resets"))
    except AttributeError:
        return True


def _set_row(observations: Any, i: int, value: Any) -> None:
    if isinstance(observations, dict):
        for key, array in observations.items():
            array[i] = value[key]
    else:
        observations[i] = value


def _same_row(observations: Any, i: int, value: Any) -> bool:
    """Whether env ``i``'s row of ``observations`` is ``value``, after the VecEnv's cast to its buffer's dtype."""
    keys = list(observations) if isinstance(observations, dict) else [None]
    for key in keys:
        row = observations[i] if key is None else observations[key][i]
        cast = np.asarray(value if key is None else value[key]).astype(row.dtype).reshape(row.shape)
        if not np.array_equal(row, cast):
            return False
    return True


@dataclass
class Rollout:
    """
    The rollout between env steps (SB3's ``_last_obs`` and more). Saved only by an online checkpoint, with the
    model's and the buffer's state; ``save`` leaves it out.

    :param env: the VecEnv it steps
    :param observations: the envs' last observations
    :param seed_base: the seed of its episodes' resets (:func:`episode_seed`)
    :param seeded: whether its episodes start from seeded resets (:func:`seedable`)
    """

    env: VecEnv
    observations: Any
    seed_base: int
    seeded: bool
    context: Any = None
    episode_starts: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    rewards: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    episode_steps: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    #: Per env, the episodes started so far (the current one included).
    episode_counts: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    #: Per env, the steps of its episode in progress: (state, next state, action, reward).
    partial: list[list[tuple[np.ndarray, np.ndarray, np.ndarray, float]]] = field(default_factory=list)
    #: Per env, the actions of its episode in progress exactly as the env received them (for the replay).
    env_actions: list[list[np.ndarray]] = field(default_factory=list)

    @classmethod
    def start(cls, env: VecEnv, seed_base: int) -> Rollout:
        """New episodes in every env of ``env``."""
        n = env.num_envs
        rollout = cls(
            env=env, observations=env.reset(), seed_base=seed_base, seeded=seedable(env),
            episode_starts=np.ones(n, bool), rewards=np.zeros(n, np.float32), episode_steps=np.zeros(n, np.int64),
            episode_counts=np.ones(n, np.int64), partial=[[] for _ in range(n)], env_actions=[[] for _ in range(n)],
        )  # fmt: skip
        for i in range(n):
            rollout.reset_env(i)
        return rollout

    def reset_env(self, i: int) -> None:
        """
        Start env ``i``'s current episode again from its seeded reset (after the VecEnv's own reset, which an
        unseeded reset would leave to the env's generator); nothing where the rollout is not seeded.
        """
        if not self.seeded:
            return
        seed = episode_seed(self.seed_base, i, int(self.episode_counts[i]) - 1)
        observation, _ = self.env.env_method("reset", seed=seed, indices=[i])[0]
        _set_row(self.observations, i, observation)

    def record(self, i: int, step: tuple[np.ndarray, np.ndarray, np.ndarray, float], env_action: np.ndarray) -> None:
        """Keep a step of env ``i``'s episode in progress, with the action as the env received it."""
        self.partial[i].append(step)
        self.env_actions[i].append(np.array(env_action, copy=True))

    def end_episode(self, i: int) -> None:
        """Env ``i``'s episode ended (its steps are stored): it starts the next from its seeded reset."""
        self.partial[i], self.env_actions[i] = [], []
        self.episode_counts[i] += 1
        self.reset_env(i)

    def replay(self) -> list[int]:
        """
        Bring every env of :attr:`env` (a new VecEnv, after a resume) to where the saved rollout's were: each
        episode in progress is replayed from its seeded reset with its actions. An env whose replay does not give
        the saved observation (an env whose dynamics depend on more than its reset seed and the actions), or every
        env of an unseeded rollout, drops its episode in progress and starts the next one.

        :return: the envs whose episode in progress was dropped
        """
        dropped = []
        for i in range(self.env.num_envs):
            if self.seeded:
                seed = episode_seed(self.seed_base, i, int(self.episode_counts[i]) - 1)
                observation, _ = self.env.env_method("reset", seed=seed, indices=[i])[0]
                for action in self.env_actions[i]:
                    observation = self.env.env_method("step", action, indices=[i])[0][0]
                if _same_row(self.observations, i, observation):
                    continue
            dropped.append(i)
        if dropped and not self.seeded:
            self.observations = self.env.reset()
        for i in dropped:
            self.episode_starts[i], self.rewards[i], self.episode_steps[i] = True, 0.0, 0
            self.end_episode(i)
        return dropped
