"""IQL: implicit Q-learning with an advantage-weighted MLP actor, on the framework's data layer and evaluation."""

from __future__ import annotations

from typing import Any, ClassVar, Literal

import minari
import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_adt.common.datasets import OfflineData
from sb3_adt.iql.policies import IQLPolicy
from sb3_adt.vadt.vadt import VADT


class IQL(VADT):
    """
    Implicit Q-Learning (Kostrikov et al., 2022), the critic baseline of V-ADT: the same embedded IQL critic,
    pretrained for ``critic_steps``, then an MLP actor trained by advantage-weighted regression with weights
    ``min(exp(beta * (Q - V)), 100)``. It is V-ADT without the prompt and with a one-step MLP actor instead of the
    transformer, so both run on the same data, normalization and evaluation.

    Two choices differ from the IQL paper and are on purpose: the actor is deterministic (tanh) and regressed
    with a squared error, the low-level loss of every policy here (IQL's actor is a Gaussian trained by
    log-likelihood, evaluated at its mean); and the actor is trained after the critic rather than alongside it
    (IQL's critic never uses the actor, so the critic it ends with is the same).

    :param policy: the policy model (``"MlpPolicy"``)
    :param dataset: a Minari dataset id, a ``MinariDataset`` or an ``OfflineData``
    :param env: optional evaluation env
    :param learning_rate: actor learning rate (IQL: 3e-4)
    :param batch_size: actor minibatch size (transitions)
    :param beta: inverse temperature of the AWR actor (IQL: 3.0 MuJoCo, 10.0 AntMaze)
    :param warmup_steps: linear learning-rate warm-up of the actor (IQL: none)
    :param max_grad_norm: gradient clipping of the actor (IQL: none)
    :param weight_clip: upper bound of the AWR weights
    :param self_normalize_weights: divide the loss by the batch's sum of AWR weights rather than by its size
    :param gamma: discount factor of the critic
    :param expectile: IQL expectile tau (0.7 MuJoCo, 0.9 AntMaze)
    :param critic_learning_rate: Adam learning rate of the critic
    :param critic_polyak: target update rate of the critic
    :param critic_net_arch: hidden layers of V and Q
    :param bf16: bfloat16 autocast of the training forward passes: ``True``, ``False`` or ``"auto"``
    :param compile: ``torch.compile`` the training steps' forward passes and losses: ``True``, ``False`` or ``"auto"``
        (see :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm`)
    :param critic_steps: gradient steps of the critic pretraining
    :param critic_batch_size: critic minibatch size (transitions)
    :param reward_scale: critic rewards are ``reward * reward_scale + reward_shift``
    :param reward_shift: see ``reward_scale`` (e.g. -1 for AntMaze)
    :param segment_sampling: ``"uniform"`` or ``"weighted"``: the actor's transitions drawn in proportion to their
        AWR weights, the loss corrected so that its expectation is the uniform draw's (see
        :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm`)
    :param download: download a dataset id that is not present locally
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments for the policy on creation
    :param verbose: 0 no output, 1 info, 2 debug
    :param seed: seed for the pseudo random generators
    :param device: device (cpu, cuda, ...)
    :param _init_setup_model: whether or not to build the network at the creation of the instance

    V-ADT's transformer and prompt arguments (``context_len``, always 1 here, ``value_prompt_scale``, ...) are
    refused with the reason; the others are those of :class:`~sb3_adt.vadt.vadt.VADT` and
    :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm`.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": IQLPolicy,
        "MultiInputPolicy": IQLPolicy,
    }
    policy: IQLPolicy
    _refused_arguments: ClassVar[dict[str, str]] = {
        name: "its actor is a one-step MLP without a prompt (context_len is always 1). Use VADT for a transformer "
        "with a value prompt."
        for name in ("context_len", "value_prompt_scale", "train_prompt", "prompt", "tokens_per_step", "low_level_loss",
                     "segment_anchor")
    }  # fmt: skip

    def __init__(
        self,
        policy: str | type[IQLPolicy] = "MlpPolicy",
        dataset: str | minari.MinariDataset | OfflineData | None = None,
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 256,
        beta: float = 3.0,
        warmup_steps: int = 0,
        max_grad_norm: float = float("inf"),
        weight_clip: float = 100.0,
        self_normalize_weights: bool = False,
        gamma: float = 0.99,
        expectile: float = 0.7,
        critic_learning_rate: float = 3e-4,
        critic_polyak: float = 0.005,
        critic_net_arch: list[int] | None = None,
        bf16: bool | Literal["auto"] = False,
        compile: bool | Literal["auto"] = False,
        critic_steps: int = 1_000_000,
        critic_batch_size: int = 256,
        reward_scale: float = 1.0,
        reward_shift: float = 0.0,
        segment_sampling: Literal["uniform", "weighted"] = "uniform",
        download: bool = False,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        # V-ADT's transformer and prompt arguments are refused by name (_refused_arguments) before this runs.
        super().__init__(
            policy, dataset, env, learning_rate, batch_size, context_len=1, beta=beta, weight_clip=weight_clip,
            self_normalize_weights=self_normalize_weights, gamma=gamma, expectile=expectile,
            critic_learning_rate=critic_learning_rate, critic_polyak=critic_polyak, critic_net_arch=critic_net_arch,
            warmup_steps=warmup_steps, max_grad_norm=max_grad_norm, bf16=bf16, compile=compile,
            critic_steps=critic_steps,
            critic_batch_size=critic_batch_size, reward_scale=reward_scale, reward_shift=reward_shift,
            segment_sampling=segment_sampling, download=download, tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs, verbose=verbose, seed=seed, device=device, _init_setup_model=_init_setup_model,
        )  # fmt: skip
