"""
Exact resume of an online run after a crash or a kill. :class:`OnlineCheckpointCallback` writes, every
``save_freq`` env steps of :meth:`~sb3_adt.common.online.OnlineFineTuning.learn_online`, a folder with the model's
zip (weights, optimizers, counters, torch's and numpy's random state), the replay buffer, and ``run.pkl``: the
loop's own state (its arguments, the round's counters and the fraction of an update owed, the online samplers'
generators, the action noise), and the rollout (the episodes in progress with the actions the envs received, the
transformer's context, the episodes' reset seeds). A folder is written under a temporary name and renamed once
complete, so a kill while writing leaves the previous checkpoints as they were.

:meth:`~sb3_adt.common.online.OnlineFineTuning.resume_online` loads the latest folder and goes on to the run's end:
an env's state cannot be saved, so each episode in progress is replayed from its seeded reset with its actions
(:mod:`sb3_adt.common.online_rollout`). Where the replay gives the saved observations, the resumed run is the
uninterrupted one, to the last bit of the weights, the optimizers and the buffer.
"""

from __future__ import annotations

import os
import pathlib
import re
import shutil
import uuid
import warnings
from dataclasses import dataclass, field
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback, ProgressBarCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_adt.common import callbacks, save_util
from sb3_adt.common.context import TransformerContext
from sb3_adt.common.online_rollout import Rollout, seedable
from sb3_adt.common.online_trainer import OnlineTrainer
from sb3_adt.common.precision import compiled
from sb3_adt.common.training_loop import actor_loss
from sb3_adt.common.validation import check_int

#: The files of a checkpoint folder.
MODEL_FILE, BUFFER_FILE, RUN_FILE = "model.zip", "replay_buffer.pkl", "run.pkl"


@dataclass
class OnlineRun:
    """The state of one ``learn_online`` loop between env steps, beside the model's and its buffer's."""

    total_timesteps: int
    log_interval: int
    utd_ratio: float
    learning_starts: int
    frequency: int
    unit: str
    online_fraction: float
    ramp: int
    action_noise: ActionNoise | None
    run_compiled: bool
    #: The fraction of a gradient step carried to the next round (``utd_ratio`` times the steps need not be whole).
    owed: float = 0.0
    #: The env steps and the episodes of the round of ``train_freq`` in progress.
    round_steps: int = 0
    round_episodes: int = 0
    #: The last update's logs (dumped at the next episode).
    logs: dict[str, Any] = field(default_factory=dict)

    def round_done(self) -> bool:
        """Whether the round of collection has reached ``train_freq``."""
        return (self.round_steps if self.unit == "step" else self.round_episodes) >= self.frequency


def _rollout_state(rollout: Any) -> dict[str, Any]:
    context = rollout.context
    return {
        "observations": rollout.observations,
        "seed_base": rollout.seed_base,
        "seeded": rollout.seeded,
        # The context's tensors, not the context: it carries its policy's identity, which a loaded policy replaces.
        "context": None
        if context is None
        else (
            context.window.cpu(),
            context.window_timesteps.cpu(),
            context.lengths.copy(),
            context.steps.copy(),
        ),  # fmt: skip
        "episode_starts": rollout.episode_starts,
        "rewards": rollout.rewards,
        "episode_steps": rollout.episode_steps,
        "episode_counts": rollout.episode_counts,
        "partial": rollout.partial,
        "env_actions": rollout.env_actions,
    }


def _sampler_states(trainer: Any) -> dict[str, Any]:
    def state(sampler: Any) -> Any:
        return None if sampler is None else sampler.get_rng_state()

    critic = trainer.critic_samples
    return {
        "critic_offline": None if critic is None else state(critic.offline),
        "critic_online": None if critic is None else state(critic.online),
        "segments_offline": state(trainer.segments.offline),
        "segments_online": state(trainer.segments.online),
    }


def restore_sampler_states(trainer: Any, states: dict[str, Any]) -> None:
    """Set the generators of ``trainer``'s samplers (the online ones built from the loaded buffer) to ``states``."""
    critic = trainer.critic_samples
    pairs = [(trainer.segments.offline, "segments_offline"), (trainer.segments.online, "segments_online")]
    if critic is not None:
        pairs += [(critic.offline, "critic_offline"), (critic.online, "critic_online")]
    for sampler, name in pairs:
        if sampler is not None and states[name] is not None:
            sampler.set_rng_state(states[name])


def write_checkpoint(model: Any, folder: str | os.PathLike) -> pathlib.Path:
    """
    Write the online run in progress of ``model`` to ``folder`` (replaced if it exists), under a temporary name
    renamed once the three files are complete.

    :param model: a model inside ``learn_online`` (called from a callback)
    :param folder: the checkpoint folder
    :return: the folder
    """
    if model._online_run is None:
        raise RuntimeError(
            "An online checkpoint is taken inside learn_online (OnlineCheckpointCallback); for learn(), use SB3's "
            "CheckpointCallback, which learn(..., reset_num_timesteps=False) resumes exactly."
        )
    folder = pathlib.Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    partial = folder.with_name(f".{folder.name}.partial-{uuid.uuid4().hex[:8]}")
    partial.mkdir()
    try:
        model.save(partial / MODEL_FILE)
        model.save_replay_buffer(partial / BUFFER_FILE)
        trainer = model._online_trainer
        state = {
            "run": model._online_run,
            "rollout": _rollout_state(model._online_rollout),
            "samplers": _sampler_states(trainer),
            "prompt_range": trainer.prompt_range,
            "ep_info_buffer": model.ep_info_buffer,
            "ep_success_buffer": model.ep_success_buffer,
        }
        save_to_pkl(partial / RUN_FILE, state)
        if folder.exists():
            shutil.rmtree(folder)
        os.rename(partial, folder)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return folder


def latest_checkpoint(path: str | os.PathLike) -> pathlib.Path:
    """
    The checkpoint folder ``path``, or the complete one of the most env steps inside ``path`` (the folders that
    :class:`OnlineCheckpointCallback` writes, ``<prefix>_<steps>_steps``).
    """
    path = pathlib.Path(path)
    if (path / RUN_FILE).is_file():
        return path
    found = []
    if path.is_dir():
        for child in path.iterdir():
            match = re.fullmatch(r".*_(\d+)_steps", child.name)
            if match and all((child / name).is_file() for name in (MODEL_FILE, BUFFER_FILE, RUN_FILE)):
                found.append((int(match.group(1)), child))
    if not found:
        raise FileNotFoundError(
            f"No online checkpoint at {str(path)!r}: give a folder written by OnlineCheckpointCallback "
            f"(holding {MODEL_FILE}, {BUFFER_FILE} and {RUN_FILE}) or the save_path that holds such folders."
        )
    return max(found, key=lambda item: item[0])[1]


def read_run_state(folder: pathlib.Path) -> dict[str, Any]:
    """The ``run.pkl`` of a checkpoint folder: a pickle, as the replay buffer's (load only checkpoints you trust)."""
    return load_from_pkl(folder / RUN_FILE)


class OnlineCheckpointCallback(BaseCallback):
    """
    Checkpoints of ``learn_online`` that :meth:`~sb3_adt.common.online.OnlineFineTuning.resume_online` continues
    exactly (SB3's ``CheckpointCallback`` saves the model only; an online run also needs its buffer, its
    episodes in progress and its loop). Every ``save_freq`` env steps (summed over the envs) it writes
    ``<save_path>/<name_prefix>_<num_timesteps>_steps/``.

    :param save_freq: env steps between two checkpoints
    :param save_path: the folder of the checkpoints
    :param name_prefix: the start of the checkpoints' names
    :param keep_last: keep only this many of the latest checkpoints of this callback (None: all)
    :param verbose: 1: print each checkpoint's path
    """

    def __init__(
        self,
        save_freq: int,
        save_path: str | os.PathLike,
        name_prefix: str = "online",
        keep_last: int | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        check_int("save_freq", save_freq, 1)
        if keep_last is not None:
            check_int("keep_last", keep_last, 1)
        self.save_freq, self.save_path, self.name_prefix = save_freq, pathlib.Path(save_path), name_prefix
        self.keep_last = keep_last
        self._written: list[pathlib.Path] = []
        self._last_saved = 0

    def _on_training_start(self) -> None:
        self._last_saved = self.model.num_timesteps

    def _on_step(self) -> bool:
        if self.model.num_timesteps - self._last_saved >= self.save_freq:
            self._last_saved = self.model.num_timesteps
            folder = self.save_path / f"{self.name_prefix}_{self.model.num_timesteps}_steps"
            self._written.append(write_checkpoint(self.model, folder))
            if self.verbose >= 1:
                print(f"Online checkpoint at {folder}")
            if self.keep_last is not None:
                while len(self._written) > self.keep_last:
                    shutil.rmtree(self._written.pop(0), ignore_errors=True)
        return True


def prepare_resume(
    model: Any, state: dict[str, Any], callback: MaybeCallback, progress_bar: bool, tb_log_name: str
) -> tuple[BaseCallback, Rollout, OnlineTrainer, OnlineRun]:
    """
    What ``resume_online`` goes on with: ``model`` (loaded from the checkpoint's zip, with its buffer) set up as
    the interrupted run was at the checkpoint, its envs replayed (:meth:`Rollout.replay`), and the callback, the
    rollout, the trainer and the loop's state for ``_run_online``.
    """
    run: OnlineRun = state["run"]
    saved = state["rollout"]
    model._require_data()
    n_envs = len(saved["episode_starts"])
    if model.env.num_envs != n_envs:
        raise ValueError(
            f"The checkpoint's run stepped {n_envs} envs; resume it with a VecEnv of {n_envs} envs, not "
            f"{model.env.num_envs} (the episodes in progress are replayed env by env)."
        )
    parts: list[Any] = [c for c in (callback if isinstance(callback, list) else [callback]) if c is not None]
    if progress_bar:
        parts.append(ProgressBarCallback())
    _, cb = callbacks.setup_learn(model, run.total_timesteps - model.num_timesteps, parts, False, tb_log_name, False)
    model.ep_info_buffer, model.ep_success_buffer = state["ep_info_buffer"], state["ep_success_buffer"]
    resumed, model._pending_rng_state = model._pending_rng_state, None
    context = None
    if saved["context"] is not None:
        window, timesteps, lengths, steps = saved["context"]
        owner = model.policy.context_owner
        context = TransformerContext(owner, window.to(model.device), timesteps.to(model.device), lengths, steps)
    names = ("episode_starts", "rewards", "episode_steps", "episode_counts", "partial", "env_actions")
    rollout = model._online_rollout = Rollout(
        env=model.env, observations=saved["observations"], seed_base=saved["seed_base"],
        seeded=saved["seeded"] and seedable(model.env), context=context, **{name: saved[name] for name in names},
    )  # fmt: skip
    dropped = rollout.replay()
    if dropped:
        warnings.warn(
            f"The episodes in progress of envs {dropped} could not be rebuilt by replaying their actions from their "
            "seeded resets (their dynamics depend on more than those, or the env is not a DummyVecEnv or "
            "SubprocVecEnv under VecMonitor at most): they start new episodes, and the resumed run goes on from "
            "there, no longer the uninterrupted one.",
            stacklevel=3,
        )
    model._segment_sampler = model._make_segment_sampler()
    trainer = OnlineTrainer(model, run.online_fraction, run.ramp)
    trainer.take_new_episodes()
    restore_sampler_states(trainer, state["samplers"])
    trainer.prompt_range = trainer.actor_samples.prompt_range = state["prompt_range"]
    model._compiled_actor_loss = compiled(actor_loss) if run.run_compiled else None
    if run.run_compiled:
        model._compile_critic(True)
    if resumed is not None:  # last: nothing above may draw from the generators the run goes on with
        save_util.restore_torch_rng_state(resumed, model.device)
        save_util.restore_numpy_rng_state(resumed["numpy"])
    return cb, rollout, trainer, run
