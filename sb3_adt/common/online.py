"""
Offline-to-online fine-tuning: :meth:`OnlineFineTuning.learn_online` rolls the current policy out in its env,
keeps the completed episodes in an :class:`~sb3_adt.common.online_buffer.OnlineBuffer`, and goes on training the
critic and the actor on a mix of offline and online rows (d3rlpy's ``fit_online``, CORL's offline-to-online IQL),
the actor's batches labeled when drawn by the critic that acts (:mod:`sb3_adt.common.online_labels`). It is a base
of :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm`, so V-ADT, IQL and DT have it.
"""

from __future__ import annotations

import os
import time
import warnings
from collections import deque
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import minari
import numpy as np
import torch as th
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.callbacks import BaseCallback, ProgressBarCallback
from stable_baselines3.common.noise import ActionNoise, VectorizedActionNoise
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback

from sb3_adt.common import callbacks, save_util
from sb3_adt.common.context import TransformerContext
from sb3_adt.common.datasets import OfflineData, observation_to_state
from sb3_adt.common.online_buffer import OnlineBuffer, carry_rng, check_buffer_memory, online_count
from sb3_adt.common.online_checkpoint import (
    BUFFER_FILE,
    MODEL_FILE,
    OnlineRun,
    latest_checkpoint,
    prepare_resume,
    read_run_state,
)
from sb3_adt.common.online_labels import PromptRange
from sb3_adt.common.online_rollout import Rollout, rollout_base_seed, with_taken_actions
from sb3_adt.common.online_trainer import OnlineTrainer, offset_seed
from sb3_adt.common.precision import compile_enabled, compiled
from sb3_adt.common.relabel import dataset_tensors
from sb3_adt.common.samplers import SegmentSampler, TransitionSampler
from sb3_adt.common.training_loop import OfflineTrainingLoop, actor_loss
from sb3_adt.common.validation import check_int, check_range

SelfOnline = TypeVar("SelfOnline", bound="OnlineFineTuning")


def check_train_freq(train_freq: int | tuple[int, str]) -> tuple[int, str]:
    """SB3's ``train_freq``: an int (env steps) or ``(n, "step")`` / ``(n, "episode")``, as ``(n, unit)``."""
    frequency, unit = (train_freq, "step") if not isinstance(train_freq, tuple) else train_freq
    check_int("train_freq", frequency, 1)
    if unit not in ("step", "episode"):
        raise ValueError(f"The unit of train_freq must be 'step' or 'episode', got {unit!r}")
    return int(frequency), unit


class OnlineFineTuning(OfflineTrainingLoop):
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
    _online_rollout: Rollout | None = None
    # The loop state of the learn_online that runs (None between calls), for OnlineCheckpointCallback.
    _online_run: OnlineRun | None = None
    # The samplers of the learn_online that runs (None between calls).
    _online_trainer: OnlineTrainer | None = None
    # Declared for the type checker; set by OfflineAlgorithm.
    dataset_id: str | None
    set_dataset: Callable[[str], None]
    critic_batch_size: int
    context_len: int
    segment_anchor: str
    reward_scale: float
    reward_shift: float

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
        ours = (self.observation_space, self.action_space, self.policy.state_dim)
        if (buffer.observation_space, buffer.action_space, buffer.state_dim) != ours:
            raise ValueError(
                f"The replay buffer in {path!r} has the spaces {buffer.observation_space}, {buffer.action_space} "
                f"(state of {buffer.state_dim}), not the model's {ours[0]}, {ours[1]} (state of {ours[2]})."
            )
        self.replay_buffer = buffer

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "replay_buffer", "_online_rollout", "_online_trainer", "_online_run"]

    # ---- the online samplers -----------------------------------------------------------------------------------

    def _relabel_online(self, data: OfflineData, states: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Stored prompts and loss weights of the rows of ``data`` (the online buffer's) for an algorithm without a
        critic; ``states`` and ``actions`` are those rows normalized and scaled. The critic's algorithms label
        every batch when it is drawn (:class:`~sb3_adt.common.online_labels.LabeledSegments`), so their stored
        labels are never read: placeholders. DT, whose prompt is the return-to-go of the row's own episode,
        overrides this.
        """
        prompt_dim = self.policy.high_level.prompt_dim
        return states.new_zeros(len(states), prompt_dim), states.new_ones(len(states))

    def _online_transition_sampler(self, data: OfflineData, old: TransitionSampler | None) -> TransitionSampler:
        states, next_states, actions = dataset_tensors(data, self.policy, self.device)
        rewards = data.rewards * self.reward_scale + self.reward_shift
        sampler = TransitionSampler(
            states, actions, rewards, next_states, data.terminations.astype(np.float32), device=self.device,
            seed=offset_seed(self.seed, "online_critic"),
        )  # fmt: skip
        return carry_rng(sampler, old)

    def _online_segment_sampler(self, data: OfflineData, old: SegmentSampler | None) -> SegmentSampler:
        states, _, actions = dataset_tensors(data, self.policy, self.device)
        prompts, weights = self._relabel_online(data, states, actions)
        sampler = SegmentSampler(
            states, actions, prompts, weights, data.timesteps, data.episode_starts, data.episode_lengths,
            self.context_len, device=self.device, seed=offset_seed(self.seed, "online_segments"),
            anchor=self.segment_anchor,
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
        online_ramp: int = 1_000,
        relabel_interval: int | None = None,
    ) -> SelfOnline:
        """
        Fine-tune in the env for ``total_timesteps`` env steps (summed over the envs of a VecEnv).

        The current policy acts through ``predict``, with the context and prompt that ``predict`` keeps per env
        (DT's return-to-go is fed the rewards, as in evaluation) and the action noise added in the scaled action
        space as SB3 adds it (the noisy action is the one the context records). Every completed episode goes into
        ``replay_buffer`` (first in first out, ``buffer_size`` steps; the offline dataset is never written). Every
        ``train_freq``, once ``learning_starts`` steps are collected, ``utd_ratio`` gradient steps per env step are
        taken, each a critic step (V-ADT, IQL) and an actor step on batches mixing online and offline rows: the
        online share grows with the buffer, to ``online_fraction`` once it holds ``online_ramp`` steps. Each new
        episode reaches the critic and the actor at their next step.

        One critic for acting and for learning: the prompts and AWR weights of every actor batch are computed when
        it is drawn, from the critic that acts (V-ADT's prompt V(s) and its weight exp(beta (Q - V)); IQL's weight),
        for the batch's rows only. The actor never trains on the labels of an older critic than the one whose
        prompts it acts on, at any ``utd_ratio`` and number of envs (the measurement that chose this, and what it
        replaced, are on the docs page "Fine-tuning online"). The range of the prompts the actor trained on is kept,
        and the share of acting prompts outside it is logged (``online/prompt_outside_share``). The dataset's
        segments are drawn uniformly here whatever ``segment_sampling`` says (weighted draws would need the weight
        mass of every segment under the critic that acts, a pass over the dataset at every critic update).

        ``num_timesteps`` counts env steps here (SB3's online meaning), as do callbacks, the progress bar,
        ``learning_starts`` and the learning-rate schedule's progress; ``_n_updates`` goes on counting actor steps,
        and the warm-up with it. Unlike SB3, the steps before ``learning_starts`` are the policy's, not uniform
        random actions: the policy is pretrained, and exploring is the job of ``action_noise``. With ``compile``
        on (or ``"auto"`` and enough updates ahead), the actor's loss and the critic's run compiled, as in ``learn``.

        Saving: ``save`` holds the weights, optimizers, counters and random state, and ``save_replay_buffer`` the
        online episodes; both load back exactly, and a run loaded and continued in a new env equals the saved run
        continued in the same new env (the weights, the optimizers and the buffer to the last bit). An env's state
        cannot be saved, so the episodes in progress at the save are dropped and the new env starts new episodes,
        as the uninterrupted run does when it is given a new env. Each call ends with the dataset's segments
        relabeled by the final critic, as a loaded model's are; numpy's global generator, which SB3's action noise
        draws from, is saved and resumed with torch's. A run killed part-way resumes exactly from the checkpoints
        of :class:`~sb3_adt.common.online_checkpoint.OnlineCheckpointCallback` with :meth:`resume_online`: each
        episode starts from a reset seeded from the model's seed, so that its steps can be replayed.

        :param total_timesteps: env steps to take
        :param env: the env to fine-tune in (default: the model's); its spaces must be the dataset's, and it is
            kept as the model's env
        :param callback: callback(s) called after every env step (of all envs at once)
        :param log_interval: episodes between two logger dumps
        :param tb_log_name: the name of the run for TensorBoard logging (default: the algorithm's and ``_online``)
        :param reset_num_timesteps: whether to reset ``num_timesteps`` and start new episodes
        :param progress_bar: display a progress bar over the env steps, using tqdm and rich
        :param utd_ratio: gradient steps per env step (the update-to-data ratio); fractions accumulate
        :param online_fraction: the share of every batch drawn from the online buffer once it holds
            ``online_ramp`` steps
        :param buffer_size: the most steps the online buffer holds
        :param action_noise: SB3 action noise added to the actions (exploration), None for none
        :param learning_starts: env steps collected before the first gradient step
        :param train_freq: train every this many env steps, or ``(n, "episode")`` every n episodes (SB3's)
        :param online_ramp: the buffer's steps at which the online share reaches ``online_fraction``; below, it is
            ``online_fraction * steps / online_ramp`` (at most ``buffer_size``; 0: ``online_fraction`` from the
            first episode on, the mix of earlier versions)
        :param relabel_interval: removed: the actor's batches are labeled when drawn, by the critic that acts, so
            there is no relabeling to schedule. Passing it warns and changes nothing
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
        check_int("online_ramp", online_ramp, 0)
        check_int("log_interval", log_interval, 1)
        if relabel_interval is not None:
            warnings.warn(
                "learn_online(relabel_interval=...) is deprecated and ignored: the actor's batches are now labeled "
                "when they are drawn, by the critic that acts, so there is no relabeling to schedule. Drop the "
                "argument.",
                FutureWarning,
                stacklevel=2,
            )
        frequency, unit = check_train_freq(train_freq)
        if action_noise is not None and not isinstance(action_noise, ActionNoise):
            raise TypeError(f"action_noise must be an SB3 ActionNoise, got {type(action_noise).__name__}")
        self._require_data()
        if env is not None:
            self.set_env(maybe_make_env(env, self.verbose))  # refuses VecNormalize and other spaces
        if self.env is None:
            raise ValueError(
                f"learn_online needs an env: pass env=... or build the model with env=... ({type(self).__name__})."
            )
        if self.replay_buffer is None:
            state_dim, action_dim = self.policy.state_dim, self.policy.action_dim
            check_buffer_memory(buffer_size, state_dim, action_dim)
            self.replay_buffer = OnlineBuffer(buffer_size, self.observation_space, self.action_space, state_dim)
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
            self.pretrain_critic(progress_bar)
        resumed, self._pending_rng_state = self._pending_rng_state, None
        if resumed is not None:
            save_util.restore_torch_rng_state(resumed, self.device)
            if resumed.get("numpy") is not None:  # older zips lack it
                save_util.restore_numpy_rng_state(resumed["numpy"])
        if self._segment_sampler is None:
            self._segment_sampler = self._make_segment_sampler()
            if resumed is not None and resumed.get("segment_sampler") is not None:
                self._segment_sampler.set_rng_state(resumed["segment_sampler"])
        rollout = self._online_rollout
        if reset_num_timesteps or rollout is None or rollout.env is not self.env:
            rollout = self._online_rollout = Rollout.start(self.env, rollout_base_seed(self.seed, self.num_timesteps))
        trainer = OnlineTrainer(self, online_fraction, min(online_ramp, buffer_size))
        run = OnlineRun(
            total_timesteps=total_timesteps, log_interval=log_interval, utd_ratio=utd_ratio,
            learning_starts=learning_starts, frequency=frequency, unit=unit, online_fraction=online_fraction,
            ramp=trainer.segments.ramp, action_noise=action_noise,
            run_compiled=self._start_compiled(utd_ratio * (total_timesteps - self.num_timesteps)),
        )  # fmt: skip
        self._run_online(cb, rollout, trainer, run)
        return self

    def _run_online(self, callback: BaseCallback, rollout: Rollout, trainer: OnlineTrainer, run: OnlineRun) -> None:
        """The fine-tuning loop of ``learn_online`` and ``resume_online``, and what it leaves behind."""
        self._online_trainer, self._online_run = trainer, run
        try:
            self._fine_tune(callback, rollout, trainer, run)
        finally:
            self._online_trainer = self._online_run = None
            self._compiled_actor_loss = None
            if run.run_compiled:
                self._compile_critic(False)
            if trainer.has_critic:
                # Offline training (and a save) goes on from the dataset's segments labeled by the critic the
                # run ends with, as a loaded model's are.
                self._segment_sampler = carry_rng(self._make_segment_sampler(), trainer.segments.offline)

    @classmethod
    def resume_online(
        cls: type[SelfOnline],
        path: str | os.PathLike,
        env: GymEnv,
        dataset: str | minari.MinariDataset | OfflineData | None = None,
        callback: MaybeCallback = None,
        progress_bar: bool = False,
        tb_log_name: str | None = None,
        device: th.device | str = "auto",
    ) -> SelfOnline:
        """
        Continue an online run from a checkpoint of
        :class:`~sb3_adt.common.online_checkpoint.OnlineCheckpointCallback` to the end that its ``learn_online``
        call was given, with that call's arguments (the action noise in the state it had).

        An env's state cannot be saved: each episode in progress is replayed into ``env`` from its seeded reset
        with the actions it had received (:mod:`sb3_adt.common.online_rollout`). Where the replay gives the
        saved observations, the run goes on as the uninterrupted one did, and ends with the same weights,
        optimizers and buffer. An env whose replay differs (dynamics that depend on more than the reset seed and
        the actions, or an env wrapped in a VecEnv wrapper that changes observations) drops its episode in
        progress and starts a new one, with a warning: the run then goes on from an episode boundary.

        :param path: a checkpoint folder, or the ``save_path`` that holds them (the one of the most env steps)
        :param env: an env of the run's kind, as many envs as the run had (a new one: its state is rebuilt)
        :param dataset: the dataset the run trained on (default: the zip's dataset id, loaded locally)
        :param callback: callback(s) of the rest of the run (an OnlineCheckpointCallback goes on saving)
        :param progress_bar: display a progress bar over the remaining env steps
        :param tb_log_name: the name of the run for TensorBoard logging (default: the algorithm's and ``_online``)
        :param device: device to load the model on
        :return: the model, at the end of the run
        """
        folder = latest_checkpoint(path)
        state = read_run_state(folder)
        model = cls.load(folder / MODEL_FILE, env=env, device=device, dataset=dataset)
        if dataset is None and model.dataset_id is not None:
            model.set_dataset(model.dataset_id)  # a dataset id that is not local is an error that says so
        model.load_replay_buffer(folder / BUFFER_FILE)
        model._run_online(
            *prepare_resume(model, state, callback, progress_bar, tb_log_name or f"{cls.__name__}_online")
        )
        return model

    def _start_compiled(self, updates: float) -> bool:
        """Compile the actor's loss and the critic's losses for a run of ``updates`` steps where ``compile`` says."""
        run_compiled = compile_enabled(self.compile, int(updates))
        self._compiled_actor_loss = compiled(actor_loss) if run_compiled else None
        if run_compiled:
            self._compile_critic(True)
        if self.compile == "auto":
            self.logger.log(
                f"compile='auto': the {int(updates):,} online updates "
                f"{'run compiled' if run_compiled else 'run eagerly (too few for the compile to pay)'}"
            )
        return run_compiled

    def _compile_critic(self, enabled: bool) -> None:
        set_compiled = getattr(self.policy.critic, "set_compiled", None)  # the IQL critic has it
        if set_compiled is not None:
            set_compiled(enabled)

    def _fine_tune(self, callback: BaseCallback, rollout: Rollout, trainer: OnlineTrainer, run: OnlineRun) -> None:
        # The loop's counters live in ``run``, so that a checkpoint taken at any env step resumes the same round.
        self.start_time = time.time_ns()
        total_timesteps = run.total_timesteps  # noqa: F841 (SB3's ProgressBarCallback reads it from the locals)
        callback.on_training_start(locals(), globals())
        going = True
        while going and self.num_timesteps < run.total_timesteps:
            if run.round_steps == 0 and run.round_episodes == 0:
                callback.on_rollout_start()
            while run.round_done() is False and self.num_timesteps < run.total_timesteps:
                done = self._env_step(rollout, run.action_noise, trainer.prompt_range)
                run.round_steps += 1
                run.round_episodes += int(done.sum())
                callback.update_locals(locals())
                if not callback.on_step():
                    going = False
                    break
                if done.any() and self._episode_num % run.log_interval < int(done.sum()):
                    self._dump_online_logs(run.logs, trainer.prompt_range)
            callback.on_rollout_end()
            steps, run.round_steps, run.round_episodes = run.round_steps, 0, 0
            if not going or self.num_timesteps <= run.learning_starts:
                continue
            run.owed += run.utd_ratio * steps * rollout.env.num_envs
            n_updates, run.owed = int(run.owed), run.owed - int(run.owed)
            self._update_current_progress_remaining(self.num_timesteps, run.total_timesteps)
            for _ in range(n_updates):
                run.logs = trainer.update()
        callback.on_training_end()

    def _env_step(self, rollout: Rollout, action_noise: ActionNoise | None, prompt_range: PromptRange) -> np.ndarray:
        """One step of every env; completed episodes go into the buffer. Returns the envs whose episode ended."""
        env, n = rollout.env, rollout.env.num_envs
        # The policy's predict is the model's (DT's adds only a warning when no rewards are given).
        # A stochastic low level (Online DT's) explores by sampling itself, as Online DT does.
        deterministic = not getattr(self.policy.transformer, "stochastic", False)
        actions, context = self.policy.predict(
            rollout.observations, state=rollout.context, episode_start=rollout.episode_starts,
            deterministic=deterministic, rewards=rollout.rewards,
        )  # fmt: skip
        actions = np.asarray(actions).reshape(n, -1)
        if isinstance(context, TransformerContext):
            acting = context.window[np.arange(n), context.lengths - 1, : self.policy.high_level.prompt_dim]
            prompt_range.check(acting.float().cpu().numpy())
        if action_noise is not None:
            scaled = np.clip(self.policy.scale_action(actions) + action_noise(), -1.0, 1.0)
            actions = self.policy.unscale_action(scaled)
            context = with_taken_actions(context, scaled)
        states = observation_to_state(rollout.observations, 1, self.policy.state_keys)
        env_actions = actions.reshape((n, *(self.action_space.shape or ())))
        new_observations, rewards, dones, infos = env.step(env_actions)
        assert not isinstance(new_observations, tuple), "check_spaces refuses tuple observation spaces"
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
        next_states = observation_to_state(new_observations, 1, self.policy.state_keys).copy()
        for done in np.flatnonzero(dones):
            terminal = infos[done].get("terminal_observation")
            if terminal is not None:
                next_states[done] = observation_to_state(terminal, 0, self.policy.state_keys).reshape(-1)
        self._update_info_buffer(infos, dones)
        rollout.observations, rollout.context = new_observations, context
        for i in range(n):
            step = (states[i], next_states[i], actions[i].astype(np.float32), float(rewards[i]))
            rollout.record(i, step, env_actions[i])
            if dones[i]:
                self._store_episode(rollout.partial[i], truncated=bool(infos[i].get("TimeLimit.truncated", False)))
                rollout.end_episode(i)  # the next episode from its seeded reset
                self._episode_num += 1
                if isinstance(action_noise, VectorizedActionNoise):
                    action_noise.reset([i])
                elif action_noise is not None:
                    action_noise.reset()
        rollout.episode_steps = np.where(dones, 0, rollout.episode_steps + 1)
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

    def _dump_online_logs(self, logs: dict[str, Any], prompt_range: PromptRange) -> None:
        assert self.replay_buffer is not None
        self.logger.record("time/episodes", self._episode_num, exclude="tensorboard")
        if self.ep_info_buffer:
            self.logger.record("rollout/ep_rew_mean", float(np.mean([e["r"] for e in self.ep_info_buffer])))
            self.logger.record("rollout/ep_len_mean", float(np.mean([e["l"] for e in self.ep_info_buffer])))
        if self.ep_success_buffer:
            self.logger.record("rollout/success_rate", float(np.mean(self.ep_success_buffer)))
        self.logger.record("online/buffer_steps", self.replay_buffer.size)
        self.logger.record("online/critic_updates", self._online_critic_updates)
        segments = self._online_trainer.segments if self._online_trainer is not None else None
        if segments is not None:
            n_online = online_count(self.batch_size, segments.online_fraction, segments.online_rows, segments.ramp)
            self.logger.record("online/online_share", n_online / self.batch_size)
        if prompt_range.checked:
            # The share of acting prompts outside the range the actor was trained on, and how far the farthest is.
            self.logger.record("online/prompt_outside_share", prompt_range.outside / prompt_range.checked)
            self.logger.record("online/prompt_largest_excess", prompt_range.largest_excess)
            if prompt_range.outside and self.verbose >= 1:
                print(
                    f"{prompt_range.outside} of the last {prompt_range.checked} acting prompts left the range the "
                    f"actor was trained on ({prompt_range.low.round(3).tolist()} to "
                    f"{prompt_range.high.round(3).tolist()}), by up to {prompt_range.largest_excess:.3g}"
                )
            prompt_range.reset_counts()
        callbacks.dump_logs(self, logs)
