"""V-ADT: the value-prompted Autotuned Decision Transformer (section 3.2.1 of the paper)."""

from __future__ import annotations

from typing import Any, ClassVar, Literal

import minari
import numpy as np
import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_adt.common.datasets import OfflineData
from sb3_adt.common.losses import awr_weights
from sb3_adt.common.offline_algorithm import OfflineAlgorithm
from sb3_adt.common.samplers import TransitionSource
from sb3_adt.common.validation import check_choice, check_learning_rate, check_net_arch, check_positive, check_range
from sb3_adt.vadt.policies import VADTPolicy


class VADT(OfflineAlgorithm):
    """
    Value-prompted Autotuned Decision Transformer.

    An embedded IQL critic is pretrained on the dataset; its in-sample optimal value ``V(s)`` (times
    ``value_prompt_scale``) is the prompt of every timestep, and the transformer is trained by advantage-weighted
    regression with weights ``min(exp(beta * (Q(s, a) - V(s))), 100)``. The advantage uses the unscaled values,
    as the paper's equation (3) has it. The authors' code multiplies Q and V by its ``reward_scale`` before
    taking the advantage, but its released MuJoCo configs set that scale to 1.0 (not the paper's 0.001), so its
    advantages are unscaled too; the same configs train at batch 4096 and learning rate 8e-4 for 100k steps
    (the V-ADT docs page lists them beside the paper's).

    Paper: "Rethinking Decision Transformer via Hierarchical Reinforcement Learning" (Ma et al., ICML 2024).

    :param policy: the policy model (``"TransformerPolicy"``)
    :param dataset: a Minari dataset id, a ``MinariDataset`` or an ``OfflineData``
    :param env: optional evaluation env
    :param learning_rate: transformer learning rate (AdamW)
    :param batch_size: transformer minibatch size (segments)
    :param context_len: K, timesteps per segment
    :param beta: inverse temperature 1/alpha of the low-level AWR loss (paper: 3.0 for MuJoCo and Kitchen;
        1.0, 3.0, 6.0, 6.0, 6.0, 15.0 for antmaze umaze, umaze-diverse, medium-diverse, medium-play,
        large-diverse, large-play)
    :param value_prompt_scale: the prompt is ``V(s) * value_prompt_scale`` (paper: 0.001 MuJoCo, 1.0 otherwise)
    :param train_prompt: ``"v"`` (the paper) or ``"q"`` (the authors' code trains on Q(s, a) and evaluates on V(s))
    :param low_level_loss: ``"awr"`` (ADT) or ``"regression"`` (DT's loss with the value prompt, an ablation)
    :param prompt: ``"value"`` (V-ADT) or ``"none"`` (the transformer trained with AWR alone, an ablation)
    :param tokens_per_step: 2 (``[prompt ; state]`` and action, the paper's choice) or 3 (a separate prompt token,
        DT's tokenization, an ablation)
    :param self_normalize_weights: divide the loss by the batch's sum of AWR weights rather than by its number of
        steps (:func:`~sb3_adt.common.losses.weighted_regression`); off is the paper's loss
    :param weight_clip: upper bound of the AWR weights
    :param gamma: discount factor of the critic
    :param expectile: IQL expectile tau (0.7 MuJoCo, 0.9 AntMaze)
    :param critic_learning_rate: Adam learning rate of the critic
    :param critic_polyak: target update rate of the critic
    :param critic_net_arch: hidden layers of V and Q
    :param warmup_steps: linear learning-rate warm-up of the transformer, capped at a tenth of each ``learn``'s run
    :param max_grad_norm: gradient clipping of the transformer
    :param bf16: bfloat16 autocast of the training forward passes: ``True``, ``False`` or ``"auto"``
    :param compile: ``torch.compile`` the training steps' forward passes and losses: ``True``, ``False`` or ``"auto"``
        (see :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm`)
    :param critic_steps: gradient steps of the critic pretraining (the paper's 1M; ``learn`` warns when they
        dwarf its ``total_timesteps``)
    :param critic_batch_size: critic minibatch size (transitions)
    :param reward_scale: critic rewards are ``reward * reward_scale + reward_shift``
    :param reward_shift: see ``reward_scale`` (e.g. -1 for AntMaze)
    :param segment_anchor: ``"end"`` (the default) or ``"start"`` (the original DT's and the authors' code's
        sampling, its default in sb3_adt 0.2.0): whether the step drawn uniformly ends or starts a training
        segment. Drawn starts train an episode's first ``context_len - 1`` steps, the ones every evaluation begins
        with, in fewer segments than its middle; drawn ends train every step in the same number of segments (and
        an episode's last steps less); how ends and starts scored at a CPU budget is in
        studies/results/awr_screen.md. ``"mixed"``: each segment one or the other at even odds, so that both ends
        of an episode train
    :param segment_sampling: ``"uniform"`` (the paper's) or ``"weighted"``: training segments drawn in proportion
        to the sum of their AWR weights, the loss corrected so that its expectation is the uniform draw's (see
        :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm`)
    :param download: download a dataset id that is not present locally
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments for the policy on creation
    :param verbose: 0 no output, 1 info, 2 debug
    :param seed: seed for the pseudo random generators
    :param device: device (cpu, cuda, ...)
    :param _init_setup_model: whether or not to build the network at the creation of the instance

    The shared arguments are described at length in :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm`.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "TransformerPolicy": VADTPolicy,
        "MultiInputPolicy": VADTPolicy,
    }
    policy: VADTPolicy
    # Zips saved before segment_anchor existed were trained on drawn segment starts.
    _former_defaults: ClassVar[dict[str, Any]] = {"segment_anchor": "start"}

    def __init__(
        self,
        policy: str | type[VADTPolicy] = "TransformerPolicy",
        dataset: str | minari.MinariDataset | OfflineData | None = None,
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 1e-4,
        batch_size: int = 256,
        context_len: int = 20,
        beta: float = 3.0,
        value_prompt_scale: float = 1.0,
        train_prompt: str = "v",
        low_level_loss: str = "awr",
        prompt: str = "value",
        tokens_per_step: int = 2,
        weight_clip: float = 100.0,
        self_normalize_weights: bool = False,
        gamma: float = 0.99,
        expectile: float = 0.7,
        critic_learning_rate: float = 3e-4,
        critic_polyak: float = 0.005,
        critic_net_arch: list[int] | None = None,
        warmup_steps: int = 10_000,
        max_grad_norm: float = 0.25,
        bf16: bool | Literal["auto"] = False,
        compile: bool | Literal["auto"] = False,
        critic_steps: int = 1_000_000,
        critic_batch_size: int = 256,
        reward_scale: float = 1.0,
        reward_shift: float = 0.0,
        segment_anchor: Literal["start", "end", "mixed"] = "end",
        segment_sampling: Literal["uniform", "weighted"] = "uniform",
        download: bool = False,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        check_choice("low_level_loss", low_level_loss, ("awr", "regression"))
        check_choice("train_prompt", train_prompt, ("v", "q"))
        check_choice("prompt", prompt, ("value", "none"))
        check_choice("tokens_per_step", tokens_per_step, (2, 3))
        check_positive("beta", beta)
        check_positive("value_prompt_scale", value_prompt_scale)
        check_positive("weight_clip", weight_clip)
        check_range("gamma", gamma, 0.0, 1.0, low_open=True)
        check_range("expectile", expectile, 0.0, 1.0, low_open=True, high_open=True)
        check_learning_rate("critic_learning_rate", critic_learning_rate)
        check_range("critic_polyak", critic_polyak, 0.0, 1.0, low_open=True)
        check_net_arch("critic_net_arch", critic_net_arch)
        self.beta = beta
        self.value_prompt_scale = value_prompt_scale
        self.train_prompt = train_prompt
        self.low_level_loss = low_level_loss
        self.prompt = prompt
        self.tokens_per_step = tokens_per_step
        self.weight_clip = weight_clip
        self.self_normalize_weights = self_normalize_weights
        self.gamma = gamma
        self.expectile = expectile
        self.critic_learning_rate = critic_learning_rate
        self.critic_polyak = critic_polyak
        self.critic_net_arch = critic_net_arch
        super().__init__(
            policy, dataset, env, learning_rate, batch_size, context_len, warmup_steps=warmup_steps,
            max_grad_norm=max_grad_norm, bf16=bf16, compile=compile,
            critic_steps=critic_steps, critic_batch_size=critic_batch_size,
            reward_scale=reward_scale, reward_shift=reward_shift, segment_anchor=segment_anchor, download=download,
            segment_sampling=segment_sampling,
            tensorboard_log=tensorboard_log, policy_kwargs=policy_kwargs, verbose=verbose, seed=seed, device=device,
            _init_setup_model=False,
        )  # fmt: skip
        if _init_setup_model:
            self._setup_model()

    def _policy_kwargs(self) -> dict[str, Any]:
        return {
            **super()._policy_kwargs(),
            "value_prompt_scale": self.value_prompt_scale,
            "train_prompt": self.train_prompt,
            "prompt": self.prompt,
            "tokens_per_step": self.tokens_per_step,
            "critic_kwargs": dict(
                net_arch=self.critic_net_arch, learning_rate=self.critic_learning_rate, gamma=self.gamma,
                tau=self.expectile, polyak=self.critic_polyak,
            ),
        }  # fmt: skip

    def _critic_optimizer_names(self) -> list[str]:
        return ["policy.critic.q_optimizer", "policy.critic.v_optimizer"]

    def set_parameters(
        self, load_path_or_dict: str | dict[str, Any], exact_match: bool = True, device: th.device | str = "auto"
    ) -> None:
        params = load_path_or_dict
        if isinstance(params, dict) and "policy.critic.q_optimizer" in params:
            # Zips of sb3_adt <= 0.1.0 hold the twin Q's optimizer state per member.
            upgraded = self.policy.critic.upgrade_q_optimizer_state(params["policy.critic.q_optimizer"])
            params = {**params, "policy.critic.q_optimizer": upgraded}
        super().set_parameters(params, exact_match=exact_match, device=device)

    def _critic_update(self, sampler: TransitionSource) -> dict[str, th.Tensor]:
        return self.policy.critic.train_step(sampler.sample(self.critic_batch_size), bf16=self.bf16_enabled)

    def _relabel(self, rows: np.ndarray, states: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        prompts = self.policy.high_level.relabel(states, actions)
        if self.low_level_loss == "regression":
            return prompts, th.ones(len(states), device=states.device)
        return prompts, awr_weights(self.policy.critic.advantage(states, actions), self.beta, self.weight_clip)
