"""The hierarchical transformer policy: a high-level prompt source and the low-level causal transformer."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_adt.common.datasets import is_goal_space, state_space_dim
from sb3_adt.common.optim import make_optimizer
from sb3_adt.common.prompts import HighLevelPolicy
from sb3_adt.common.transformer import CausalTransformer
from sb3_adt.common.validation import check_range


class TransformerContext(NamedTuple):
    """
    The context window carried between ``predict`` calls in ``state``, batched by env (like RecurrentPPO's LSTM
    state). Row ``i`` holds ``lengths[i]`` valid timesteps, left-aligned; ``steps`` counts the episode's steps.
    """

    states: np.ndarray  # (n_envs, K, state_dim)
    prompts: np.ndarray  # (n_envs, K, prompt_dim)
    actions: np.ndarray  # (n_envs, K, action_dim), scaled to [-1, 1]
    timesteps: np.ndarray  # (n_envs, K)
    lengths: np.ndarray  # (n_envs,)
    steps: np.ndarray  # (n_envs,)


class HierarchicalTransformerPolicy(BasePolicy):
    """
    ADT's policy: ``p_t = pi_h(s_t)`` from :meth:`make_high_level`, then ``a_t = pi_l(. | context, [p_t ; s_t])``
    from the causal transformer. States are normalized here, with the dataset statistics stored as buffers, for
    the critic and the transformer alike.

    :param observation_space: observation space (Box, or a goal Dict whose state is ``[observation ; desired_goal]``)
    :param action_space: Box action space
    :param lr_schedule: learning rate schedule of the transformer (the warm-up is applied by the algorithm)
    :param d_model: transformer embedding dimension
    :param n_layers: transformer blocks
    :param n_heads: attention heads
    :param context_len: K, the timesteps of context
    :param max_timestep: size of the timestep embedding
    :param dropout: transformer dropout
    :param tokens_per_step: 2 (``[prompt ; state]``, action; the paper) or 3 (prompt, state, action)
    :param weight_decay: AdamW weight decay of the transformer
    :param critic_kwargs: arguments of the embedded critic
    :param optimizer_class: optimizer of the transformer
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        d_model: int = 128,
        n_layers: int = 3,
        n_heads: int = 1,
        context_len: int = 20,
        max_timestep: int = 1000,
        dropout: float = 0.1,
        tokens_per_step: int = 2,
        weight_decay: float = 1e-4,
        critic_kwargs: dict[str, Any] | None = None,
        optimizer_class: type[th.optim.Optimizer] = th.optim.AdamW,
    ) -> None:
        check_range("weight_decay", weight_decay, 0.0)
        super().__init__(observation_space, action_space, squash_output=True)
        self.state_dim = state_space_dim(observation_space)
        self.action_dim = int(np.prod(action_space.shape))
        self.context_len = context_len
        self.register_buffer("state_mean", th.zeros(self.state_dim))
        self.register_buffer("state_std", th.ones(self.state_dim))
        self.critic = self.make_critic(**(critic_kwargs or {}))
        self.high_level = self.make_high_level()
        self.transformer = CausalTransformer(
            state_dim=self.state_dim,
            prompt_dim=self.high_level.prompt_dim,
            action_dim=self.action_dim,
            d_model=d_model,
            n_layers=n_layers,
            n_heads=n_heads,
            context_len=context_len,
            max_timestep=max_timestep,
            dropout=dropout,
            tokens_per_step=tokens_per_step,
        )
        self._arch = dict(
            d_model=d_model, n_layers=n_layers, n_heads=n_heads, context_len=context_len, max_timestep=max_timestep,
            dropout=dropout, tokens_per_step=tokens_per_step, weight_decay=weight_decay, critic_kwargs=critic_kwargs,
        )  # fmt: skip
        self.optimizer = make_optimizer(
            optimizer_class, self.transformer.parameters(), lr=lr_schedule(1), weight_decay=weight_decay
        )

    def make_critic(self, **critic_kwargs: Any) -> nn.Module | None:
        """The embedded critic (None for a critic-free policy such as DT's)."""
        return None

    def make_high_level(self) -> HighLevelPolicy:
        """The prompt source pi_h."""
        raise NotImplementedError

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(self._arch)
        return data

    def set_state_normalization(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.state_mean.copy_(th.as_tensor(mean))
        self.state_std.copy_(th.as_tensor(std))

    def normalize(self, states: th.Tensor) -> th.Tensor:
        return (states - self.state_mean) / self.state_std

    def observation_prompt(self, obs: PyTorchObs, states: th.Tensor) -> th.Tensor:
        """
        Prompt p_t at prediction for a batch of observations; ``states`` is their normalized flat state. A high-level
        policy that needs more of the observation than the state (G-ADT's goal-space subgoal needs the achieved
        goal) overrides this.
        """
        return self.high_level(states)

    def obs_to_state(self, obs: PyTorchObs) -> th.Tensor:
        """Normalized flat state of a batch of observations."""
        if is_goal_space(self.observation_space):
            state = th.cat([obs["observation"].flatten(1), obs["desired_goal"].flatten(1)], dim=-1)
        else:
            state = obs.flatten(1)
        return self.normalize(state.float())

    def forward(self, obs: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        """Action for a single-step context (no history); sequential control goes through :meth:`predict`."""
        states = self.obs_to_state(obs)[:, None]
        prompts = self.observation_prompt(obs, states[:, 0])[:, None]
        zeros = states.new_zeros(*states.shape[:2], self.action_dim)
        timesteps = th.zeros(states.shape[:2], dtype=th.long, device=states.device)
        return self.transformer(prompts, states, zeros, timesteps)[:, -1]

    def _predict(self, observation: PyTorchObs, deterministic: bool = True) -> th.Tensor:
        return self(observation, deterministic)

    def initial_context(self, n_envs: int) -> TransformerContext:
        k = self.context_len
        return TransformerContext(
            states=np.zeros((n_envs, k, self.state_dim), dtype=np.float32),
            prompts=np.zeros((n_envs, k, self.high_level.prompt_dim), dtype=np.float32),
            actions=np.zeros((n_envs, k, self.action_dim), dtype=np.float32),
            timesteps=np.zeros((n_envs, k), dtype=np.int64),
            lengths=np.zeros(n_envs, dtype=np.int64),
            steps=np.zeros(n_envs, dtype=np.int64),
        )

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
        rewards: np.ndarray | None = None,
    ) -> tuple[np.ndarray, TransformerContext]:
        """
        Act on the current observation given the context window in ``state``.

        :param observation: one observation or a batch from a VecEnv (dicts for goal envs)
        :param state: the context returned by the previous call (None at the start)
        :param episode_start: per env, whether ``observation`` starts a new episode (its context is cleared)
        :param deterministic: unused, the low-level policy is deterministic
        :param rewards: per env, the reward received since the previous call; read only by prompts with
            ``uses_rewards`` (DT's return-to-go, decremented by it), ignored at an episode start; None counts as 0
        :return: the actions and the new context
        """
        if isinstance(observation, tuple) and len(observation) == 2 and isinstance(observation[1], dict):
            raise ValueError(
                "You passed the (observation, info) tuple from env.reset() to predict(); pass only the observation."
            )
        self.set_training_mode(False)
        obs_tensor, vectorized = self.obs_to_tensor(observation)
        with th.no_grad():
            new_state = self.obs_to_state(obs_tensor)
            new_prompt = self.observation_prompt(obs_tensor, new_state)
        n = new_state.shape[0]
        ctx = self.initial_context(n) if state is None else TransformerContext(*(np.array(x) for x in state))
        if ctx.lengths.shape[0] != n:
            raise ValueError(f"The state holds the context of {ctx.lengths.shape[0]} envs but {n} observations came.")
        if episode_start is not None:
            reset = np.asarray(episode_start, dtype=bool).reshape(n)
            ctx.lengths[reset] = 0
            ctx.steps[reset] = 0
        rows = np.arange(n)
        if getattr(self.high_level, "uses_rewards", False):
            # A return-to-go continues from the env's previous prompt, less the reward received since.
            going = ctx.lengths > 0
            received = np.zeros(n, np.float32) if rewards is None else np.asarray(rewards, np.float32).reshape(n)
            prompt = new_prompt.cpu().numpy()
            previous = ctx.prompts[rows, np.maximum(ctx.lengths - 1, 0)]
            prompt[going] = self.high_level.decrement(previous[going], received[going])
            new_prompt = th.as_tensor(prompt)
        full = ctx.lengths == self.context_len
        # A full window drops its oldest timestep.
        for arr in (ctx.states, ctx.prompts, ctx.actions, ctx.timesteps):
            arr[full] = np.roll(arr[full], -1, axis=1)
        pos = np.minimum(ctx.lengths, self.context_len - 1)
        ctx.states[rows, pos] = new_state.cpu().numpy()
        ctx.prompts[rows, pos] = new_prompt.cpu().numpy()
        ctx.actions[rows, pos] = 0.0
        ctx.timesteps[rows, pos] = ctx.steps
        with th.no_grad():
            to = lambda x: th.as_tensor(x, device=self.device)  # noqa: E731
            # Right padding past `pos` cannot reach the token at `pos` through causal attention.
            out = self.transformer(to(ctx.prompts), to(ctx.states), to(ctx.actions), to(ctx.timesteps))
            scaled = out[th.as_tensor(rows), th.as_tensor(pos)].cpu().numpy()
        ctx.actions[rows, pos] = scaled
        lengths = np.minimum(ctx.lengths + 1, self.context_len)
        ctx = ctx._replace(lengths=lengths, steps=ctx.steps + 1)
        actions = self.unscale_action(scaled)
        actions = actions.reshape((-1, *self.action_space.shape))
        if not vectorized:
            actions = actions.squeeze(axis=0)
        return actions, ctx
