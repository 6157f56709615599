"""
The hierarchical transformer policy: a high-level prompt source and the low-level causal transformer.

``predict``'s state, the context window of each env, is :class:`~sb3_adt.common.context.TransformerContext`.
"""

from __future__ import annotations

import warnings
from typing import Any, Protocol, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_adt.common import export
from sb3_adt.common.context import ContextOwner, TransformerContext
from sb3_adt.common.datasets import STATE_KEYS, check_state_keys, is_goal_space, state_space_dim
from sb3_adt.common.optim import make_optimizer
from sb3_adt.common.prompts import HighLevelPolicy
from sb3_adt.common.transformer import CausalTransformer
from sb3_adt.common.validation import check_finite_observations, check_range
from sb3_adt.common.wrappers import flatten_goal_part


class _RewardPrompt(Protocol):
    """A high-level policy with ``uses_rewards``: its next prompt is the previous one less the rewards received."""

    def decrement(self, previous: th.Tensor, rewards: th.Tensor) -> th.Tensor: ...


class HierarchicalTransformerPolicy(BasePolicy):
    """
    ADT's policy: ``p_t = pi_h(s_t)`` from :meth:`make_high_level`, then ``a_t = pi_l(. | context, [p_t ; s_t])``
    from the causal transformer. States are normalized here, with the dataset statistics stored as buffers, for
    the critic and the transformer alike.

    The state of a goal dict observation is the concatenation of its ``state_keys`` parts. The default,
    ``[observation ; achieved_goal ; desired_goal]``, drops nothing the env gives: PointMaze repeats its x, y in
    ``achieved_goal``, but AntMaze's ``observation`` lacks the ant's x, y, which only ``achieved_goal`` has.

    :param observation_space: observation space (Box, or a goal Dict)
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
    :param state_keys: the goal dict parts that make the state, in this order (ignored for Box observations);
        default ``STATE_KEYS``
    :param context_actions: whether the action tokens carry the past actions (see
        :class:`~sb3_adt.common.transformer.CausalTransformer`)
    :param embedding_norm: LayerNorm on the token embeddings (see
        :class:`~sb3_adt.common.transformer.CausalTransformer`)
    :param timestep_embedding: whether the tokens add a learned timestep embedding (see
        :class:`~sb3_adt.common.transformer.CausalTransformer`)
    :param stochastic: a tanh-squashed Gaussian low level (see :class:`~sb3_adt.common.transformer.CausalTransformer`):
        only DT trains one (``DT(stochastic=True)``, Online DT's policy)
    """

    #: Run ``predict``'s full-window steps as a traced graph (same actions, faster); False: always eager.
    traced_predict: bool = True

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
        state_keys: tuple[str, ...] | list[str] | None = None,
        embedding_norm: bool = True,
        context_actions: bool = True,
        timestep_embedding: bool = True,
        stochastic: bool = False,
    ) -> None:
        check_range("weight_decay", weight_decay, 0.0)
        super().__init__(observation_space, action_space, squash_output=True)
        self.state_keys = check_state_keys(self.default_state_keys if state_keys is None else state_keys)
        self.state_dim = state_space_dim(observation_space, self.state_keys)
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
            embedding_norm=embedding_norm,
            context_actions=context_actions,
            timestep_embedding=timestep_embedding,
            stochastic=stochastic,
        )
        self._arch: dict[str, Any] = dict(
            d_model=d_model, n_layers=n_layers, n_heads=n_heads, context_len=context_len, max_timestep=max_timestep,
            dropout=dropout, tokens_per_step=tokens_per_step, weight_decay=weight_decay, critic_kwargs=critic_kwargs,
            state_keys=self.state_keys, embedding_norm=embedding_norm, optimizer_class=optimizer_class,
            context_actions=context_actions, timestep_embedding=timestep_embedding, stochastic=stochastic,
        )  # fmt: skip
        self.optimizer = make_optimizer(
            optimizer_class, self.transformer.parameters(), lr=lr_schedule(1), weight_decay=weight_decay
        )

    #: The state of goal dict observations when ``state_keys`` is not given.
    default_state_keys: tuple[str, ...] = STATE_KEYS
    # Buffers registered in __init__ (nn.Module's __getattr__ types them as ``Tensor | Module``).
    state_mean: th.Tensor
    state_std: th.Tensor

    def make_critic(self, **critic_kwargs: Any) -> nn.Module | None:
        """The embedded critic (None for a critic-free policy such as DT's)."""
        return None

    def make_high_level(self) -> HighLevelPolicy:
        """The prompt source pi_h."""
        raise NotImplementedError

    def _get_constructor_parameters(self) -> dict[str, Any]:
        """
        The arguments that rebuild this policy, for ``policy.save`` and ``Policy.load``: the spaces, the
        architecture, and a dummy learning rate schedule (a loaded policy acts; its algorithm sets the rate).
        """
        return dict(
            observation_space=self.observation_space,
            action_space=self.action_space,
            lr_schedule=self._dummy_schedule,
            **self._arch,
        )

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
            obs_dict = cast(dict[str, th.Tensor], obs)
            state = th.cat([obs_dict[key].flatten(1) for key in self.state_keys], dim=-1)
        else:
            state = cast(th.Tensor, obs).flatten(1)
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

    @property
    def context_owner(self) -> ContextOwner:
        """The identity that this policy's contexts carry (made on first use, so a copied policy gets its own)."""
        owner = self.__dict__.get("_context_owner")
        if owner is None:
            owner = self._context_owner = ContextOwner(
                state_dim=self.state_dim,
                prompt_dim=self.high_level.prompt_dim,
                action_dim=self.action_dim,
                context_len=self.context_len,
            )
        return owner

    def initial_context(self, n_envs: int) -> TransformerContext:
        """The empty context of ``n_envs`` envs, the state that ``predict`` starts from when given ``state=None``."""
        k, width = self.context_len, self.high_level.prompt_dim + self.state_dim + self.action_dim
        device = self.device
        return TransformerContext(
            self.context_owner,
            th.zeros((n_envs, k, width), device=device),
            th.zeros((n_envs, k), dtype=th.long, device=device),
            lengths=np.zeros(n_envs, dtype=np.int64),
            steps=np.zeros(n_envs, dtype=np.int64),
        )

    def _observation_batch(
        self, observation: np.ndarray | dict[str, np.ndarray], device: th.device
    ) -> tuple[PyTorchObs, int, bool]:
        """
        The observations as float tensors on ``device`` with a batch dimension, after checking them against the
        observation space (whose errors say what was expected); also the number of envs and whether a batch came.
        """
        space = self.observation_space
        obs: PyTorchObs
        if isinstance(space, spaces.Dict):
            if not isinstance(observation, dict):
                raise ValueError(
                    f"predict() got a {type(observation).__name__} observation, but the observation space is a dict "
                    f"with keys {list(space.spaces)}: pass a dict of arrays (one observation or a batch)."
                )
            if set(observation) != set(space.spaces):
                raise ValueError(
                    f"predict() got an observation dict with keys {sorted(observation)}, but the observation space "
                    f"has keys {sorted(space.spaces)}."
                )
            # A nested dict (Kitchen's raw goals) is flattened as FlattenGoalDict and its dataset flattened it.
            arrays = {key: flatten_goal_part(value, int(np.prod(space[key].shape or ())), f"observation[{key!r}]")
                      if isinstance(value := observation[key], dict) else np.asarray(value, dtype=np.float32)
                      for key in space.spaces}  # fmt: skip
            batched = {key: self._batch_dims(arrays[key], space[key], f"observation[{key!r}]") for key in arrays}
            if len(set(batched.values())) > 1:
                shapes = ", ".join(f"{key} {array.shape}" for key, array in arrays.items())
                raise ValueError(
                    f"predict() got observation entries for different numbers of envs ({shapes}): every key must "
                    "hold one observation, or a batch of the same n_envs."
                )
            n = next(iter(batched.values()))
            check_finite_observations(arrays, n or 1)
            obs = {key: th.as_tensor(array, device=device).reshape(n or 1, *cast(tuple[int, ...], space[key].shape))
                   for key, array in arrays.items()}  # fmt: skip
        else:
            if isinstance(observation, dict):
                raise ValueError(f"predict() got a dict observation, but the observation space is {space}.")
            array = np.asarray(observation, dtype=np.float32)
            n = self._batch_dims(array, space, "the observation")
            check_finite_observations({"": array}, n or 1)
            obs = th.as_tensor(array, device=device).reshape(n or 1, *cast(tuple[int, ...], space.shape))
        return obs, n or 1, n is not None

    @staticmethod
    def _batch_dims(array: np.ndarray, space: spaces.Space, name: str) -> int | None:
        """The batch size of an observation array (None for a single observation); an error for a wrong shape."""
        shape = cast(tuple[int, ...], space.shape)
        if array.shape == shape:
            return None
        if array.ndim == len(shape) + 1 and array.shape[1:] == shape:
            return array.shape[0]
        dims = ", ".join(map(str, shape))
        raise ValueError(
            f"predict() got {name} of shape {array.shape}, but the observation space is {space}: pass one "
            f"observation of shape {space.shape} or a batch of shape (n_envs, {dims})."
        )

    def _check_context(self, state: Any, n_envs: int, device: th.device) -> TransformerContext:
        """``state`` as a context of this policy for ``n_envs`` envs (a new one for None), or an error that says why."""
        if state is None:
            return self.initial_context(n_envs)
        fix = "pass state=None at the start of an episode, then the state that this model's predict() returned."
        if not isinstance(state, TransformerContext):
            raise ValueError(f"predict() got a state of type {type(state).__name__}, not a TransformerContext: {fix}")
        owner = self.context_owner
        if state.owner is not owner:
            other = "with the same shapes" if state.owner.shapes == owner.shapes else f"({state.owner})"
            raise ValueError(f"predict() got the context of another model {other}, not of this one ({owner}): {fix}")
        if state.n_envs != n_envs:
            raise ValueError(
                f"The state holds the context of {state.n_envs} envs but {n_envs} observations came: {fix}"
            )
        if state.window.device != device:  # the policy was moved since
            state = TransformerContext(owner, state.window.to(device), state.window_timesteps.to(device),
                                       state.lengths.copy(), state.steps.copy())  # fmt: skip
        return state

    @staticmethod
    def _per_env(values: Any, n_envs: int, name: str, dtype: type) -> np.ndarray:
        array: np.ndarray = np.asarray(values, dtype=dtype)
        if array.size != n_envs:
            raise ValueError(f"{name} has {array.size} values but {n_envs} observations came: pass one per env.")
        return array.reshape(n_envs)

    def _advance(
        self, ctx: TransformerContext, item: th.Tensor, lengths: np.ndarray, steps: np.ndarray
    ) -> tuple[th.Tensor, th.Tensor, np.ndarray]:
        """
        New window tensors with ``item`` (n, width) appended at each env's next position; the caller's stay unchanged.

        :param lengths: per env, the valid timesteps before this one (0 after an episode start)
        :param steps: per env, the episode's timestep of ``item``
        :return: the window, its timesteps, and the position of ``item`` per env
        """
        k, device = self.context_len, ctx.window.device
        positions = np.minimum(lengths, k - 1)
        if (lengths == k).all():
            # The usual case past the first K steps: every window drops its oldest timestep.
            timestep = th.as_tensor(steps, device=device)[:, None]
            window = th.cat([ctx.window[:, 1:], item[:, None]], dim=1)
            return window, th.cat([ctx.window_timesteps[:, 1:], timestep], dim=1), positions
        to = lambda x: th.as_tensor(x, device=device)  # noqa: E731
        window, times, _ = export.advance_window(ctx.window, ctx.window_timesteps, item, to(lengths), to(steps))
        return window, times, positions

    def _warn_stateless_loop(self) -> None:
        """
        Warn once, at the second ``predict`` without a state or an episode start: in a loop such calls give the
        transformer a context of one step, silently.
        """
        if self.__dict__.get("_warned_stateless"):
            return
        if not self.__dict__.get("_stateless_calls"):
            self._stateless_calls = 1
            return
        self._warned_stateless = True
        warnings.warn(
            "predict() got state=None again without episode_start: each such call starts an empty context, so "
            f"the transformer acts with a context of 1 step instead of {self.context_len}. In a loop, pass the "
            "returned state back: `action, state = model.predict(obs, state, episode_start=episode_starts)` "
            "(SB3's evaluate_policy does). Pass episode_start=... to silence this for one-off calls.",
            stacklevel=4,
        )

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: TransformerContext | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
        rewards: np.ndarray | None = None,
    ) -> tuple[np.ndarray, TransformerContext]:
        """
        Act on the current observation given the context window in ``state``.

        The transformer runs under ``th.inference_mode()`` on the context's tensors, which stay on the policy's
        device, through :meth:`CausalTransformer.predict_last
        <sb3_adt.common.transformer.CausalTransformer.predict_last>`: the action equals that of the training
        forward on the same window, up to float rounding.

        :param observation: one observation or a batch from a VecEnv (dicts for goal envs; a nested goal dict, as
            ``FrankaKitchen-v1`` returns, is flattened as :class:`~sb3_adt.common.wrappers.FlattenGoalDict` does).
            A NaN or inf in it is refused with an error naming the env: kept in the context it would make every
            later action of that env NaN.
        :param state: the context returned by the previous call of this model's ``predict`` (None at the start).
            Like RecurrentPPO's LSTM state, it must be passed back: ``action, _ = model.predict(obs)`` in a loop
            acts with a context of one step, which a warning says once per policy.
        :param episode_start: per env, whether ``observation`` starts a new episode (its context is cleared)
        :param deterministic: the action ``tanh(mean)``; False samples a stochastic transformer's policy (DT's
            ``stochastic=True``) from torch's generator, and changes nothing for a deterministic one
        :param rewards: per env, the reward received since the previous call; read only by prompts with
            ``uses_rewards`` (DT's return-to-go, decremented by it), ignored at an episode start; None counts as 0
        :return: the actions and the new context (the given one is never changed)
        """
        if isinstance(observation, tuple) and len(observation) == 2 and isinstance(observation[1], dict):
            raise ValueError(
                "You passed the (observation, info) tuple from env.reset() to predict(); pass only the observation."
            )
        device = self.device  # a walk over the parameters: once per call
        obs, n, vectorized = self._observation_batch(observation, device)
        if state is None and episode_start is None and self.context_len > 1:
            self._warn_stateless_loop()
        ctx = self._check_context(state, n, device)
        lengths, steps = ctx.lengths.copy(), ctx.steps.copy()
        if episode_start is not None:
            reset = self._per_env(episode_start, n, "episode_start", bool)
            lengths[reset] = 0
            steps[reset] = 0
        if self.training or self.transformer.training:  # set_training_mode walks every module: ~0.2 ms
            self.set_training_mode(False)
        # Past the first K steps every window is full, and the same step runs as one traced graph, with the same
        # actions bit for bit (checked when it is traced) and a third less time (BENCHMARKS.md).
        sampling = not deterministic and getattr(self.transformer, "stochastic", False)  # IQL's MLP actor has none
        full = self.traced_predict and not sampling and bool((lengths == self.context_len).all())
        graph_inputs: tuple[th.Tensor, ...] = ()
        if full:
            received = np.zeros(n, np.float32) if rewards is None else self._per_env(rewards, n, "rewards", np.float32)
            keys = list(getattr(self.observation_space, "spaces", {}))
            parts = [obs[k] for k in keys] if isinstance(obs, dict) else [obs]
            to = lambda x: th.as_tensor(x, device=device)  # noqa: E731
            graph_inputs = (ctx.window, ctx.window_timesteps, to(lengths), to(steps), to(received), *parts)
            step = export.traced_step(self, graph_inputs)
            if step is not None:
                with th.inference_mode():
                    action, window, timesteps = step(*graph_inputs)
                    actions = action.cpu().numpy()
                new_ctx = TransformerContext(self.context_owner, window, timesteps, lengths.copy(), steps + 1)
                return (actions if vectorized else actions.squeeze(axis=0)), new_ctx
        p, s = self.high_level.prompt_dim, self.state_dim
        with th.inference_mode():
            new_state = self.obs_to_state(obs)
            new_prompt = self.observation_prompt(obs, new_state)
            going = lengths > 0
            if getattr(self.high_level, "uses_rewards", False) and going.any():
                # A return-to-go continues from the env's previous prompt, less the reward received since.
                received = np.zeros(n) if rewards is None else self._per_env(rewards, n, "rewards", np.float32)
                previous = ctx.window[np.arange(n), np.maximum(lengths - 1, 0), :p]
                prompt_source = cast(_RewardPrompt, self.high_level)
                decremented = prompt_source.decrement(previous, th.as_tensor(received, device=device))
                new_prompt = th.where(th.as_tensor(going, device=device)[:, None], decremented, new_prompt)
            item = th.cat([new_prompt, new_state, new_state.new_zeros(n, self.action_dim)], dim=-1)
            window, timesteps, positions = self._advance(ctx, item, lengths, steps)
            sample = (th.randn(n, self.action_dim, device=device),) if sampling else ()
            scaled = self.transformer.predict_last(
                window[..., :p], window[..., p : p + s], window[..., p + s :], timesteps, positions, *sample
            )
            # The window is this call's own tensor, so writing the action in place leaves the caller's state alone.
            window[np.arange(n), positions, p + s :] = scaled
            scaled_np = scaled.cpu().numpy()
        new_ctx = TransformerContext(self.context_owner, window, timesteps, np.minimum(lengths + 1, self.context_len),
                                     steps + 1)  # fmt: skip
        actions = self.unscale_action(scaled_np).reshape((-1, *cast(tuple[int, ...], self.action_space.shape)))
        if full:
            # Trace the step once for this number of envs, kept only if it reproduces this eager step exactly.
            export.traced_step(self, graph_inputs, (th.as_tensor(actions, device=device), window, timesteps))
        if not vectorized:
            actions = actions.squeeze(axis=0)
        return actions, new_ctx
