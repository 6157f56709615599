"""
Offline-to-online fine-tuning: :meth:`OnlineFineTuning.learn_online` rolls the current policy out in its env,
keeps the completed episodes in an :class:`~sb3_adt.common.online_buffer.OnlineBuffer`, and goes on training the
critic and the actor on a fixed mix of offline and online rows (d3rlpy's ``fit_online``, CORL's offline-to-online
IQL). It is a base of :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm`, so V-ADT, IQL and DT have it.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.callbacks import BaseCallback, ProgressBarCallback
from stable_baselines3.common.noise import ActionNoise, VectorizedActionNoise
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.vec_env import VecEnv

from sb3_adt.common import callbacks, save_util
from sb3_adt.common.context import TransformerContext
from sb3_adt.common.datasets import OfflineData, observation_to_state
from sb3_adt.common.evaluation import predict_takes_rewards
from sb3_adt.common.online_buffer import MixedSampler, OnlineBuffer, carry_rng, check_buffer_memory
from sb3_adt.common.relabel import dataset_tensors, relabel_rows
from sb3_adt.common.samplers import SegmentSampler, TransitionSampler
from sb3_adt.common.validation import check_int, check_range

SelfOnline = TypeVar("SelfOnline", bound="OnlineFineTuning")
#: Offsets of the online samplers' seeds from the model's (the offline samplers use seed and seed + 1).
_SEED_OFFSETS = {"offline_critic": 2, "online_critic": 3, "online_segments": 4}


def _offset_seed(seed: int | None, name: str) -> int | None:
    return None if seed is None else seed + _SEED_OFFSETS[name]


def check_train_freq(train_freq: int | tuple[int, str]) -> tuple[int, str]:
    """SB3's ``train_freq``: an int (env steps) or ``(n, "step")`` / ``(n, "episode")``, as ``(n, unit)``."""
    frequency, unit = (train_freq, "step") if not isinstance(train_freq, tuple) else train_freq
    check_int("train_freq", frequency, 1)
    if unit not in ("step", "episode"):
        raise ValueError(f"The unit of train_freq must be 'step' or 'episode', got {unit!r}")
    return int(frequency), unit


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


@dataclass
class _Rollout:
    """The rollout between env steps, kept between ``learn_online`` calls and never saved (SB3's ``_last_obs``)."""

    env: VecEnv
    observations: Any
    context: Any = None
    episode_starts: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    rewards: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    episode_steps: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    # Per env, the steps of its episode in progress: (state, next state, action, reward).
    partial: list[list[tuple[np.ndarray, np.ndarray, np.ndarray, float]]] = field(default_factory=list)


class OnlineFineTuning:
    """
    ``learn_online``, ``save_replay_buffer`` and ``load_replay_buffer`` of the offline algorithms (a base class of
    :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm`).
    """

    #: None where ``learn_online`` works; otherwise the reason it is refused (G-ADT and HIQL).
    online_refusal: ClassVar[str | None] = None
    #: The online episodes (None before the first ``learn_online``); saved apart, by ``save_replay_buffer``.
    replay_buffer: OnlineBuffer | None = None
    # Critic steps taken online (the pretraining's are _critic_num_timesteps); the default is for older zips.
    _online_critic_updates: int = 0
    _online_rollout: _Rollout | None = None
    # Declared for the type checker; set by BaseAlgorithm and OfflineAlgorithm.
    policy: Any
    env: VecEnv | None
    num_timesteps: int
    seed: int | None
    device: th.device
    verbose: int
    critic_batch_size: int
    _segment_sampler: Any
    _pending_rng_state: dict | None
    _compiled_actor_loss: Any
    critic_pretrained: bool
    _episode_num: int
    start_time: float
    ep_info_buffer: deque | None
    ep_success_buffer: deque | None

    # ---- the replay buffer -----------------------------------------------------------------------------------

    def save_replay_buffer(self, path: str | Any) -> None:
        """
        Save the online replay buffer as a pickle file, as SB3's off-policy algorithms do (``.pkl`` is appended to
        a path without a suffix); ``save`` never includes it.

        :param path: the file, or an open binary file
        """
        if self.replay_buffer is None:
            raise ValueError("This model has no replay buffer: it is made by the first learn_online().")
        save_to_pkl(path, self.replay_buffer, self.verbose)

    def load_replay_buffer(self, path: str | Any) -> None:
        """
        Load a replay buffer saved by :meth:`save_replay_buffer`; its spaces must be the model's.

        :param path: the file, or an open binary file
        """
        buffer = load_from_pkl(path, self.verbose)
        if not isinstance(buffer, OnlineBuffer):
            raise ValueError(f"{path!r} holds a {type(buffer).__name__}, not an sb3_adt OnlineBuffer.")
        ours = (self.observation_space, self.action_space, self.policy.state_dim)  # type: ignore[attr-defined]
        if (buffer.observation_space, buffer.action_space, buffer.state_dim) != ours:
            raise ValueError(
                f"The replay buffer in {path!r} has the spaces {buffer.observation_space}, {buffer.action_space} "
                f"(state of {buffer.state_dim}), not the model's {ours[0]}, {ours[1]} (state of {ours[2]})."
            )
        self.replay_buffer = buffer

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "replay_buffer", "_online_rollout"]  # type: ignore[misc]

    # ---- relabeling --------------------------------------------------------------------------------------------

    def _relabel_online(self, data: OfflineData, states: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Prompts and loss weights of the rows of ``data`` (the online buffer's); ``states`` and ``actions`` are those
        rows normalized and scaled. The critic's algorithms label a row from its state and action alone; DT, whose
        prompt is the return-to-go of the row's own episode, overrides this.
        """
        return relabel_rows(self._relabel, states, actions, self.device)  # type: ignore[attr-defined]

    def _online_transition_sampler(self, data: OfflineData, old: TransitionSampler | None) -> TransitionSampler:
        states, next_states, actions = dataset_tensors(data, self.policy, self.device)
        rewards = data.rewards * self.reward_scale + self.reward_shift  # type: ignore[attr-defined]
        sampler = TransitionSampler(
            states, actions, rewards, next_states, data.terminations.astype(np.float32), device=self.device,
            seed=_offset_seed(self.seed, "online_critic"),
        )  # fmt: skip
        return carry_rng(sampler, old)

    def _online_segment_sampler(self, data: OfflineData, old: SegmentSampler | None) -> SegmentSampler:
        states, _, actions = dataset_tensors(data, self.policy, self.device)
        prompts, weights = self._relabel_online(data, states, actions)
        sampler = SegmentSampler(
            states, actions, prompts, weights, data.timesteps, data.episode_starts, data.episode_lengths,
            self.context_len, device=self.device, seed=_offset_seed(self.seed, "online_segments"),  # type: ignore[attr-defined]
            anchor=self.segment_anchor,  # type: ignore[attr-defined]
        )  # fmt: skip
        return carry_rng(sampler, old)

    # ---- fine-tuning ---------------------------------------------------------------------------------------------

    def learn_online(
        self: SelfOnline,
        total_timesteps: int,
        env: GymEnv | None = None,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        utd_ratio: float = 1.0,
        online_fraction: float = 0.5,
        buffer_size: int = 1_000_000,
        action_noise: ActionNoise | None = None,
        learning_starts: int = 0,
        train_freq: int | tuple[int, str] = 1,
        relabel_interval: int = 100,
    ) -> SelfOnline:
        """
        Fine-tune in the env for ``total_timesteps`` env steps (summed over the envs of a VecEnv).

        The current policy acts through ``predict``, with the context and prompt that ``predict`` keeps per env
        (DT's return-to-go is fed the rewards, as in evaluation) and the action noise added in the scaled action
        space as SB3 adds it (the noisy action is the one the context records). Every completed episode goes into
        ``replay_buffer`` (first in first out, ``buffer_size`` steps; the offline dataset is never written). Every
        ``train_freq``, once ``learning_starts`` steps are collected, ``utd_ratio`` gradient steps per env step are
        taken, each a critic step (V-ADT, IQL) and an actor step on batches of which ``online_fraction`` is online
        rows and the rest offline ones. The critic sees a new episode at its next step; the actor's segments are
        relabeled with the current critic every ``relabel_interval`` env steps.

        Why relabel often: the policy acts on the prompt of the critic it has now, but its actor was trained on the
        prompts of the critic at the last relabeling. While the critic trains on online data its values move (they
        rise where the online episodes gather), so between relabelings the prompt at acting time drifts beyond the
        prompts the actor was trained on, and the episodes it collects then teach that drift on. Relabeling every
        1,000 env steps broke V-ADT's stitch policy this way, and every 100 kept it (the measurement is in
        RESULTS.md, "Offline-to-online"); a relabeling costs a forward pass of the critic over every row.

        ``num_timesteps`` counts env steps here (SB3's online meaning), as do callbacks, the progress bar,
        ``learning_starts`` and the learning-rate schedule's progress; ``_n_updates`` goes on counting actor steps.
        Unlike SB3, the steps before ``learning_starts`` are the policy's, not uniform random actions: the policy
        is pretrained, and exploring is the job of ``action_noise``.

        Saving: ``save`` holds the weights, optimizers, counters and random state, and ``save_replay_buffer`` the
        online episodes; both load back exactly, and a run loaded and continued in a new env equals the saved run
        continued in the same new env (the weights, the optimizers and the buffer to the last bit). An env's state
        cannot be saved, so the episodes in progress at the save are dropped and the new env starts new episodes,
        as the uninterrupted run does when it is given a new env. Each call ends with the actor's segments
        relabeled by the final critic, as a loaded model's are; numpy's global generator, which SB3's action noise
        draws from, is saved and resumed with torch's.

        :param total_timesteps: env steps to take
        :param env: the env to fine-tune in (default: the model's); its spaces must be the dataset's, and it is
            kept as the model's env
        :param callback: callback(s) called after every env step (of all envs at once)
        :param log_interval: episodes between two logger dumps
        :param tb_log_name: the name of the run for TensorBoard logging (default: the algorithm's and ``_online``)
        :param reset_num_timesteps: whether to reset ``num_timesteps`` and start new episodes
        :param progress_bar: display a progress bar over the env steps, using tqdm and rich
        :param utd_ratio: gradient steps per env step (the update-to-data ratio); fractions accumulate
        :param online_fraction: the share of every batch drawn from the online buffer once it holds an episode
        :param buffer_size: the most steps the online buffer holds
        :param action_noise: SB3 action noise added to the actions (exploration), None for none
        :param learning_starts: env steps collected before the first gradient step
        :param train_freq: train every this many env steps, or ``(n, "episode")`` every n episodes (SB3's)
        :param relabel_interval: env steps between two relabelings of the actor's segments with the critic (with
            ``utd_ratio`` it bounds the critic steps between the prompts the actor trains on and those it acts on)
        :return: the model
        """
        if self.online_refusal is not None:
            raise NotImplementedError(f"{type(self).__name__}.learn_online is not available: {self.online_refusal}")
        check_int("total_timesteps", total_timesteps, 1)
        check_range("utd_ratio", utd_ratio, 0.0, low_open=True)
        if not np.isfinite(utd_ratio):
            raise ValueError(f"utd_ratio must be finite, got {utd_ratio}")
        check_range("online_fraction", online_fraction, 0.0, 1.0)
        check_int("buffer_size", buffer_size, 1)
        check_int("learning_starts", learning_starts, 0)
        check_int("relabel_interval", relabel_interval, 1)
        check_int("log_interval", log_interval, 1)
        frequency, unit = check_train_freq(train_freq)
        if action_noise is not None and not isinstance(action_noise, ActionNoise):
            raise TypeError(f"action_noise must be an SB3 ActionNoise, got {type(action_noise).__name__}")
        data = self._require_data()  # type: ignore[attr-defined]
        if env is not None:
            self.set_env(maybe_make_env(env, self.verbose))  # type: ignore[attr-defined]  # refuses VecNormalize and other spaces
        if self.env is None:
            raise ValueError(
                f"learn_online needs an env: pass env=... or build the model with env=... ({type(self).__name__})."
            )
        if self.replay_buffer is None:
            state_dim, action_dim = self.policy.state_dim, self.policy.action_dim
            check_buffer_memory(buffer_size, state_dim, action_dim)
            space = self.observation_space  # type: ignore[attr-defined]
            self.replay_buffer = OnlineBuffer(buffer_size, space, self.action_space, state_dim)  # type: ignore[attr-defined]
        elif self.replay_buffer.buffer_size != buffer_size:
            raise ValueError(
                f"The model's replay buffer holds buffer_size={self.replay_buffer.buffer_size:,} steps, not "
                f"{buffer_size:,}: pass that buffer_size, or set model.replay_buffer = None to start a new one."
            )
        n_envs = self.env.num_envs
        if action_noise is not None and n_envs > 1 and not isinstance(action_noise, VectorizedActionNoise):
            action_noise = VectorizedActionNoise(action_noise, n_envs)
        parts: list[Any] = [c for c in (callback if isinstance(callback, list) else [callback]) if c is not None]
        if progress_bar:
            parts.append(ProgressBarCallback())
        name = tb_log_name or f"{type(self).__name__}_online"
        total_timesteps, cb = callbacks.setup_learn(self, total_timesteps, parts, reset_num_timesteps, name, False)
        if self.ep_info_buffer is None or reset_num_timesteps:
            self.ep_info_buffer = deque(maxlen=100)
            self.ep_success_buffer = deque(maxlen=100)
        if not self.critic_pretrained:
            self.pretrain_critic(progress_bar)  # type: ignore[attr-defined]
        resumed, self._pending_rng_state = self._pending_rng_state, None
        if resumed is not None:
            save_util.restore_torch_rng_state(resumed, self.device)
            if resumed.get("numpy") is not None:  # older zips lack it
                save_util.restore_numpy_rng_state(resumed["numpy"])
        if self._segment_sampler is None:
            self._segment_sampler = self._make_segment_sampler()  # type: ignore[attr-defined]
            if resumed is not None and resumed.get("segment_sampler") is not None:
                self._segment_sampler.set_rng_state(resumed["segment_sampler"])
        rollout = self._online_rollout
        if reset_num_timesteps or rollout is None or rollout.env is not self.env:
            rollout = self._online_rollout = self._reset_rollout(self.env)
        self._compiled_actor_loss = None
        trainer = _Trainer(self, data, online_fraction)
        try:
            self._fine_tune(cb, rollout, trainer, total_timesteps, log_interval, utd_ratio, action_noise,
                            learning_starts, frequency, unit, relabel_interval)  # fmt: skip
            if trainer.has_critic:
                # The model ends labeled by the critic it ends with, as a loaded model is: the prompts it acts on
                # are those its actor goes on training on, and a saved run resumes exactly.
                trainer.relabel(online=False)
        finally:
            # Offline training goes on from the offline part of the mix (relabeled by the fine-tuned critic).
            self._segment_sampler = trainer.segments.offline
        return self

    def _reset_rollout(self, env: VecEnv) -> _Rollout:
        n = env.num_envs
        return _Rollout(
            env=env, observations=env.reset(), episode_starts=np.ones(n, bool), rewards=np.zeros(n, np.float32),
            episode_steps=np.zeros(n, np.int64), partial=[[] for _ in range(n)],
        )  # fmt: skip

    def _fine_tune(
        self,
        callback: BaseCallback,
        rollout: _Rollout,
        trainer: _Trainer,
        total_timesteps: int,
        log_interval: int,
        utd_ratio: float,
        action_noise: ActionNoise | None,
        learning_starts: int,
        frequency: int,
        unit: str,
        relabel_interval: int,
    ) -> None:
        self.start_time = time.time_ns()
        callback.on_training_start(locals(), globals())
        logs: dict[str, Any] = {}
        owed, last_relabel = 0.0, self.num_timesteps
        going = True
        while going and self.num_timesteps < total_timesteps:
            callback.on_rollout_start()
            steps = episodes = 0
            while (steps if unit == "step" else episodes) < frequency and self.num_timesteps < total_timesteps:
                done = self._env_step(rollout, action_noise)
                steps += 1
                episodes += int(done.sum())
                callback.update_locals(locals())
                if not callback.on_step():
                    going = False
                    break
                if done.any() and self._episode_num % log_interval < int(done.sum()):
                    self._dump_online_logs(logs)
            callback.on_rollout_end()
            if not going or self.num_timesteps <= learning_starts:
                continue
            if self.num_timesteps - last_relabel >= relabel_interval:
                trainer.relabel()
                last_relabel = self.num_timesteps
            owed += utd_ratio * steps * rollout.env.num_envs
            n_updates, owed = int(owed), owed - int(owed)
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)  # type: ignore[attr-defined]
            for _ in range(n_updates):
                logs = trainer.update()
        callback.on_training_end()

    def _env_step(self, rollout: _Rollout, action_noise: ActionNoise | None) -> np.ndarray:
        """One step of every env; completed episodes go into the buffer. Returns the envs whose episode ended."""
        env, n = rollout.env, rollout.env.num_envs
        extra = {"rewards": rollout.rewards} if predict_takes_rewards(self) else {}
        actions, context = self.predict(  # type: ignore[attr-defined]
            rollout.observations, state=rollout.context, episode_start=rollout.episode_starts, deterministic=True,
            **extra,
        )  # fmt: skip
        actions = np.asarray(actions).reshape(n, -1)
        if action_noise is not None:
            scaled = np.clip(self.policy.scale_action(actions) + action_noise(), -1.0, 1.0)
            actions = self.policy.unscale_action(scaled)
            context = with_taken_actions(context, scaled)
        states = observation_to_state(rollout.observations, 1, self.policy.state_keys)
        new_observations, rewards, dones, infos = env.step(actions.reshape(n, *self.action_space.shape))  # type: ignore[attr-defined]
        rewards = np.asarray(rewards, dtype=np.float32)
        bad = np.flatnonzero(~np.isfinite(rewards))
        if len(bad):
            first = int(bad[0])
            raise ValueError(
                f"Env {first} of the VecEnv returned a non-finite reward ({rewards[first]}) at step "
                f"{int(rollout.episode_steps[first])} of its episode (num_timesteps={self.num_timesteps}). Nothing of "
                "that step was stored or trained on: find what makes the env return it, or clip its rewards."
            )
        self.num_timesteps += n
        next_states = observation_to_state(new_observations, 1, self.policy.state_keys).copy()  # type: ignore[arg-type]
        for done in np.flatnonzero(dones):
            terminal = infos[done].get("terminal_observation")
            if terminal is not None:
                next_states[done] = observation_to_state(terminal, 0, self.policy.state_keys).reshape(-1)
        self._update_info_buffer(infos, dones)  # type: ignore[attr-defined]
        for i in range(n):
            rollout.partial[i].append((states[i], next_states[i], actions[i].astype(np.float32), float(rewards[i])))
            if dones[i]:
                self._store_episode(rollout.partial[i], truncated=bool(infos[i].get("TimeLimit.truncated", False)))
                rollout.partial[i] = []
                self._episode_num += 1
                if isinstance(action_noise, VectorizedActionNoise):
                    action_noise.reset([i])
                elif action_noise is not None:
                    action_noise.reset()
        rollout.episode_steps = np.where(dones, 0, rollout.episode_steps + 1)
        rollout.observations, rollout.context = new_observations, context
        rollout.episode_starts, rollout.rewards = np.asarray(dones, bool), rewards
        return np.asarray(dones, bool)

    def _store_episode(self, steps: list[tuple[np.ndarray, np.ndarray, np.ndarray, float]], truncated: bool) -> None:
        states, next_states, actions, rewards = (np.stack([s[k] for s in steps]) for k in range(4))
        if not np.isfinite(next_states).all():
            raise ValueError("The env returned a non-finite terminal observation, refused as predict refuses one.")
        ends = np.zeros(len(steps), bool)
        ends[-1] = True
        assert self.replay_buffer is not None
        self.replay_buffer.add_episode(
            states, next_states, actions, rewards.astype(np.float32), ends & (not truncated), ends & truncated
        )

    def _dump_online_logs(self, logs: dict[str, Any]) -> None:
        assert self.replay_buffer is not None
        self.logger.record("time/episodes", self._episode_num, exclude="tensorboard")  # type: ignore[attr-defined]
        if self.ep_info_buffer:
            self.logger.record("rollout/ep_rew_mean", float(np.mean([e["r"] for e in self.ep_info_buffer])))  # type: ignore[attr-defined]
            self.logger.record("rollout/ep_len_mean", float(np.mean([e["l"] for e in self.ep_info_buffer])))  # type: ignore[attr-defined]
        if self.ep_success_buffer:
            self.logger.record("rollout/success_rate", float(np.mean(self.ep_success_buffer)))  # type: ignore[attr-defined]
        self.logger.record("online/buffer_steps", self.replay_buffer.size)  # type: ignore[attr-defined]
        self.logger.record("online/critic_updates", self._online_critic_updates)  # type: ignore[attr-defined]
        callbacks.dump_logs(self, logs)


class _Trainer:
    """
    The samplers of one ``learn_online`` and its gradient step. The critic's sampler is rebuilt before any step
    that follows a new episode (a copy of the buffer's rows, no forward pass); the actor's is rebuilt by
    :meth:`relabel` only.
    """

    def __init__(self, model: Any, data: OfflineData, online_fraction: float) -> None:
        self.model, self.data, self.online_fraction = model, data, online_fraction
        self.has_critic = getattr(model.policy, "critic", None) is not None
        self.critic_samples: MixedSampler | None = None
        if self.has_critic:
            offline = model._make_transition_sampler()
            # Not the pretraining's stream again: the same seed would redraw its first batches.
            offline.rng = np.random.default_rng(_offset_seed(model.seed, "offline_critic"))
            self.critic_samples = MixedSampler(offline, None, online_fraction)
        self.segments = MixedSampler(model._segment_sampler, None, online_fraction)
        self._critic_seen = -1
        self.relabel(offline=False)  # the offline segments were just labeled by the current critic

    def relabel(self, offline: bool = True, online: bool = True) -> None:
        """
        Relabel the actor's segments, offline and online, with the current critic (DT's offline prompts never
        change, so only its online part is rebuilt).

        Why at an interval and not at every step: a relabeling is a forward pass of the critic over every offline
        and online row, which costs as much as hundreds of gradient steps on a large dataset, while the critic's
        values move little between two steps (its target Q moves at the polyak rate); the interval bounds that
        cost to a fixed share of training's, and new episodes reach the actor within it.
        """
        model, buffer = self.model, self.model.replay_buffer
        if self.has_critic and offline:
            self.segments.offline = carry_rng(model._make_segment_sampler(), self.segments.offline)
            model._segment_sampler = self.segments.offline
        if online and buffer is not None and buffer.n_episodes:
            self.segments.online = model._online_segment_sampler(buffer.as_data(), self.segments.online)

    def update(self) -> dict[str, Any]:
        """One critic step (when there is a critic) and one actor step on the mixed batches; their logs."""
        model, buffer = self.model, self.model.replay_buffer
        logs: dict[str, Any] = {}
        if self.critic_samples is not None:
            if buffer is not None and buffer.n_episodes and buffer.n_added != self._critic_seen:
                old = self.critic_samples.online
                self.critic_samples.online = model._online_transition_sampler(buffer.as_data(), old)
                self._critic_seen = buffer.n_added
            logs.update({f"critic_{k}": v for k, v in model._critic_update(self.critic_samples).items()})
            model._online_critic_updates += 1
        model._segment_sampler = self.segments
        try:
            logs.update(model.train_step())
        finally:
            # Between steps (a checkpoint's save, a later offline learn) the model's sampler is the offline one.
            model._segment_sampler = self.segments.offline
        return logs
