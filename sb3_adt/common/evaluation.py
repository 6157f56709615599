"""
Evaluation that feeds each step's rewards to ``predict``.

SB3's ``evaluate_policy`` calls ``model.predict(observation, state, episode_start, deterministic)``: a policy
never sees the rewards. DT's return-to-go prompt must be decremented by them, so this module's
:func:`evaluate_policy` (same arguments and returns as SB3's) also passes ``rewards=`` to every ``predict`` that
accepts it (DT's); for every other model (V-ADT, G-ADT, IQL, or any SB3 model) it behaves like SB3's.
"""

from __future__ import annotations

import inspect
import os
import warnings
from collections.abc import Callable
from typing import Any, Literal, cast, overload

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecMonitor, is_vecenv_wrapped, sync_envs_normalization


def predict_takes_rewards(model: Any) -> bool:
    """Whether ``model.predict`` accepts a ``rewards`` keyword (DT); the others are called as in SB3."""
    try:
        return "rewards" in inspect.signature(model.predict).parameters
    except (TypeError, ValueError):
        return False


@overload
def evaluate_policy(
    model: Any,
    env: gym.Env | VecEnv,
    n_eval_episodes: int = ...,
    deterministic: bool = ...,
    render: bool = ...,
    callback: Callable[[dict[str, Any], dict[str, Any]], None] | None = ...,
    reward_threshold: float | None = ...,
    return_episode_rewards: Literal[False] = ...,
    warn: bool = ...,
) -> tuple[float, float]: ...


@overload
def evaluate_policy(
    model: Any,
    env: gym.Env | VecEnv,
    n_eval_episodes: int = ...,
    deterministic: bool = ...,
    render: bool = ...,
    callback: Callable[[dict[str, Any], dict[str, Any]], None] | None = ...,
    reward_threshold: float | None = ...,
    *,
    return_episode_rewards: Literal[True],
    warn: bool = ...,
) -> tuple[list[float], list[int]]: ...


@overload
def evaluate_policy(
    model: Any,
    env: gym.Env | VecEnv,
    n_eval_episodes: int = ...,
    deterministic: bool = ...,
    render: bool = ...,
    callback: Callable[[dict[str, Any], dict[str, Any]], None] | None = ...,
    reward_threshold: float | None = ...,
    return_episode_rewards: bool = ...,
    warn: bool = ...,
) -> tuple[float, float] | tuple[list[float], list[int]]: ...


def evaluate_policy(
    model: Any,
    env: gym.Env | VecEnv,
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    render: bool = False,
    callback: Callable[[dict[str, Any], dict[str, Any]], None] | None = None,
    reward_threshold: float | None = None,
    return_episode_rewards: bool = False,
    warn: bool = True,
) -> tuple[float, float] | tuple[list[float], list[int]]:
    """
    Run ``n_eval_episodes`` episodes and return the mean and std of their returns, like SB3's ``evaluate_policy``,
    passing to ``model.predict`` the rewards of the previous step when it takes ``rewards`` (DT's return-to-go).

    The episodes are spread evenly over the envs of a VecEnv (env ``i`` runs ``(n_eval_episodes + i) // n_envs``
    of them) so that short episodes do not bias the result. Returns and lengths come from a ``Monitor`` when the
    env has one (the true episode, before other wrappers change rewards), otherwise from the rewards seen here.

    :param model: anything with ``predict(observation, state, episode_start, deterministic[, rewards])``
    :param env: the evaluation env, or a VecEnv
    :param n_eval_episodes: number of episodes
    :param deterministic: whether to use deterministic actions
    :param render: whether to render the env
    :param callback: called after each step with ``(locals(), globals())``
    :param reward_threshold: if given, raise an ``AssertionError`` when the mean return is below it
    :param return_episode_rewards: return the per-episode returns and lengths instead of their mean and std
    :param warn: warn when the env has no ``Monitor`` wrapper
    :return: ``(mean_return, std_return)``, or ``(returns, lengths)`` with ``return_episode_rewards``
    """
    if not isinstance(env, VecEnv):
        env = DummyVecEnv([lambda: env])  # type: ignore[list-item, return-value]
    monitored = is_vecenv_wrapped(env, VecMonitor) or env.env_is_wrapped(Monitor)[0]
    if not monitored and warn:
        warnings.warn(
            "The evaluation env is not wrapped with a Monitor: returns and lengths are those seen by the policy, "
            "after any reward-changing wrapper. Wrap it with stable_baselines3.common.monitor.Monitor.",
            UserWarning,
        )
    n_envs = env.num_envs
    targets = np.array([(n_eval_episodes + i) // n_envs for i in range(n_envs)], dtype=int)
    counts = np.zeros(n_envs, dtype=int)
    running_returns, running_lengths = np.zeros(n_envs), np.zeros(n_envs, dtype=int)
    episode_returns: list[float] = []
    episode_lengths: list[int] = []
    feed_rewards = predict_takes_rewards(model)
    observations = env.reset()
    state = None
    episode_starts = np.ones(n_envs, dtype=bool)
    rewards = np.zeros(n_envs, dtype=np.float32)
    while np.any(counts < targets):
        kwargs = {"rewards": rewards} if feed_rewards else {}
        actions, state = model.predict(
            observations, state=state, episode_start=episode_starts, deterministic=deterministic, **kwargs
        )
        observations, rewards, dones, infos = env.step(actions)
        running_returns += rewards
        running_lengths += 1
        for i in range(n_envs):
            if counts[i] >= targets[i]:
                continue
            # `info` and `done` are the names SB3's callbacks (EvalCallback's success logger) read in locals().
            info, done = infos[i], bool(dones[i])
            if callback is not None:
                callback(locals(), globals())
            if not done:
                continue
            episode = info.get("episode")
            if monitored and episode is None:
                # Monitor reports only the end of a whole episode (e.g. not a lost life under Atari wrappers).
                running_returns[i], running_lengths[i] = 0.0, 0
                continue
            monitor_episode = cast(dict[str, Any], episode)  # not None when monitored (checked above)
            episode_returns.append(float(monitor_episode["r"]) if monitored else float(running_returns[i]))
            episode_lengths.append(int(monitor_episode["l"]) if monitored else int(running_lengths[i]))
            counts[i] += 1
            running_returns[i], running_lengths[i] = 0.0, 0
        episode_starts = np.asarray(dones, dtype=bool)
        if render:
            env.render()
    mean_return, std_return = float(np.mean(episode_returns)), float(np.std(episode_returns))
    if reward_threshold is not None:
        assert mean_return > reward_threshold, f"Mean return {mean_return:.2f} below the threshold {reward_threshold}"
    if return_episode_rewards:
        return episode_returns, episode_lengths
    return mean_return, std_return


class RewardFeedingEvalCallback(EvalCallback):
    """
    SB3's ``EvalCallback`` (same arguments, printed lines, logs, best-model saving and ``evaluations.npz``)
    evaluating through :func:`evaluate_policy` above, so DT's return-to-go is decremented during periodic
    evaluation.
    """

    def __init__(self, *args: Any, normalize: Callable[[float], float] | None = None, **kwargs: Any) -> None:
        """
        :param args: see SB3's ``EvalCallback``
        :param normalize: optional map of a mean return to a normalized score, logged as ``eval/normalized_score``
        :param kwargs: see SB3's ``EvalCallback``
        """
        super().__init__(*args, **kwargs)
        self.normalize = normalize

    def _on_step(self) -> bool:
        if self.eval_freq <= 0 or self.n_calls % self.eval_freq != 0:
            return True
        return self.evaluate_now()

    def evaluate_now(self) -> bool:
        """Evaluate, log and save now (as at every ``eval_freq`` calls); returns whether to continue training."""
        if self.model.get_vec_normalize_env() is not None:
            try:
                sync_envs_normalization(self.training_env, self.eval_env)
            except AttributeError as error:  # SB3's EvalCallback reports it the same way
                raise AssertionError(
                    "Training and eval env are not wrapped the same way, see "
                    "https://stable-baselines3.readthedocs.io/en/master/guide/callbacks.html#evalcallback."
                ) from error
        self._is_success_buffer = []
        returns, lengths = evaluate_policy(
            self.model, self.eval_env, n_eval_episodes=self.n_eval_episodes, deterministic=self.deterministic,
            render=self.render, warn=self.warn, return_episode_rewards=True, callback=self._log_success_callback,
        )  # fmt: skip
        mean_return, std_return = float(np.mean(returns)), float(np.std(returns))
        mean_length, std_length = float(np.mean(lengths)), float(np.std(lengths))
        self.last_mean_reward = mean_return
        if self.log_path is not None:
            self.evaluations_timesteps.append(self.num_timesteps)
            self.evaluations_results.append(returns)
            self.evaluations_length.append(lengths)
            extra: dict[str, Any] = {"successes": self.evaluations_successes} if self._is_success_buffer else {}
            if self._is_success_buffer:
                self.evaluations_successes.append(self._is_success_buffer)
            np.savez(
                self.log_path, timesteps=self.evaluations_timesteps, results=self.evaluations_results,
                ep_lengths=self.evaluations_length, **extra,
            )  # fmt: skip
        if self.verbose >= 1:
            print(f"Eval num_timesteps={self.num_timesteps}, episode_reward={mean_return:.2f} +/- {std_return:.2f}")
            print(f"Episode length: {mean_length:.2f} +/- {std_length:.2f}")
        self.logger.record("eval/mean_reward", mean_return)
        self.logger.record("eval/mean_ep_length", mean_length)
        if self.normalize is not None:
            self.logger.record("eval/normalized_score", float(self.normalize(mean_return)))
        if self._is_success_buffer:
            success_rate = float(np.mean(self._is_success_buffer))
            if self.verbose >= 1:
                print(f"Success rate: {100 * success_rate:.2f}%")
            self.logger.record("eval/success_rate", success_rate)
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(self.num_timesteps)
        continue_training = True
        if mean_return > self.best_mean_reward:
            if self.verbose >= 1:
                print("New best mean reward!")
            if self.best_model_save_path is not None:
                self.model.save(os.path.join(self.best_model_save_path, "best_model"))
            self.best_mean_reward = mean_return
            if self.callback_on_new_best is not None:
                continue_training = self.callback_on_new_best.on_step()
        if self.callback is not None:
            continue_training = continue_training and self._on_event()
        return continue_training
