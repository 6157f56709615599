"""
The training half of :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm`: the critic pretraining, the
transformer's gradient step with its warm-up, and SB3's ``learn`` loop with its logging.

It is a base class of its own so that the loop reads in one place, apart from the model's set-up from a dataset
and its saving; what it needs of the model is declared below and set by ``OfflineAlgorithm``.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from typing import Any, Literal, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.utils import configure_logger

from sb3_adt.common import callbacks, save_util
from sb3_adt.common.losses import weighted_regression
from sb3_adt.common.policies import HierarchicalTransformerPolicy
from sb3_adt.common.precision import bf16_choice, bf16_is_fast, compile_enabled, compiled
from sb3_adt.common.samplers import SegmentSampler, SegmentSource, TransitionSampler, TransitionSource

#: The longest warm-up, as a share of the steps that a ``learn`` call ends at.
WARMUP_FRACTION = 0.1
#: ``learn`` warns when the critic pretraining still to run is more than this many times its transformer steps.
CRITIC_BUDGET_RATIO = 10
#: The critic steps timed (after a first one, which allocates) for the warning's estimate.
CRITIC_TIMED_STEPS = 5
#: ... and only when that estimate is at least this long (a critic of seconds before a short run is no surprise).
CRITIC_NOTICE_SECONDS = 30.0


def _duration(seconds: float) -> str:
    if seconds >= 3600:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 60:.0f} min" if seconds >= 60 else f"{seconds:.0f} s"


SelfOfflineTrainingLoop = TypeVar("SelfOfflineTrainingLoop", bound="OfflineTrainingLoop")


def actor_loss(
    actor: th.nn.Module,
    batch: Any,
    device_type: str,
    bf16: bool,
    self_normalize: bool,
) -> th.Tensor:
    """The transformer's (or MLP actor's) forward pass under autocast and its fp32 weighted regression loss."""
    with th.autocast(device_type=device_type, dtype=th.bfloat16, enabled=bf16):
        pred = actor(batch.prompts, batch.states, batch.actions, batch.timesteps)
    return weighted_regression(pred.float(), batch.actions, batch.weights, batch.masks, self_normalize=self_normalize)


class OfflineTrainingLoop(BaseAlgorithm):
    """
    Critic pretraining, the transformer's step and ``learn`` of
    :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm` (the class to subclass).
    """

    policy: HierarchicalTransformerPolicy
    critic_steps: int
    critic_pretrained: bool
    _critic_num_timesteps: int
    batch_size: int
    warmup_steps: int
    max_grad_norm: float
    bf16: bool | Literal["auto"]
    # Set by the constructor; the class default is for zips saved before the option.
    compile: bool | Literal["auto"] = False
    # ``actor_loss`` compiled, while a ``learn`` runs compiled (see ``compile``).
    _compiled_actor_loss: Callable[..., th.Tensor] | None = None
    _segment_sampler: SegmentSampler | None
    # The random state read by ``load``, applied by the next ``learn`` (see _get_rng_state).
    _pending_rng_state: dict | None = None
    # The critic's sampler while ``pretrain_critic`` runs (its state is saved by a checkpoint taken then).
    _critic_sampler: Any = None
    # The transformer steps of the ``learn`` that runs the pretraining, set when the critic dwarfs them (a warning
    # then says how long the critic takes, timed on its first steps).
    _critic_announce: int | None = None
    # The AWR algorithms take it as an argument (see weighted_regression); DT's weights are all one.
    self_normalize_weights: bool = False

    # ---- hooks of the concrete algorithms ------------------------------------------------------------------

    def _critic_update(self, sampler: TransitionSource) -> dict[str, th.Tensor]:
        """One gradient step of the embedded critic."""
        return {}

    def _relabel(self, rows: np.ndarray, states: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """
        Training prompts (n, prompt_dim) and loss weights (n,) of the dataset rows ``rows``, from the trained
        critic and high-level policy; ``states`` and ``actions`` are those rows, normalized and scaled.
        """
        raise NotImplementedError

    def _make_transition_sampler(self) -> TransitionSampler:
        """The critic's sampler of dataset transitions."""
        raise NotImplementedError

    def _make_segment_sampler(self) -> SegmentSampler:
        """The transformer's sampler of relabeled dataset segments."""
        raise NotImplementedError

    def _require_data(self) -> Any:
        """The dataset, or an error that says how to attach one."""
        raise NotImplementedError

    # ---- training -------------------------------------------------------------------------------------------

    def pretrain_critic(
        self,
        progress_bar: bool = False,
        checkpoint: Callable[[Any], None] | None = None,
        checkpoint_every: int = 0,
        stop: Callable[[], bool] | None = None,
    ) -> None:
        """
        Pretrain the embedded critic for ``critic_steps`` gradient steps (done once, by the first ``learn``).

        A critic stopped part-way goes on where it stopped: a model whose ``pretrain_critic`` was interrupted
        after its ``checkpoint`` saved it continues from that step, with the critic sampler's and torch's random
        states of then, and ends with the critic an uninterrupted pretraining gives, bit for bit on CPU.

        :param progress_bar: display a progress bar using tqdm and rich
        :param checkpoint: called with the model every ``checkpoint_every`` steps (not after the last one), to
            save it (``model.save``; the benchmark keeps only the critic's part)
        :param checkpoint_every: steps between two calls of ``checkpoint`` (0: never)
        :param stop: asked after every step; ``True`` ends the pretraining there, and ``critic_steps`` becomes the
            steps taken (a compute budget rather than a step count, as the benchmark's ``cpu-time`` suite gives)
        """
        if getattr(self, "_logger", None) is None:
            self._logger = configure_logger(self.verbose, self.tensorboard_log, "critic")
        sampler = self._make_transition_sampler()
        # A loaded model that stopped part-way (or was saved before pretraining) continues its random streams; a
        # pretrained one keeps its saved state for the next learn.
        resumed = None
        if not self.critic_pretrained:
            resumed, self._pending_rng_state = self._pending_rng_state, None
        if resumed is not None:
            save_util.restore_torch_rng_state(resumed, self.device)
            if resumed.get("critic_sampler") is not None:
                sampler.set_rng_state(resumed["critic_sampler"])
        first = 0 if self.critic_pretrained else self._critic_num_timesteps
        steps = range(first, self.critic_steps)
        if progress_bar and self.critic_steps > first:
            from tqdm.rich import tqdm

            steps = tqdm(steps, desc="critic", total=self.critic_steps, initial=first)
        start = time.time()
        log_every = max(1, self.critic_steps // 20)
        self._critic_sampler = sampler
        critic = getattr(self.policy, "critic", None)
        compile_critic = hasattr(critic, "set_compiled") and compile_enabled(self.compile, self.critic_steps - first)
        if compile_critic:
            critic.set_compiled(True)  # type: ignore[union-attr]
        announce, self._critic_announce, timed_from = self._critic_announce, None, 0.0
        try:
            for step in steps:
                logs = self._critic_update(sampler)
                self._critic_num_timesteps += 1
                if announce is not None and step == first:
                    timed_from = self._synchronized_time()
                elif announce is not None and step == first + CRITIC_TIMED_STEPS:
                    rate = CRITIC_TIMED_STEPS / max(self._synchronized_time() - timed_from, 1e-9)
                    self._warn_critic_budget(self.critic_steps - first, announce, rate)
                if (step + 1) % log_every == 0 or step + 1 == self.critic_steps:
                    # The critics return tensors: only logged steps wait for the device.
                    for key, value in logs.items():
                        self.logger.record(f"critic/{key}", float(value))
                    self.logger.record("critic/steps", self._critic_num_timesteps)
                    rate = (step + 1 - first) / max(time.time() - start, 1e-9)
                    self.logger.record("critic/steps_per_second", rate)
                    self.logger.dump(step=self._critic_num_timesteps)
                due = checkpoint_every > 0 and (step + 1) % checkpoint_every == 0 and step + 1 < self.critic_steps
                if checkpoint is not None and due:
                    checkpoint(self)
                if stop is not None and stop():
                    self.critic_steps = self._critic_num_timesteps
                    break
        finally:
            self._critic_sampler = None
            if compile_critic:
                critic.set_compiled(False)  # type: ignore[union-attr]
        self.critic_pretrained = True
        self._segment_sampler = None

    def _synchronized_time(self) -> float:
        if self.device.type == "cuda":
            th.cuda.synchronize(self.device)  # the critic's steps are queued, not done, when they return
        return time.perf_counter()

    def _warn_critic_budget(self, critic_steps: int, transformer_steps: int, rate: float) -> None:
        """Say, at every verbosity, that a pretraining of ``critic_steps`` at ``rate`` steps/s comes first."""
        if critic_steps / rate < CRITIC_NOTICE_SECONDS:
            return
        warnings.warn(
            f"{type(self).__name__}.learn({transformer_steps}) first pretrains the critic for {critic_steps:,} "
            f"gradient steps (critic_steps={self.critic_steps:,}), about {_duration(critic_steps / rate)} at the "
            f"{rate:,.0f} steps/s of its first steps, before the {transformer_steps:,} transformer steps asked for. "
            f"The pretraining runs once, in the first learn; for a shorter one pass critic_steps=... to "
            f"{type(self).__name__}(...).",
            stacklevel=4,
        )

    @property
    def warmup_length(self) -> int:
        """
        The warm-up of the current ``learn``: ``warmup_steps``, but never more than a tenth of the run's steps
        (``WARMUP_FRACTION`` of the ``num_timesteps`` that ``learn`` ends at), so that a short run trains at its
        learning rate for most of its steps.
        """
        end = getattr(self, "_total_timesteps", 0) or self.warmup_steps
        return max(1, min(self.warmup_steps, int(WARMUP_FRACTION * end)))

    def _update_learning_rate_warmup(self) -> float:
        base = self.lr_schedule(self._current_progress_remaining)
        lr = base * min(1.0, (self._n_updates + 1) / self.warmup_length)
        for group in self.policy.optimizer.param_groups:
            group["lr"] = lr
        return lr

    @property
    def bf16_enabled(self) -> bool:
        """Whether the critic and the transformer train under bf16 autocast on this device (``bf16`` resolved)."""
        return bf16_is_fast(self.device) if self.bf16 == "auto" else bool(self.bf16)

    def train_step(self, sampler: SegmentSource | None = None) -> dict[str, th.Tensor | float]:
        """
        One gradient step of the low-level transformer on a batch of relabeled segments.

        Only the forward pass runs under autocast; the loss is computed in fp32 and the fp32 master weights are
        updated. The loss is returned as a tensor, so that nothing waits for the device until it is logged.

        :param sampler: where the batch is drawn from (default: the dataset's segments, ``_segment_sampler``;
            ``learn_online`` passes its mix of offline and online segments)
        """
        sampler = self._segment_sampler if sampler is None else sampler
        assert sampler is not None
        self.policy.set_training_mode(True)
        batch = sampler.sample(self.batch_size)
        loss, logs = self._actor_objective(batch)
        lr = self._update_learning_rate_warmup()
        self.policy.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if math.isfinite(self.max_grad_norm):
            th.nn.utils.clip_grad_norm_(self.policy.transformer.parameters(), self.max_grad_norm, foreach=True)
        self.policy.optimizer.step()
        self._n_updates += 1
        return {"actor_loss": loss.detach(), "learning_rate": lr, **logs}

    def _actor_objective(self, batch: Any) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """The low-level loss of a batch (the weighted regression, compiled while a compiled run lasts) and logs."""
        loss_fn = self._compiled_actor_loss or actor_loss
        transformer = self.policy.transformer
        return loss_fn(transformer, batch, self.device.type, self.bf16_enabled, self.self_normalize_weights), {}

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        return callbacks.setup_learn(self, total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        return callbacks.init_callback(self, callback, progress_bar)

    def learn(
        self: SelfOfflineTrainingLoop,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfOfflineTrainingLoop:
        """
        Train the low-level transformer for ``total_timesteps`` gradient steps (after the critic pretraining,
        the first time only).

        A learning-rate schedule is called with SB3's progress ``1 - num_timesteps / total``, where ``total`` is
        the end of this call (``num_timesteps + total_timesteps`` with ``reset_num_timesteps=False``); the linear
        warm-up counts ``_n_updates``.

        Exact resume: a model saved after N steps (by ``save`` or a ``CheckpointCallback``), loaded with
        ``load(path, dataset=...)`` and trained on with ``learn(M, reset_num_timesteps=False)`` ends with the
        weights of one ``learn(N + M)``, bit for bit on CPU; :mod:`sb3_adt.common.save_util` says what that needs.

        :param total_timesteps: gradient steps of the transformer
        :param callback: callback(s) called after every gradient step
        :param log_interval: gradient steps between two logger dumps
        :param tb_log_name: the name of the run for TensorBoard logging (default: the algorithm's, ``"VADT"``)
        :param reset_num_timesteps: whether or not to reset the current timestep number (used in logging)
        :param progress_bar: display a progress bar using tqdm and rich
        """
        self._require_data()
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name or type(self).__name__, progress_bar
        )
        if self.bf16 == "auto":
            self.logger.log(bf16_choice(self.device)[1])
        # A loaded model continues from its saved random state, whatever ran since load (a model saved before or
        # during its critic pretraining: from there, by pretrain_critic).
        if not self.critic_pretrained:
            # SB3's learn(n) bounds the run by n: a critic that dwarfs n is announced, with its time, at once.
            critic_left, steps = self.critic_steps - self._critic_num_timesteps, total_timesteps - self.num_timesteps
            if critic_left > max(CRITIC_BUDGET_RATIO * steps, CRITIC_TIMED_STEPS):
                self._critic_announce = steps
            self.pretrain_critic(progress_bar)
        resumed, self._pending_rng_state = self._pending_rng_state, None
        if resumed is not None:
            save_util.restore_torch_rng_state(resumed, self.device)
        if self._segment_sampler is None:
            self._segment_sampler = self._make_segment_sampler()
            if resumed is not None and resumed.get("segment_sampler") is not None:
                self._segment_sampler.set_rng_state(resumed["segment_sampler"])
        run_compiled = compile_enabled(self.compile, total_timesteps - self.num_timesteps)
        self._compiled_actor_loss = compiled(actor_loss) if run_compiled else None
        if self.compile == "auto":
            self.logger.log(
                f"compile='auto': the {total_timesteps - self.num_timesteps:,}-step run "
                f"{'runs compiled' if run_compiled else 'runs eagerly (too short for the compile to pay)'}"
            )
        # Callbacks and time/fps start after the critic, so that they measure the transformer alone.
        self.start_time = time.time_ns()
        callback.on_training_start(locals(), globals())
        while self.num_timesteps < total_timesteps:
            self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
            logs = self.train_step()
            self.num_timesteps += 1
            callback.update_locals(locals())
            if not callback.on_step():
                break
            if log_interval is not None and log_interval > 0 and self.num_timesteps % log_interval == 0:
                callbacks.dump_logs(self, logs)
        callback.on_training_end()
        self._compiled_actor_loss = None
        return self
