"""HIQL: hierarchical implicit Q-learning, G-ADT's critic baseline, on the framework's data layer and evaluation."""

from __future__ import annotations

from typing import Any, ClassVar, Literal

import minari
import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_adt.common.datasets import OfflineData
from sb3_adt.gadt.gadt import GADT
from sb3_adt.hiql.policies import HIQLPolicy


class HIQL(GADT):
    """
    Hierarchical Implicit Q-Learning (Park et al., 2023): G-ADT's embedded HIQL critic (action-free goal value
    V(s, g) and the AWR high-level subgoal policy ``s_{t+k} - s_t``), and an MLP low-level policy on
    ``[subgoal ; state]`` trained by AWR with G-ADT's low-level weights, so that G-ADT and HIQL differ only in
    the low level (transformer over a context, or a one-step MLP).

    As in :class:`~sb3_adt.iql.IQL`, the low-level policy is deterministic (tanh, squared error) and trained
    after the critic. HIQL without goal representation, as the ADT paper compares on AntMaze.

    :param policy: the policy model (``"MultiInputPolicy"``)
    :param dataset: a goal-conditioned Minari dataset id, ``MinariDataset`` or ``OfflineData``
    :param env: optional evaluation env
    :param learning_rate: low-level learning rate (HIQL: 3e-4)
    :param batch_size: low-level minibatch size
    :param way_steps: k of the k-step subgoals (HIQL: 25 AntMaze; the ADT paper's G-ADT: 30)
    :param beta: low-level inverse temperature (HIQL: 3.0)
    :param warmup_steps: learning-rate warm-up (HIQL: none)
    :param max_grad_norm: gradient clipping (HIQL: none)
    :param prompt_space: ``"observation"`` (HIQL: the subgoal is an observation) or ``"goal"``
    :param low_level_loss: ``"awr"`` or ``"regression"`` (unweighted, an ablation)
    :param train_prompt: ``"hindsight"`` (the state ``way_steps`` ahead) or ``"policy"`` (the high-level subgoal)
    :param low_level_goal: give the low-level policy the episode's ``desired_goal`` besides the subgoal
    :param weight_clip: upper bound of the AWR weights, low and high level
    :param self_normalize_weights: divide the loss by the batch's sum of AWR weights rather than by its size
    :param p_curr: probability of the current step as the value's goal
    :param p_traj: probability of a geometric-future step of the same episode as the value's goal
    :param p_random: probability of a uniformly random dataset step as the value's goal
    :param high_level_goals: ``"hiql"`` or ``"value"`` (see :class:`~sb3_adt.gadt.GADT`)
    :param goal_radius: distance within which a goal counts as reached (PointMaze and AntMaze: 0.45)
    :param gamma: discount factor of the value and of the geometric goal offset
    :param expectile: expectile tau of the value (HIQL: 0.7)
    :param critic_learning_rate: Adam learning rate of the value and the high-level policy
    :param critic_polyak: target update rate of the value
    :param critic_net_arch: hidden layers of each value head (HIQL: 3 x 512)
    :param high_level_net_arch: hidden layers of the high-level policy (default: ``critic_net_arch``)
    :param high_level_beta: inverse temperature of the high-level AWR (HIQL: 1.0)
    :param bf16: bfloat16 autocast of the training forward passes: ``True``, ``False`` or ``"auto"``
    :param compile: ``torch.compile`` the training steps' forward passes and losses: ``True``, ``False`` or ``"auto"``
        (see :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm`)
    :param critic_steps: gradient steps of the critic pretraining
    :param critic_batch_size: critic minibatch size (HIQL's 1024)
    :param reward_scale: not used (the value's reward comes from reaching the relabeled goal)
    :param reward_shift: not used (see ``reward_scale``)
    :param download: download a dataset id that is not present locally
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments for the policy on creation
    :param verbose: 0 no output, 1 info, 2 debug
    :param seed: seed for the pseudo random generators
    :param device: device (cpu, cuda, ...)
    :param _init_setup_model: whether or not to build the network at the creation of the instance

    ``context_len`` (always 1 here) and ``segment_anchor`` are refused with the reason; the other arguments are
    those of :class:`~sb3_adt.gadt.GADT`.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MultiInputPolicy": HIQLPolicy,
        "MlpPolicy": HIQLPolicy,
    }
    policy: HIQLPolicy
    _refused_arguments: ClassVar[dict[str, str]] = {
        name: "its low-level policy is a one-step MLP (context_len is always 1). Use GADT for a transformer over a "
        "context."
        for name in ("context_len", "segment_anchor")
    }

    def __init__(
        self,
        policy: str | type[HIQLPolicy] = "MultiInputPolicy",
        dataset: str | minari.MinariDataset | OfflineData | None = None,
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 256,
        way_steps: int = 25,
        beta: float = 3.0,
        warmup_steps: int = 0,
        max_grad_norm: float = float("inf"),
        prompt_space: str = "observation",
        low_level_loss: str = "awr",
        train_prompt: str = "hindsight",
        low_level_goal: bool = False,
        weight_clip: float = 100.0,
        self_normalize_weights: bool = False,
        p_curr: float = 0.2,
        p_traj: float = 0.5,
        p_random: float = 0.3,
        high_level_goals: str = "hiql",
        goal_radius: float = 0.45,
        gamma: float = 0.99,
        expectile: float = 0.7,
        critic_learning_rate: float = 3e-4,
        critic_polyak: float = 0.005,
        critic_net_arch: list[int] | None = None,
        high_level_net_arch: list[int] | None = None,
        high_level_beta: float = 1.0,
        bf16: bool | Literal["auto"] = False,
        compile: bool | Literal["auto"] = False,
        critic_steps: int = 1_000_000,
        critic_batch_size: int = 1024,
        reward_scale: float = 1.0,
        reward_shift: float = 0.0,
        download: bool = False,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        # context_len and segment_anchor are refused by name (_refused_arguments) before this runs.
        super().__init__(
            policy, dataset, env, learning_rate, batch_size, context_len=1, way_steps=way_steps, beta=beta,
            prompt_space=prompt_space, low_level_loss=low_level_loss, train_prompt=train_prompt,
            low_level_goal=low_level_goal, weight_clip=weight_clip, self_normalize_weights=self_normalize_weights,
            p_curr=p_curr, p_traj=p_traj, p_random=p_random, high_level_goals=high_level_goals,
            goal_radius=goal_radius, gamma=gamma, expectile=expectile, critic_learning_rate=critic_learning_rate,
            critic_polyak=critic_polyak, critic_net_arch=critic_net_arch, high_level_net_arch=high_level_net_arch,
            high_level_beta=high_level_beta, warmup_steps=warmup_steps, max_grad_norm=max_grad_norm, bf16=bf16,
            compile=compile,
            critic_steps=critic_steps, critic_batch_size=critic_batch_size, reward_scale=reward_scale,
            reward_shift=reward_shift, download=download, tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs, verbose=verbose, seed=seed, device=device,
            _init_setup_model=_init_setup_model,
        )  # fmt: skip
