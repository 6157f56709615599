"""DT: the Decision Transformer as the special case of the framework with a return-to-go prompt."""

from __future__ import annotations

import warnings
from typing import Any, ClassVar, Literal

import minari
import numpy as np
import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_adt.common.context import TransformerContext
from sb3_adt.common.datasets import OfflineData
from sb3_adt.common.losses import squashed_gaussian_terms
from sb3_adt.common.offline_algorithm import OfflineAlgorithm
from sb3_adt.common.validation import check_finite, check_positive
from sb3_adt.dt.policies import DTPolicy


def returns_to_go(rewards: np.ndarray, episode_starts: np.ndarray) -> np.ndarray:
    """
    Undiscounted return from each step to the end of its episode.

    :param rewards: per-step rewards of the flat dataset, (N,)
    :param episode_starts: first row of each episode, (E,)
    :return: ``R_t = sum_{i >= t} r_i`` within each episode, (N,)
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    totals = np.add.reduceat(rewards, episode_starts)
    episode = np.repeat(np.arange(len(episode_starts)), np.diff(np.append(episode_starts, len(rewards))))
    # Return-to-go = episode total minus what came before the step in its episode.
    before = np.cumsum(rewards) - rewards
    before -= (np.cumsum(rewards) - rewards)[episode_starts][episode]
    return (totals[episode] - before).astype(np.float32)


class DT(OfflineAlgorithm):
    """
    Decision Transformer (Chen et al., 2021) in the ADT framework: the prompt is the return-to-go, the low-level
    loss plain regression (every weight 1), and there is no critic (``critic_steps`` is 0).

    At prediction the prompt starts at ``target_return`` and is decremented by the rewards received, so DT needs
    the rewards: :meth:`predict` takes ``rewards=...`` and :func:`sb3_adt.common.evaluation.evaluate_policy` feeds
    them. SB3's ``evaluate_policy`` (and rl-zoo3's ``enjoy``) never pass rewards; without them the prompt stays
    at the target (a warning says so once).

    :param policy: the policy model (``"TransformerPolicy"``)
    :param dataset: a Minari dataset id, a ``MinariDataset`` or an ``OfflineData``
    :param env: optional evaluation env
    :param target_return: desired episode return at prediction, in reward units; None: the best return in the
        dataset
    :param return_scale: the prompt is ``return_to_go * return_scale`` (0.001 for MuJoCo, as DT and CORL)
    :param learning_rate: transformer learning rate (AdamW)
    :param batch_size: transformer minibatch size (segments)
    :param context_len: K, timesteps per segment
    :param warmup_steps: linear learning-rate warm-up of the transformer, capped at a tenth of each ``learn``'s run
    :param max_grad_norm: gradient clipping of the transformer
    :param bf16: bfloat16 autocast of the training forward passes: ``True``, ``False`` or ``"auto"``
    :param compile: ``torch.compile`` the training steps' forward passes and losses: ``True``, ``False`` or ``"auto"``
        (see :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm`)
    :param segment_anchor: ``"start"`` or ``"end"``: whether the step drawn uniformly starts or ends a segment
    :param stochastic: Online DT's policy (Zheng et al., 2022) in place of DT's deterministic one: a tanh-squashed
        Gaussian trained on the likelihood of the data's actions plus a tuned entropy bonus
        (:func:`~sb3_adt.common.losses.squashed_gaussian_terms`); ``predict(deterministic=False)`` and
        ``learn_online`` sample it, ``deterministic=True`` (evaluation) acts with ``tanh(mean)``
    :param target_entropy: the entropy the temperature is tuned towards (None: ``-action_dim``, Online DT's)
    :param init_temperature: the entropy bonus's temperature at the start (0.1, Online DT's)
    :param temperature_learning_rate: Adam's learning rate of the log temperature (1e-4, Online DT's)
    :param download: download a dataset id that is not present locally
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments for the policy on creation
    :param verbose: 0 no output, 1 info, 2 debug
    :param seed: seed for the pseudo random generators
    :param device: device (cpu, cuda, ...)
    :param _init_setup_model: whether or not to build the network at the creation of the instance

    DT has no critic: the critic arguments of the other algorithms (``critic_steps``, ``reward_scale``, ...) are
    refused with the reason. The shared arguments are described at length in
    :class:`~sb3_adt.common.offline_algorithm.OfflineAlgorithm`.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "TransformerPolicy": DTPolicy,
        "MultiInputPolicy": DTPolicy,
    }
    policy: DTPolicy
    _trains_stochastic_policy = True
    # Class defaults for zips saved before Online DT's policy.
    stochastic: bool = False
    target_entropy: float | None = None
    log_temperature: th.Tensor
    temperature_optimizer: th.optim.Optimizer
    _refused_arguments: ClassVar[dict[str, str]] = {
        name: "DT has no critic to pretrain (its prompt is the return-to-go). Use VADT for a critic's value prompt."
        for name in ("critic_steps", "critic_batch_size", "reward_scale", "reward_shift")
    }

    def __init__(
        self,
        policy: str | type[DTPolicy] = "TransformerPolicy",
        dataset: str | minari.MinariDataset | OfflineData | None = None,
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 1e-4,
        batch_size: int = 256,
        context_len: int = 20,
        target_return: float | None = None,
        return_scale: float = 1.0,
        warmup_steps: int = 10_000,
        max_grad_norm: float = 0.25,
        bf16: bool | Literal["auto"] = False,
        compile: bool | Literal["auto"] = False,
        segment_anchor: Literal["start", "end", "mixed"] = "start",
        stochastic: bool = False,
        target_entropy: float | None = None,
        init_temperature: float = 0.1,
        temperature_learning_rate: float = 1e-4,
        download: bool = False,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        if target_return is not None:
            check_finite("target_return", target_return)
        check_positive("return_scale", return_scale)
        if not isinstance(stochastic, (bool, np.bool_)):
            raise ValueError(f"stochastic must be True or False, got {stochastic!r}")
        if target_entropy is not None:
            check_finite("target_entropy", target_entropy)
        check_positive("init_temperature", init_temperature)
        check_positive("temperature_learning_rate", temperature_learning_rate)
        self.stochastic, self.init_temperature = stochastic, init_temperature
        self.target_entropy, self.temperature_learning_rate = target_entropy, temperature_learning_rate
        self.target_return = target_return
        self.return_scale = return_scale
        self._returns_to_go: np.ndarray | None = None
        self._warned_no_rewards = False
        super().__init__(
            policy, dataset, env, learning_rate, batch_size, context_len, warmup_steps=warmup_steps,
            max_grad_norm=max_grad_norm, bf16=bf16, compile=compile,
            critic_steps=0, segment_anchor=segment_anchor, download=download,
            tensorboard_log=tensorboard_log, policy_kwargs=policy_kwargs, verbose=verbose, seed=seed, device=device,
            _init_setup_model=False,
        )  # fmt: skip
        if self.target_return is None and self.data is not None:
            self.target_return = float(self.data.episode_returns().max())
        if _init_setup_model:
            self._setup_model()

    def _policy_kwargs(self) -> dict[str, Any]:
        target = 0.0 if self.target_return is None else float(self.target_return)
        kwargs = {**super()._policy_kwargs(), "target_return": target, "return_scale": self.return_scale}
        return {**kwargs, "stochastic": True} if self.stochastic else kwargs

    def _setup_model(self) -> None:
        super()._setup_model()
        if self.stochastic:
            if self.target_entropy is None:
                self.target_entropy = -float(self.policy.action_dim)
            # The entropy bonus's temperature, learned on its own (SAC's ent_coef, Online DT's temperature).
            log_temperature = float(np.log(self.init_temperature))
            self.log_temperature = th.tensor(log_temperature, device=self.device, requires_grad=True)
            self.temperature_optimizer = th.optim.Adam([self.log_temperature], lr=self.temperature_learning_rate)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        if self.stochastic:
            return [*state_dicts, "temperature_optimizer"], [*variables, "log_temperature"]
        return state_dicts, variables

    def _actor_objective(self, batch: Any) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        if not self.stochastic:
            return super()._actor_objective(batch)
        transformer = self.policy.transformer
        with th.autocast(device_type=self.device.type, dtype=th.bfloat16, enabled=self.bf16_enabled):
            mean, log_std = transformer.distribution(batch.prompts, batch.states, batch.actions, batch.timesteps)
        nll, entropy = squashed_gaussian_terms(mean.float(), log_std.float(), batch.actions, batch.masks)
        temperature = self.log_temperature.exp()
        # The dual step of Online DT: the temperature rises while the entropy is below its target, falls above it.
        assert self.target_entropy is not None
        self.temperature_optimizer.zero_grad(set_to_none=True)
        (temperature * (entropy.detach() - self.target_entropy)).backward()
        self.temperature_optimizer.step()
        logs = {"nll": nll.detach(), "entropy": entropy.detach(), "temperature": temperature.detach()}
        return nll - temperature.detach() * entropy, logs

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_returns_to_go", "_warned_no_rewards"]

    def set_dataset(self, dataset: str | minari.MinariDataset | OfflineData, download: bool = False) -> None:
        super().set_dataset(dataset, download)
        self._returns_to_go = None

    def _relabel(self, rows: np.ndarray, states: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        if self._returns_to_go is None:
            data = self._require_data()
            self._returns_to_go = returns_to_go(data.rewards, data.episode_starts)
        rtg = th.as_tensor(self._returns_to_go[rows], device=states.device)
        prompts = self.policy.high_level.relabel(states, actions, returns_to_go=rtg)
        return prompts, th.ones(len(states), device=states.device)

    def _relabel_online(self, data: OfflineData, states: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        # Online episodes are labeled with their own returns-to-go (hindsight, as the Online Decision Transformer).
        rtg = th.as_tensor(returns_to_go(data.rewards, data.episode_starts), device=states.device)
        prompts = self.policy.high_level.relabel(states, actions, returns_to_go=rtg)
        return prompts, th.ones(len(states), device=states.device)

    def predict(  # type: ignore[override]  # the state is a TransformerContext, not SB3's tuple of arrays
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: TransformerContext | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        rewards: np.ndarray | None = None,
    ) -> tuple[np.ndarray, TransformerContext]:
        """
        Act as :meth:`HierarchicalTransformerPolicy.predict`, with the return-to-go decremented by ``rewards``.

        :param observation: the input observation(s)
        :param state: the context returned by the previous call (None at the start)
        :param episode_start: per env, whether ``observation`` starts a new episode
        :param deterministic: ``tanh(mean)``; False samples a ``stochastic`` DT (SB3's default, as for PPO) and
            changes nothing for a deterministic one
        :param rewards: per env, the reward received since the previous call (the last ``env.step``'s reward)
        :return: the actions and the new context
        """
        if rewards is None and state is not None and not self._warned_no_rewards:
            self._warned_no_rewards = True
            warnings.warn(
                "DT.predict() got no rewards, so its return-to-go prompt is not decremented. Pass rewards=... or "
                "evaluate with sb3_adt.common.evaluation.evaluate_policy, which feeds them.",
                stacklevel=2,
            )
        return self.policy.predict(observation, state, episode_start, deterministic, rewards=rewards)
