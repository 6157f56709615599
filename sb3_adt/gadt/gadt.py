"""G-ADT: the goal-prompted Autotuned Decision Transformer (section 3.2.2 of the paper)."""

from __future__ import annotations

import warnings
from typing import Any, ClassVar, Literal

import minari
import numpy as np
import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_adt.common.datasets import ROBOT_KEYS, STATE_KEYS, OfflineData
from sb3_adt.common.losses import awr_weights
from sb3_adt.common.offline_algorithm import OfflineAlgorithm
from sb3_adt.common.samplers import GoalSampler, check_goal_sampling, episode_last_rows, hindsight_subgoal_rows
from sb3_adt.common.validation import (
    check_choice,
    check_learning_rate,
    check_net_arch,
    check_positive,
    check_range,
)
from sb3_adt.gadt.policies import GADTPolicy, check_goal_space


class GADT(OfflineAlgorithm):
    """
    Goal-prompted Autotuned Decision Transformer.

    An embedded HIQL critic is pretrained on the dataset with HIQL's goal relabeling (see
    :class:`~sb3_adt.common.samplers.GoalSampler`): a goal-conditioned value V(s, g) and a high-level policy that
    proposes the k-step jump ``s_{t+k} - s_t`` towards a goal (k = ``way_steps``). The low-level transformer acts
    on ``[subgoal ; state]`` tokens. In training the subgoal of step t is the hindsight subgoal s_{t+k} of the
    same episode (clamped at its end) and the loss is advantage-weighted regression with weights
    ``min(exp(beta * (V(s_{t+1}, g_t) - V(s_t, g_t))), weight_clip)``, g_t the subgoal (as a goal-space point: the
    achieved goal of s_{t+k}). At prediction the subgoal is ``s + pi_h(s, desired_goal)``, recomputed at every step.
    The dataset's rewards and terminals are not used (nor ``reward_scale`` / ``reward_shift``): the value's
    reward ``success - 1`` comes from reaching the relabeled goal.

    Which choice follows which source: s is the robot state ``[observation ; achieved_goal]`` and an
    observation-space subgoal is such a state (HIQL on AntMaze, whose x, y are only in ``achieved_goal``); the
    low-level transformer sees ``[subgoal ; s]`` without the episode's goal (the paper's ``pi(a | s, subgoal)``;
    ``low_level_goal=True`` adds it); the critic trains on batches of 1024 with high-level goals drawn from the rest
    of the episode and targets clamped at them (HIQL's code); the token embeddings are layer-normalized (DT, CORL's
    DT and the ADT authors' code). sb3_adt 0.1.0 had none of these; its zips load with their own layout.

    The dataset (and env) must have goal dict observations (``observation``, ``achieved_goal``,
    ``desired_goal``); V-ADT needs none. PointMaze and AntMaze report reaching the goal as ``info["success"]``;
    SB3's ``EvalCallback`` reads ``info["is_success"]``: wrap the evaluation env in
    :class:`~sb3_adt.common.wrappers.SuccessInfoWrapper` (and make it with ``continuing_task=False`` so that an
    episode ends when its goal is reached) to see ``eval/success_rate``.

    Paper: "Rethinking Decision Transformer via Hierarchical Reinforcement Learning" (Ma et al., ICML 2024);
    the critic: "HIQL: Offline Goal-Conditioned RL with Latent States as Actions" (Park et al., NeurIPS 2023).

    :param policy: the policy model (``"TransformerPolicy"``)
    :param dataset: a goal-conditioned Minari dataset id, a ``MinariDataset`` or an ``OfflineData``
    :param env: optional evaluation env (goal dict observations)
    :param learning_rate: transformer learning rate
    :param batch_size: transformer minibatch size (segments)
    :param context_len: K, timesteps per segment (paper: 10 for G-ADT). At small budgets prefer
        ``context_len=1``: how 1 and 10 scored against HIQL at a CPU budget is on the G-ADT docs page, "Results:
        G-ADT against HIQL on PointMaze"
    :param way_steps: k, the steps between a state and its subgoal (paper: 30, 20 for kitchen partial / mixed)
    :param beta: inverse temperature of the low-level AWR loss (paper: 1.0 for all G-ADT datasets)
    :param prompt_space: ``"observation"`` (the paper and HIQL: the subgoal is an observation) or ``"goal"`` (an
        achieved-goal point, the Waypoint Transformer's choice)
    :param low_level_loss: ``"awr"`` (ADT) or ``"regression"`` (unweighted, an ablation)
    :param train_prompt: the prompts of training: ``"hindsight"`` (the paper: the state ``way_steps`` ahead in the
        same episode) or ``"policy"`` (the high-level policy's subgoal towards the step's ``desired_goal``, the very
        prompt of prediction; the AWR advantage is then taken towards that subgoal)
    :param low_level_goal: give the low-level transformer the episode's ``desired_goal`` in its state besides the
        subgoal. Off by default: the paper's low-level policy is ``pi(a | s, subgoal)``, and with the data's own goal
        in view the transformer can clone the data's goal-reaching and ignore the subgoal.
    :param self_normalize_weights: divide the loss by the batch's sum of AWR weights rather than by its number of
        steps (:func:`~sb3_adt.common.losses.weighted_regression`); off is the paper's loss
    :param weight_clip: upper bound of the AWR weights, low and high level
    :param p_curr: probability of the current step as the value's goal
    :param p_traj: probability of a geometric-future step of the same episode as the value's goal
    :param p_random: probability of a uniformly random dataset step as the value's goal
    :param high_level_goals: ``"hiql"`` (HIQL: the high-level goal is a uniformly drawn later state of the same
        episode and the target is clamped at it) or ``"value"`` (the value's goal mix and the unclamped k-step
        target, sb3_adt 0.1.0); see :class:`~sb3_adt.common.samplers.GoalSampler`
    :param goal_radius: distance within which a goal counts as reached (PointMaze and AntMaze: 0.45)
    :param gamma: discount factor of the value and of the geometric goal offset
    :param expectile: expectile tau of the value (HIQL: 0.7)
    :param critic_learning_rate: Adam learning rate of the value and the high-level policy
    :param critic_polyak: target update rate of the value
    :param critic_net_arch: hidden layers of each value head (HIQL: 3 x 512)
    :param high_level_net_arch: hidden layers of the high-level policy (default: ``critic_net_arch``)
    :param high_level_beta: inverse temperature of the high-level AWR (HIQL: 1.0)
    :param warmup_steps: linear learning-rate warm-up of the transformer, capped at a tenth of each ``learn``'s run
    :param max_grad_norm: gradient clipping of the transformer
    :param bf16: bfloat16 autocast of the training forward passes: ``True``, ``False`` or ``"auto"``
    :param compile: ``torch.compile`` the training steps' forward passes and losses: ``True``, ``False`` or ``"auto"``
        (see :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm`)
    :param critic_steps: gradient steps of the critic pretraining (``learn`` warns when they dwarf its
        ``total_timesteps``)
    :param critic_batch_size: critic minibatch size (HIQL's 1024)
    :param reward_scale: not used (the value's reward comes from reaching the relabeled goal)
    :param reward_shift: not used (see ``reward_scale``)
    :param segment_anchor: ``"end"`` (the default) or ``"start"`` (the paper's, DT's and the authors' code's
        sampling, its default in sb3_adt 0.2.0): whether the step drawn uniformly ends or starts a training
        segment. Drawn ends train an episode's first ``context_len - 1`` steps, where every evaluation begins, as
        often as its middle (how ends and starts scored on the mazes: studies/results/awr_screen.md, "G-ADT on the
        mazes"). ``"mixed"``: each segment one or the other at even odds, so that both ends of an episode train
    :param context_actions: whether the low-level transformer's action tokens carry the context's past actions.
        ``False`` (the default) keeps the paper's two tokens per step, the action tokens holding only the timestep;
        ``True`` is the paper's and the authors' code's, and what zips saved without the argument keep (how both
        scored on the mazes: studies/results/awr_screen.md, "G-ADT on the mazes"). This argument is G-ADT's one way
        to set it: a ``context_actions`` key of ``policy_kwargs`` is taken as this argument, with a
        ``FutureWarning``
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
        "TransformerPolicy": GADTPolicy,
        "MultiInputPolicy": GADTPolicy,
    }
    policy: GADTPolicy
    # Zips saved before drawn ends and context without past actions became the defaults were trained on drawn
    # segment starts, with the past actions.
    _former_defaults: ClassVar[dict[str, Any]] = {"segment_anchor": "start", "context_actions": True}
    online_refusal: ClassVar[str | None] = (
        "its critic and its subgoals are trained by hindsight goal relabeling over whole episodes of the dataset "
        "(GoalSampler), with the reward success - 1 of the relabeled goal rather than the env's reward; online "
        "episodes would need goal relabeling of the replay buffer too, which is not implemented. Fine-tune VADT or "
        "IQL online, or train GADT/HIQL offline on a dataset that includes the new episodes."
    )

    def __init__(
        self,
        policy: str | type[GADTPolicy] = "TransformerPolicy",
        dataset: str | minari.MinariDataset | OfflineData | None = None,
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 1e-4,
        batch_size: int = 256,
        context_len: int = 10,
        way_steps: int = 30,
        beta: float = 1.0,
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
        warmup_steps: int = 10_000,
        max_grad_norm: float = 0.25,
        bf16: bool | Literal["auto"] = False,
        compile: bool | Literal["auto"] = False,
        critic_steps: int = 1_000_000,
        critic_batch_size: int = 1024,
        reward_scale: float = 1.0,
        reward_shift: float = 0.0,
        segment_anchor: Literal["start", "end", "mixed"] = "end",
        context_actions: bool = False,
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
        check_choice("prompt_space", prompt_space, ("observation", "goal"))
        check_choice("high_level_goals", high_level_goals, ("hiql", "value"))
        check_choice("train_prompt", train_prompt, ("hindsight", "policy"))
        # Checked here too so that bad arguments fail at construction, not at the first learn().
        check_goal_sampling(way_steps, p_curr, p_traj, p_random, gamma)
        check_positive("beta", beta)
        check_positive("weight_clip", weight_clip)
        check_positive("goal_radius", goal_radius)
        check_range("expectile", expectile, 0.0, 1.0, low_open=True, high_open=True)
        check_learning_rate("critic_learning_rate", critic_learning_rate)
        check_range("critic_polyak", critic_polyak, 0.0, 1.0, low_open=True)
        check_net_arch("critic_net_arch", critic_net_arch)
        check_net_arch("high_level_net_arch", high_level_net_arch)
        check_positive("high_level_beta", high_level_beta)
        self.way_steps = way_steps
        self.beta = beta
        self.prompt_space = prompt_space
        self.low_level_loss = low_level_loss
        self.low_level_goal = bool(low_level_goal)
        self.train_prompt = train_prompt
        self.weight_clip = weight_clip
        self.self_normalize_weights = self_normalize_weights
        self.p_curr, self.p_traj, self.p_random = p_curr, p_traj, p_random
        self.high_level_goals = high_level_goals
        self.goal_radius = goal_radius
        self.gamma = gamma
        self.expectile = expectile
        self.critic_learning_rate = critic_learning_rate
        self.critic_polyak = critic_polyak
        self.critic_net_arch = critic_net_arch
        self.high_level_net_arch = high_level_net_arch
        self.high_level_beta = high_level_beta
        policy_kwargs = dict(policy_kwargs or {})
        if "context_actions" in policy_kwargs:
            # The calls of before this argument existed keep working, and say where the setting now goes.
            context_actions = policy_kwargs.pop("context_actions")
            name = type(self).__name__
            warnings.warn(
                f"{name}(policy_kwargs=dict(context_actions={context_actions!r})) is deprecated: pass "
                f"{name}(context_actions={context_actions!r}), G-ADT's own argument (used here as that).",
                FutureWarning,
                stacklevel=2,
            )
        self.context_actions = bool(context_actions)
        super().__init__(
            policy, dataset, env, learning_rate, batch_size, context_len, warmup_steps=warmup_steps,
            max_grad_norm=max_grad_norm, bf16=bf16, compile=compile,
            critic_steps=critic_steps, critic_batch_size=critic_batch_size,
            reward_scale=reward_scale, reward_shift=reward_shift, segment_anchor=segment_anchor, download=download,
            segment_sampling=segment_sampling,
            tensorboard_log=tensorboard_log, policy_kwargs=policy_kwargs, verbose=verbose, seed=seed, device=device,
            _init_setup_model=False,
        )  # fmt: skip
        if self.data is not None:
            check_goal_space(self.data.observation_space, f"Dataset '{self.data.dataset_id}'")
        elif self.env is not None:
            check_goal_space(self.env.observation_space, "The env")
        if _init_setup_model:
            self._setup_model()

    @classmethod
    def _legacy_attributes(cls) -> dict[str, Any]:
        return {**super()._legacy_attributes(), "high_level_goals": "value"}

    def _setup_model(self) -> None:
        # A zip saved while policy_kwargs could carry context_actions built its policy from that key: it becomes
        # the argument, so that the model acts as it was trained and says so.
        if "context_actions" in self.policy_kwargs:
            self.policy_kwargs = dict(self.policy_kwargs)
            self.context_actions = bool(self.policy_kwargs.pop("context_actions"))
        super()._setup_model()

    def _policy_kwargs(self) -> dict[str, Any]:
        return {
            **super()._policy_kwargs(),
            "prompt_space": self.prompt_space,
            "context_actions": self.context_actions,
            "state_keys": STATE_KEYS if self.low_level_goal else ROBOT_KEYS,
            "critic_kwargs": dict(
                net_arch=self.critic_net_arch, high_level_net_arch=self.high_level_net_arch,
                learning_rate=self.critic_learning_rate, gamma=self.gamma, expectile=self.expectile,
                polyak=self.critic_polyak, high_level_beta=self.high_level_beta, weight_clip=self.weight_clip,
            ),
        }  # fmt: skip

    def _set_normalization(self, data: OfflineData) -> None:
        super()._set_normalization(data)
        goals = data.parts["achieved_goal"]
        self.policy.set_goal_normalization(goals.mean(0), goals.std(0) + 1e-3)

    def _critic_optimizer_names(self) -> list[str]:
        return ["policy.critic.value_optimizer", "policy.critic.high_level_optimizer"]

    # ---- goal-conditioned data ------------------------------------------------------------------------------

    def _goal_arrays(self, rows: np.ndarray | slice) -> dict[str, th.Tensor]:
        """Normalized observation, next observation, goal-space and prompt-space points of dataset rows."""
        data = self._require_data()
        to = lambda x: th.as_tensor(x, dtype=th.float32, device=self.device)  # noqa: E731
        robot, next_robot = data.state_arrays(self.policy.robot_keys, rows)
        with th.no_grad():
            arrays = {
                "observations": self.policy.normalize_observation(to(robot)),
                "next_observations": self.policy.normalize_observation(to(next_robot)),
                "goals": self.policy.normalize_goal(to(data.parts["achieved_goal"][rows])),
            }
        arrays["subgoal_points"] = arrays["observations" if self.prompt_space == "observation" else "goals"]
        return arrays

    def _make_transition_sampler(self) -> GoalSampler:  # type: ignore[override]
        data = self._require_data()
        arrays = self._goal_arrays(slice(None))
        return GoalSampler(
            **arrays, achieved_goals=data.parts["achieved_goal"], episode_starts=data.episode_starts,
            episode_lengths=data.episode_lengths, way_steps=self.way_steps, p_curr=self.p_curr, p_traj=self.p_traj,
            p_random=self.p_random, gamma=self.gamma, goal_radius=self.goal_radius, device=self.device,
            seed=self.seed, high_level_goals=self.high_level_goals,
        )  # fmt: skip

    def _critic_update(self, sampler: GoalSampler) -> dict[str, th.Tensor]:  # type: ignore[override]
        return self.policy.critic.train_step(sampler.sample(self.critic_batch_size), bf16=self.bf16_enabled)

    def _relabel(self, rows: np.ndarray, states: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        data = self._require_data()
        last_rows = episode_last_rows(data.episode_starts, data.episode_lengths)
        sub_rows = hindsight_subgoal_rows(rows, last_rows, self.way_steps)
        here, subgoal = self._goal_arrays(rows), self._goal_arrays(sub_rows)
        if self.train_prompt == "policy":
            # The prompt of prediction: the high-level policy's subgoal towards the step's desired goal.
            to = lambda x: th.as_tensor(x[rows], dtype=th.float32, device=self.device)  # noqa: E731
            goals = self.policy.normalize_goal(to(data.parts["desired_goal"]))
            achieved = self.policy.normalize_goal(to(data.parts["achieved_goal"]))
            prompts = self.policy.high_level(states, goals=goals, achieved_goals=achieved)
            goal = self.policy.prompt_goal_point(prompts)
        else:
            prompts = self.policy.high_level.relabel(states, actions, subgoals=subgoal["subgoal_points"])
            goal = subgoal["goals"]
        if self.low_level_loss == "regression":
            return prompts, th.ones(len(rows), device=states.device)
        critic = self.policy.critic
        advantage = critic.value(here["next_observations"], goal) - critic.value(here["observations"], goal)
        return prompts, awr_weights(advantage, self.beta, self.weight_clip)
