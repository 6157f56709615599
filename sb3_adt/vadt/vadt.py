"""V-ADT: the value-prompted Autotuned Decision Transformer (section 3.2.1 of the paper)."""

from __future__ import annotations

from typing import Any, ClassVar

import minari
import numpy as np
import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_adt.common.datasets import OfflineData
from sb3_adt.common.losses import awr_weights
from sb3_adt.common.offline_algorithm import OfflineAlgorithm
from sb3_adt.common.samplers import TransitionSampler
from sb3_adt.common.validation import check_choice, check_learning_rate, check_net_arch, check_positive, check_range
from sb3_adt.vadt.policies import VADTPolicy


class VADT(OfflineAlgorithm):
    """
    Value-prompted Autotuned Decision Transformer.

    An embedded IQL critic is pretrained on the dataset; its in-sample optimal value ``V(s)`` (times
    ``value_prompt_scale``) is the prompt of every timestep, and the transformer is trained by advantage-weighted
    regression with weights ``min(exp(beta * (Q(s, a) - V(s))), 100)``. The advantage uses the unscaled values,
    as the paper's equation (3) has it (the authors' code multiplies them by the prompt scale first, which with
    MuJoCo's scale 0.001 shrinks every advantage towards 0 and so makes every weight about 1).

    Paper: "Rethinking Decision Transformer via Hierarchical Reinforcement Learning" (Ma et al., ICML 2024).

    :param policy: the policy model (``"TransformerPolicy"``)
    :param dataset: a Minari dataset id, a ``MinariDataset`` or an ``OfflineData``
    :param env: optional evaluation env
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
    :param kwargs: see :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm`
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "TransformerPolicy": VADTPolicy,
        "MultiInputPolicy": VADTPolicy,
    }
    policy: VADTPolicy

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
        _init_setup_model: bool = True,
        **kwargs: Any,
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
            policy, dataset, env, learning_rate, batch_size, context_len, _init_setup_model=False, **kwargs
        )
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

    def _critic_update(self, sampler: TransitionSampler) -> dict[str, th.Tensor]:
        return self.policy.critic.train_step(sampler.sample(self.critic_batch_size), bf16=self.bf16_enabled)

    def _relabel(self, rows: np.ndarray, states: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        prompts = self.policy.high_level.relabel(states, actions)
        if self.low_level_loss == "regression":
            return prompts, th.ones(len(states), device=states.device)
        return prompts, awr_weights(self.policy.critic.advantage(states, actions), self.beta, self.weight_clip)
