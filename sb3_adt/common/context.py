"""``predict``'s state: the context window of every env, and the policy that owns it."""

from __future__ import annotations

import numpy as np
import torch as th


class ContextOwner:
    """The identity of a policy's contexts: ``predict`` accepts only the contexts that its own policy made."""

    __slots__ = ("shapes",)

    def __init__(self, **shapes: int) -> None:
        self.shapes = shapes

    def __repr__(self) -> str:
        return ", ".join(f"{key} {value}" for key, value in self.shapes.items())


class TransformerContext:
    """
    The context window carried between ``predict`` calls in ``state``, batched by env (like RecurrentPPO's LSTM
    state). Row ``i`` holds ``lengths[i]`` valid timesteps, left-aligned and followed by zeros; ``steps`` counts
    the episode's steps.

    A context is immutable: ``predict`` returns a new one and never changes the one it was given, so a caller may
    keep an old context and predict from it again (a copy is the context itself). The window stays on the
    policy's device, as ``window`` (``[prompt ; state ; action]`` per timestep, actions scaled to [-1, 1]) and
    ``window_timesteps``; ``prompts``, ``states``, ``actions`` and ``timesteps`` are numpy copies for reading.

    :param owner: the identity of the policy that made it
    :param window: (n_envs, K, prompt_dim + state_dim + action_dim)
    :param window_timesteps: (n_envs, K) long
    :param lengths: (n_envs,) valid timesteps per env
    :param steps: (n_envs,) steps of the current episode per env
    """

    __slots__ = ("owner", "window", "window_timesteps", "lengths", "steps")

    def __init__(
        self,
        owner: ContextOwner,
        window: th.Tensor,
        window_timesteps: th.Tensor,
        lengths: np.ndarray,
        steps: np.ndarray,
    ) -> None:
        self.owner, self.window, self.window_timesteps = owner, window, window_timesteps
        self.lengths, self.steps = lengths, steps
        for array in (lengths, steps):
            array.flags.writeable = False

    def __copy__(self) -> TransformerContext:
        return self

    def __deepcopy__(self, memo: dict) -> TransformerContext:
        return self

    @property
    def n_envs(self) -> int:
        return len(self.lengths)

    def _read(self, start: int, stop: int) -> np.ndarray:
        return self.window[..., start:stop].cpu().numpy().copy()

    @property
    def prompts(self) -> np.ndarray:
        """(n_envs, K, prompt_dim)"""
        return self._read(0, self.owner.shapes["prompt_dim"])

    @property
    def states(self) -> np.ndarray:
        """(n_envs, K, state_dim), normalized"""
        start = self.owner.shapes["prompt_dim"]
        return self._read(start, start + self.owner.shapes["state_dim"])

    @property
    def actions(self) -> np.ndarray:
        """(n_envs, K, action_dim), scaled to [-1, 1]"""
        return self._read(self.window.shape[-1] - self.owner.shapes["action_dim"], self.window.shape[-1])

    @property
    def timesteps(self) -> np.ndarray:
        """(n_envs, K)"""
        return self.window_timesteps.cpu().numpy().copy()

    def __repr__(self) -> str:
        return f"TransformerContext({self.owner}; lengths={self.lengths.tolist()}, steps={self.steps.tolist()})"
