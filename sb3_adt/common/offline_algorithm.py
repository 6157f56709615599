"""``OfflineAlgorithm``: SB3's ``BaseAlgorithm`` contract for learning from a fixed Minari dataset."""

from __future__ import annotations

import io
import os
import pathlib
from collections.abc import Iterable
from typing import Any, ClassVar, Literal, TypeVar, cast

import minari
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.vec_env import VecEnv, unwrap_vec_normalize

from sb3_adt.common import export, save_util
from sb3_adt.common.datasets import LEGACY_STATE_KEYS, OfflineData
from sb3_adt.common.online import OnlineFineTuning
from sb3_adt.common.policies import HierarchicalTransformerPolicy
from sb3_adt.common.relabel import dataset_tensors, log_loss_weights, relabel_rows
from sb3_adt.common.samplers import SEGMENT_ANCHORS, SEGMENT_DRAWS, SegmentSampler, TransitionSampler
from sb3_adt.common.training_loop import WARMUP_FRACTION, OfflineTrainingLoop
from sb3_adt.common.validation import (
    check_choice,
    check_constructor_keywords,
    check_dataset_spaces,
    check_env_spaces,
    check_keywords,
    check_not_vec_normalize,
    check_spaces,
    check_training_arguments,
    load_checked_data,
)
from sb3_adt.common.wrappers import flatten_nested_goals

__all__ = ["WARMUP_FRACTION", "OfflineAlgorithm"]

SelfOfflineAlgorithm = TypeVar("SelfOfflineAlgorithm", bound="OfflineAlgorithm")


class OfflineAlgorithm(OnlineFineTuning, OfflineTrainingLoop):
    """
    Base of the offline algorithms: a dataset in, ``learn()`` over gradient steps of the low-level transformer.

    At the start of the first ``learn`` the embedded critic is pretrained once for ``critic_steps`` (logged under
    ``critic/``), then the dataset is relabeled with the high-level policy's prompts and the loss weights; a
    saved model never pretrains again. ``num_timesteps`` counts transformer gradient steps, so SB3's callbacks
    (``EvalCallback``, ``CheckpointCallback``), logger and progress bar work unchanged. The env, when given,
    is only used for evaluation and to check spaces.

    :param policy: the policy model (an alias from ``policy_aliases`` or a class)
    :param dataset: a Minari dataset id, a ``MinariDataset`` or an :class:`OfflineData`; None only when loading
    :param env: optional environment for evaluation; its spaces must match the dataset's
    :param learning_rate: transformer learning rate (AdamW)
    :param batch_size: transformer minibatch size (segments)
    :param context_len: K, timesteps per segment
    :param warmup_steps: linear learning-rate warm-up of the transformer, capped at a tenth of each ``learn``'s
        run (:attr:`warmup_length`)
    :param max_grad_norm: gradient clipping of the transformer
    :param bf16: run the forward passes of every training step under bfloat16 autocast, those of the critic
        pretraining (``_critic_update``) and of the transformer (or MLP actor): ``True``, ``False``, or ``"auto"``
        (on where :func:`~sb3_adt.common.precision.bf16_is_fast`); what stays fp32 and what it gains are in
        :mod:`sb3_adt.common.precision`
    :param compile: run the forward pass and loss of every training step (the transformer's and the critic
        pretraining's) as graphs compiled by ``torch.compile`` (inductor): ``True``, ``False``, or ``"auto"``
        (compiled only for a run, a critic pretraining or a ``learn``, of at least
        :data:`~sb3_adt.common.precision.COMPILE_AUTO_MIN_STEPS` steps, where the compile pays). The losses are the
        eager ones within float rounding and exact resume holds; the compile takes tens of seconds per graph on a
        CPU, and the gain is measured in BENCHMARKS.md
    :param critic_steps: gradient steps of the critic pretraining
    :param critic_batch_size: critic minibatch size (transitions)
    :param reward_scale: critic rewards are ``reward * reward_scale + reward_shift``
    :param reward_shift: see ``reward_scale`` (e.g. -1 for AntMaze)
    :param segment_anchor: ``"start"`` (the original DT's sampling) or ``"end"``: whether the step drawn uniformly
        from the dataset starts or ends a training segment. Drawn starts train an episode's first ``K - 1`` steps
        least, drawn ends its last ones; ``"mixed"``: each segment one or the other at even odds (see
        :class:`~sb3_adt.common.samplers.SegmentSampler`)
    :param segment_sampling: ``"uniform"`` (every step alike, the paper's) or ``"weighted"``: each training segment
        drawn in proportion to the sum of its loss weights, the weights divided by it so that the expected loss is
        the same (:meth:`~sb3_adt.common.samplers.SegmentSampler.segment_masses`); a batch then carries the weight
        mass evenly instead of in a few segments
    :param download: download a dataset id that is not present locally
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments for the policy on creation
    :param verbose: 0 no output, 1 info, 2 debug
    :param seed: seed for the pseudo random generators
    :param device: device (cpu, cuda, ...)
    :param _init_setup_model: whether or not to build the network at the creation of the instance
    """

    policy: HierarchicalTransformerPolicy
    policy_class: type[HierarchicalTransformerPolicy]
    # Policy arguments that rebuild the layout of a zip saved by an older sb3_adt (set by ``load``, saved again).
    _legacy_policy_kwargs: dict[str, Any] = {}
    #: The arguments of a related algorithm that this one refuses, with the reason (IQL takes no ``context_len``).
    _refused_arguments: ClassVar[dict[str, str]] = {}
    # Zips saved before the option drew their segments uniformly.
    segment_sampling: str = "uniform"

    def __new__(cls: type[SelfOfflineAlgorithm], *args: Any, **kwargs: Any) -> SelfOfflineAlgorithm:
        # Python's error for a misspelled keyword names only "__init__()" and no valid name; this one names the
        # algorithm and the closest argument, before anything is built.
        check_constructor_keywords(cls, kwargs, cls._refused_arguments)
        return super().__new__(cls)

    def __init__(
        self,
        policy: str | type[HierarchicalTransformerPolicy],
        dataset: str | minari.MinariDataset | OfflineData | None = None,
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 1e-4,
        batch_size: int = 256,
        context_len: int = 20,
        warmup_steps: int = 10_000,
        max_grad_norm: float = 0.25,
        bf16: bool | Literal["auto"] = False,
        compile: bool | Literal["auto"] = False,
        critic_steps: int = 1_000_000,
        critic_batch_size: int = 256,
        reward_scale: float = 1.0,
        reward_shift: float = 0.0,
        segment_anchor: Literal["start", "end", "mixed"] = "start",
        segment_sampling: Literal["uniform", "weighted"] = "uniform",
        download: bool = False,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        # Arguments first, so that a typo fails before a large dataset is read.
        check_training_arguments(
            bf16=bf16, compile=compile, learning_rate=learning_rate, batch_size=batch_size, context_len=context_len,
            warmup_steps=warmup_steps, max_grad_norm=max_grad_norm, critic_steps=critic_steps,
            critic_batch_size=critic_batch_size, reward_scale=reward_scale, reward_shift=reward_shift,
        )  # fmt: skip
        policy_class = self._get_policy_from_name(policy) if isinstance(policy, str) else policy
        check_choice("segment_anchor", segment_anchor, SEGMENT_ANCHORS)
        check_choice("segment_sampling", segment_sampling, SEGMENT_DRAWS)
        check_keywords("policy_kwargs", policy_kwargs or {}, policy_class)
        data = load_checked_data(dataset, download, context_len)
        super().__init__(
            # The class, not its name: every alias of an algorithm here (IQL's "MlpPolicy" and "MultiInputPolicy")
            # is one class that takes Box and goal dict observations, so SB3's check that refuses "MlpPolicy" on a
            # dict observation space would refuse a working model.
            policy=policy_class,
            env=env,
            learning_rate=learning_rate,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            seed=seed,
        )
        self.data = data
        self.batch_size = batch_size
        self.context_len = context_len
        self.segment_anchor = segment_anchor
        self.segment_sampling = segment_sampling
        self.warmup_steps = warmup_steps
        self.max_grad_norm = max_grad_norm
        self.bf16 = bf16
        self.compile = compile
        self.critic_steps = critic_steps
        self.critic_batch_size = critic_batch_size
        self.reward_scale = reward_scale
        self.reward_shift = reward_shift
        self.critic_pretrained = False
        self._critic_num_timesteps = 0
        self._segment_sampler: SegmentSampler | None = None
        if self.env is not None:
            # The env's own spaces first: "images are not supported" says more than "spaces do not match".
            check_spaces(self.env.observation_space, self.env.action_space, "The env")
        if data is not None:
            self.dataset_id = data.dataset_id
            # One row per timestep the data holds (0 .. longest episode - 1): a step past the data is clamped onto
            # the last of them, a row that trains, rather than onto an extra row that no segment reaches.
            self.max_timestep = int(data.episode_lengths.max())
            if self.env is not None:
                check_env_spaces(self.env, data.observation_space, data.action_space)
            self.observation_space, self.action_space = data.observation_space, data.action_space
        if _init_setup_model:
            self._setup_model()

    # ---- model ---------------------------------------------------------------------------------------------

    def _get_policy_from_name(self, policy_name: str) -> type[HierarchicalTransformerPolicy]:
        if policy_name not in self.policy_aliases:
            hint = " (an MLP actor on the same IQL critic is sb3_adt.IQL)" if policy_name == "MlpPolicy" else ""
            raise ValueError(
                f"{type(self).__name__} has no policy {policy_name!r}: use one of {sorted(self.policy_aliases)}{hint}."
            )
        return self.policy_aliases[policy_name]  # type: ignore[return-value]

    #: Whether the algorithm's loss trains a stochastic low level (``policy_kwargs=dict(stochastic=True)``).
    _trains_stochastic_policy: ClassVar[bool] = False

    def _policy_kwargs(self) -> dict[str, Any]:
        """Arguments the algorithm passes to its policy besides ``policy_kwargs``."""
        return dict(context_len=self.context_len, max_timestep=getattr(self, "max_timestep", 1000))

    def _setup_model(self) -> None:
        if getattr(self, "observation_space", None) is None:
            raise ValueError(
                f"{type(self).__name__} needs a dataset: pass dataset='<minari id>' or a minari.MinariDataset "
                f"(to use a trained model, {type(self).__name__}.load(path) needs none)."
            )
        if "stochastic" in self.policy_kwargs:
            # The low level's loss is the algorithm's: a Gaussian head that no loss trains would sample noise.
            where = "pass DT(stochastic=True)" if self._trains_stochastic_policy else "only DT trains one"
            raise ValueError(f"policy_kwargs=dict(stochastic=...) is not how a stochastic low level is set: {where}.")
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(
            self.observation_space,
            cast(spaces.Box, self.action_space),  # check_spaces refuses any other action space
            self.lr_schedule,
            **{**self._policy_kwargs(), **self._legacy_policy_kwargs, **self.policy_kwargs},
        ).to(self.device)
        if self.data is not None and not self.critic_pretrained:
            self._set_normalization(self.data)

    def _set_normalization(self, data: OfflineData) -> None:
        """Take the dataset's state statistics (a model whose critic is trained keeps its own)."""
        self.policy.set_state_normalization(*data.state_stats(self.policy.state_keys))

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "data",
            "_segment_sampler",
            "_critic_sampler",
            "_pending_rng_state",
            "_critic_announce",
            "_compiled_actor_loss",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer", *self._critic_optimizer_names()], []

    def _critic_optimizer_names(self) -> list[str]:
        return []

    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        # Every way in (the constructor's env=, set_env, load(env=)) comes here.
        check_not_vec_normalize(env)
        # SB3's vectorized envs refuse nested dicts: a single env with nested goals (Kitchen) gets the flattening
        # that its dataset got; a VecEnv must have been made with it.
        return BaseAlgorithm._wrap_env(flatten_nested_goals(env), verbose, monitor_wrapper)

    def set_dataset(self, dataset: str | minari.MinariDataset | OfflineData, download: bool = False) -> None:
        """
        Attach a dataset to train on; its spaces must match the model's.

        A model whose critic has not been pretrained yet (built with only an env) takes the dataset's
        normalization statistics, as one built with the dataset does. A trained or loaded model keeps its own:
        its critic and transformer were trained on them, and the new data is normalized the same way.

        :param dataset: a Minari dataset id, a ``MinariDataset`` or an ``OfflineData``
        :param download: download a dataset id that is not present locally
        """
        data = dataset if isinstance(dataset, OfflineData) else OfflineData.from_minari(dataset, download)
        check_dataset_spaces(data, self.observation_space, self.action_space)
        self.data, self._segment_sampler, self.dataset_id = data, None, data.dataset_id
        if not self.critic_pretrained:
            self._set_normalization(data)

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """
        Set the evaluation env (for SB3's callbacks, e.g. ``EvalCallback``); its spaces must match the model's.
        Offline training never steps it, so any number of envs is allowed, not only the number at training.

        :param env: the env (a VecEnv, or an env that is vectorized)
        :param force_reset: unused (kept for SB3's signature)
        """
        env = self._wrap_env(env, self.verbose)
        check_env_spaces(env, self.observation_space, self.action_space)
        self._vec_normalize_env = unwrap_vec_normalize(env)
        self.n_envs = env.num_envs
        self.env = env

    # ---- saving and loading ---------------------------------------------------------------------------------

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        Save the model to a zip file; an interrupted or failed save leaves a previous file at ``path`` whole.

        The zip is written to ``<path>.tmp-<random>`` in the same folder and renamed onto ``path`` once complete
        (a stream gets the bytes only once the zip is complete). What the zip holds is listed in
        :mod:`sb3_adt.common.save_util`: with it ``load`` then ``learn(..., reset_num_timesteps=False)`` resumes
        exactly (see :meth:`learn`).

        :param path: the file (``.zip`` is appended when it has no suffix, as in SB3), or a binary stream
        :param exclude: names of parameters to exclude in addition to the default ones
        :param include: names of parameters that might be excluded but should be included anyway
        """
        self._rng_state = self._get_rng_state()
        try:
            save_util.write_model_file(path, lambda file: self._write_zip(file, exclude, include))
        finally:
            del self._rng_state

    def _write_zip(self, file: io.BufferedIOBase, exclude: Iterable[str] | None, include: Iterable[str] | None) -> None:
        super().save(file, exclude=exclude, include=include)
        save_util.add_metadata(file, save_util.model_metadata(self))

    def _get_rng_state(self) -> dict[str, Any]:
        """
        The random state training continues from, JSON-serializable (it is saved in the zip's ``data``): torch's
        generator (dropout) and the segment sampler's, and the critic sampler's while ``pretrain_critic`` runs
        (a checkpoint taken by its ``checkpoint`` argument).
        """
        if self._pending_rng_state is not None:
            return self._pending_rng_state  # Loaded and not trained since.
        state = save_util.training_rng_state(self.device, self._segment_sampler)
        if self._critic_sampler is not None:
            state["critic_sampler"] = self._critic_sampler.get_rng_state()
        return state

    def export_onnx(self, path: str | os.PathLike) -> str:
        """
        Export the inference step (high-level prompt, window update, last token of the low level) as ONNX, for
        :class:`sb3_adt.onnx.OnnxPolicy` (onnxruntime) or any ONNX runtime; see :mod:`sb3_adt.common.export`.

        :param path: the ``.onnx`` file to write
        :return: the path written
        """
        return export.export_onnx(self.policy, path)

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfOfflineAlgorithm],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        dataset: str | minari.MinariDataset | OfflineData | None = None,
        **kwargs: Any,
    ) -> SelfOfflineAlgorithm:
        """
        Load a model from a zip file; no dataset is needed to predict, pass ``dataset`` to train further.

        The file is checked first and only read: a missing file, a file that is not a zip, a truncated or
        corrupted zip, a zip that is not an sb3_adt model or that holds another algorithm's model (a GADT zip
        given to ``VADT.load``) are errors that name the file and the problem. The random state saved with the
        model is restored by the next ``learn`` (whatever runs in between), so that training resumes exactly.

        A zip of sb3_adt 0.1.0 is rebuilt with its own layout, so that it acts exactly as it did: states of goal
        dicts ``[observation ; desired_goal]`` (without ``achieved_goal``) and no embedding LayerNorm. Saved
        again, it keeps that layout; train a new model to get the current one (on AntMaze the old state lacks the
        ant's position).

        :param path: path to the zip file (``.zip`` is tried when missing), or a binary stream
        :param env: optional evaluation env; its spaces must match the saved model's
        :param device: device to load the model on
        :param dataset: optional dataset to continue training on
        :param kwargs: see SB3's ``BaseAlgorithm.load`` (``custom_objects``, ``print_system_info``, ...)
        """
        path, found = save_util.prepare_model_load(path, cls)
        if save_util.saved_version(found.metadata) < (0, 2, 0):
            kwargs.update(cls._legacy_attributes())
        # A zip saved before an argument's default changed trains on (and acts) as it was trained: a zip written
        # before the argument existed was trained with its former default. Given to SB3's load, the former value is
        # in place before the policy is built, for the arguments that shape it.
        for name, former in cls._former_defaults.items():
            if name not in found.attributes and name not in kwargs:
                kwargs[name] = former
        try:
            model = super().load(path, env=env, device=device, **kwargs)
        except ValueError as error:
            explained = save_util.explain_load_error(error, path)
            if explained is None:
                raise
            raise explained from None
        model._pending_rng_state = model.__dict__.pop("_rng_state", None)
        if dataset is not None:
            model.set_dataset(dataset)
        return model

    #: Arguments whose default changed after zips were saved without them, and the value those zips were trained
    #: with (see ``load``).
    _former_defaults: ClassVar[dict[str, Any]] = {}

    @classmethod
    def _legacy_attributes(cls) -> dict[str, Any]:
        """The attributes that rebuild a model saved by sb3_adt 0.1.0 as it was, where the defaults changed since."""
        return {"_legacy_policy_kwargs": {"state_keys": LEGACY_STATE_KEYS, "embedding_norm": False}}

    # ---- data -----------------------------------------------------------------------------------------------

    def _require_data(self) -> OfflineData:
        if self.data is None:
            raise ValueError(
                "This model has no dataset (models are saved without theirs). To train it further, pass "
                f"dataset=... to {type(self).__name__}.load() or call model.set_dataset(...)."
            )
        return self.data

    def _dataset_tensors(self) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Normalized states, next states and actions scaled to [-1, 1], as tensors on the device."""
        return dataset_tensors(self._require_data(), self.policy, self.device)

    def _make_transition_sampler(self) -> TransitionSampler:
        data = self._require_data()
        states, next_states, actions = self._dataset_tensors()
        return TransitionSampler(
            states, actions, data.rewards * self.reward_scale + self.reward_shift, next_states,
            data.terminations.astype(np.float32), device=self.device, seed=self.seed,
        )  # fmt: skip

    def _make_segment_sampler(self) -> SegmentSampler:
        data = self._require_data()
        states, _, actions = self._dataset_tensors()
        # In fp32 (see relabel_rows), chunk by chunk.
        prompts, weights = relabel_rows(self._relabel, states, actions, self.device)
        log_loss_weights(self.logger, weights, type(self).__name__, stacklevel=3)
        return SegmentSampler(
            states, actions, prompts, weights, data.timesteps, data.episode_starts, data.episode_lengths,
            self.context_len, device=self.device, seed=None if self.seed is None else self.seed + 1,
            anchor=self.segment_anchor, draw=self.segment_sampling,
        )  # fmt: skip
