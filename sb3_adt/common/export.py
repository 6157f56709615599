"""
The inference step of a hierarchical policy as one graph of tensors, and its export to ONNX.

``predict`` does, per call: the high-level prompt of the current observation (DT: the return-to-go decremented by
the reward received), the context window's update, and the transformer's last state token. :class:`InferenceGraph`
is exactly that, with every index computed from tensors, so that it traces into a graph with no Python control
flow; the bookkeeping that stays outside (episode starts reset the lengths, the lengths grow up to K) is a few
integer operations on the caller's side (:class:`sb3_adt.onnx.OnnxPolicy`).
"""

from __future__ import annotations

import json
import os
import warnings
import weakref
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_adt.common.datasets import is_goal_space

#: The key of the ONNX metadata entry that describes the graph's inputs for :class:`~sb3_adt.onnx.OnnxPolicy`.
METADATA_KEY = "sb3_adt"
#: ONNX opset of the export (onnxruntime >= 1.16 runs it).
OPSET = 17


def advance_window(
    window: th.Tensor, window_timesteps: th.Tensor, item: th.Tensor, lengths: th.Tensor, steps: th.Tensor
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """
    The context window with ``item`` appended at each env's next position, computed with tensor indices only (the
    policy's ``_advance`` does the same with host indices): a full window drops its oldest timestep.

    :param window: (n, K, width)
    :param window_timesteps: (n, K) long
    :param item: (n, width)
    :param lengths: (n,) long, the valid timesteps before this one (0 after an episode start)
    :param steps: (n,) long, the episode's timestep of ``item``
    :return: the window, its timesteps, and the position of ``item`` per env
    """
    k = window.shape[1]
    positions = lengths.clamp(max=k - 1)
    full = (lengths == k).long()
    slots = th.arange(k, device=window.device)[None]
    # Slot j takes old slot j (+1 when full), the item at its position, and the zero row (index K + 1) after it.
    index = th.where(slots > positions[:, None], th.full_like(slots, k + 1), slots + full[:, None])
    index = th.where(slots == positions[:, None], th.full_like(slots, k), index)
    rows = th.cat([window, item[:, None], th.zeros_like(item)[:, None]], dim=1)
    new_window = rows.gather(1, index[..., None].expand(-1, -1, rows.shape[-1]))
    times = th.cat([window_timesteps, steps[:, None], th.zeros_like(steps)[:, None]], dim=1)
    return new_window, times.gather(1, index), positions


class InferenceGraph(nn.Module):
    """
    One ``predict`` step of a :class:`~sb3_adt.common.policies.HierarchicalTransformerPolicy` (V-ADT, G-ADT, DT and
    the MLP baselines), in eval mode, as a function of tensors.

    Inputs: ``window`` (n, K, width), ``window_timesteps`` (n, K) long, ``lengths`` and ``steps`` (n,) long (after
    the episode starts are applied), ``rewards`` (n,) (read only by DT's return-to-go), then the observation: one
    tensor, or one per key of a goal dict in the order of :attr:`observation_keys`. Outputs: the action in the
    env's units ``(n, *action_shape)``, the new window and its timesteps.

    :param policy: the policy (its weights are shared, not copied)
    """

    action_low: th.Tensor
    action_high: th.Tensor

    def __init__(self, policy: Any) -> None:
        super().__init__()
        self.policy = policy
        space = policy.observation_space
        self.observation_keys: tuple[str, ...] = tuple(space.spaces) if is_goal_space(space) else ("observation",)
        self.uses_rewards = bool(getattr(policy.high_level, "uses_rewards", False))
        low, high = policy.action_space.low, policy.action_space.high
        self.register_buffer("action_low", th.as_tensor(low, dtype=th.float32).flatten())
        self.register_buffer("action_high", th.as_tensor(high, dtype=th.float32).flatten())

    def forward(
        self,
        window: th.Tensor,
        window_timesteps: th.Tensor,
        lengths: th.Tensor,
        steps: th.Tensor,
        rewards: th.Tensor,
        *observation: th.Tensor,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        policy = self.policy
        n = window.shape[0]
        obs: Any = dict(zip(self.observation_keys, observation, strict=True))
        if not is_goal_space(policy.observation_space):
            obs = obs["observation"]
        p, s = policy.high_level.prompt_dim, policy.state_dim
        state = policy.obs_to_state(obs)
        prompt = policy.observation_prompt(obs, state)
        if self.uses_rewards:
            # A return-to-go continues from the env's previous prompt, less the reward received since.
            last = (lengths - 1).clamp(min=0)[:, None, None].expand(-1, 1, p)
            previous = window[..., :p].gather(1, last)[:, 0]
            prompt = th.where((lengths > 0)[:, None], policy.high_level.decrement(previous, rewards), prompt)
        item = th.cat([prompt, state, state.new_zeros(n, policy.action_dim)], dim=-1)
        new_window, times, positions = advance_window(window, window_timesteps, item, lengths, steps)
        scaled = policy.transformer.predict_at(
            new_window[..., :p], new_window[..., p : p + s], new_window[..., p + s :], times, positions
        )
        at = (th.arange(window.shape[1], device=window.device)[None] == positions[:, None])[..., None]
        new_window = th.cat([new_window[..., : p + s], th.where(at, scaled[:, None], new_window[..., p + s :])], -1)
        action = self.action_low + 0.5 * (scaled + 1.0) * (self.action_high - self.action_low)
        return action.reshape(n, *policy.action_space.shape), new_window, times


#: Per policy, the traced inference steps by (number of envs, device, the high level's settings).
_TRACED: weakref.WeakKeyDictionary[Any, dict[tuple, Any]] = weakref.WeakKeyDictionary()


def _trace_key(policy: Any, n_envs: int, device: th.device) -> tuple:
    # A trace holds the Python numbers it saw (a prompt scale, DT's return scale) as constants: a new value is a
    # new trace. Tensors (weights, normalization, DT's target return) are the policy's own, read at every call.
    settings = tuple(
        sorted((k, v) for k, v in vars(policy.high_level).items() if isinstance(v, (bool, int, float, str)))
    )
    return n_envs, str(device), settings


def traced_step(
    policy: Any, inputs: tuple[th.Tensor, ...], expected: tuple[th.Tensor, ...] | None = None
) -> Callable[..., tuple[th.Tensor, th.Tensor, th.Tensor]] | None:
    """
    The policy's :class:`InferenceGraph` under ``torch.jit.trace`` for these inputs' number of envs, traced once
    and cached; None when it is not available for them.

    A new trace is kept only if it gives bit for bit the ``expected`` outputs (the eager path's on the same
    inputs), so that ``predict`` acts the same with or without it.

    :param policy: the policy, in eval mode
    :param inputs: the graph's inputs (see :class:`InferenceGraph`)
    :param expected: the eager outputs (action, window, timesteps) on ``inputs``; needed to trace
    """
    cache = _TRACED.setdefault(policy, {})
    key = _trace_key(policy, inputs[0].shape[0], inputs[0].device)
    if key in cache or expected is None:
        return cache.get(key)
    with th.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", th.jit.TracerWarning)
        # torch (2.13) calls torch.jit.trace deprecated; tracing is this package's choice, kept only where it acts
        # exactly as the eager step, so the notice would only puzzle a user's evaluate_policy loop.
        warnings.filterwarnings("ignore", r"`torch\.jit\.trace", DeprecationWarning)
        try:
            step = th.jit.trace(InferenceGraph(policy), inputs, check_trace=False)
            outputs = step(*inputs)
        except RuntimeError:
            cache[key] = None
            return None
    same = all(a.dtype == b.dtype and th.equal(a, b) for a, b in zip(outputs, expected, strict=True))
    cache[key] = step if same else None
    return cache[key]


def example_inputs(policy: Any, n_envs: int = 2) -> tuple[th.Tensor, ...]:
    """Inputs of :class:`InferenceGraph` for ``n_envs`` envs: an empty context and zero observations."""
    k = policy.context_len
    width = policy.high_level.prompt_dim + policy.state_dim + policy.action_dim
    space = policy.observation_space
    parts = list(space.spaces.values()) if is_goal_space(space) else [space]
    observation = [th.zeros((n_envs, *tuple(part.shape or ())), dtype=th.float32) for part in parts]
    return (th.zeros((n_envs, k, width)), th.zeros((n_envs, k), dtype=th.long), th.zeros(n_envs, dtype=th.long),
            th.zeros(n_envs, dtype=th.long), th.zeros(n_envs), *observation)  # fmt: skip


def export_onnx(policy: Any, path: str | os.PathLike, opset: int = OPSET) -> str:
    """
    Write the policy's inference step (:class:`InferenceGraph`) as an ONNX file with the metadata that
    :class:`sb3_adt.onnx.OnnxPolicy` needs to carry the context between calls. The batch dimension (the number of
    envs) is dynamic.

    :param policy: a :class:`~sb3_adt.common.policies.HierarchicalTransformerPolicy`
    :param path: the ``.onnx`` file to write (written to a temporary name, then renamed)
    :param opset: ONNX opset version
    :return: the path written
    """
    try:
        import onnx
    except ImportError as error:
        raise ImportError('The ONNX export needs the onnx package: pip install "sb3_adt[onnx]" (or onnx).') from error
    space = policy.observation_space
    if isinstance(space, spaces.Dict) and not is_goal_space(space):
        raise ValueError(f"Only Box and goal dict observations export to ONNX, got {space}.")
    graph = InferenceGraph(policy)
    was_training = policy.training
    policy.set_training_mode(False)
    inputs = example_inputs(policy)
    names = ["window", "window_timesteps", "lengths", "steps", "rewards", *graph.observation_keys]
    outputs = ["action", "new_window", "new_window_timesteps"]
    path = os.fspath(path)
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with th.no_grad(), warnings.catch_warnings():
            # The TorchScript-based exporter: it needs no onnxscript, and this graph has no control flow to lose.
            warnings.simplefilter("ignore", DeprecationWarning)
            # Unpacking (n, T, d) shapes and fixed head splits: no shape in this graph depends on a value.
            warnings.simplefilter("ignore", th.jit.TracerWarning)
            th.onnx.export(
                graph, inputs, tmp, input_names=names, output_names=outputs, opset_version=opset, dynamo=False,
                dynamic_axes={name: {0: "n_envs"} for name in names + outputs},
            )  # fmt: skip
        model = onnx.load(tmp)
        metadata = {
            "format": 1,
            "observation_keys": list(graph.observation_keys),
            "observation_shapes": {
                k: list(x.shape[1:]) for k, x in zip(graph.observation_keys, inputs[5:], strict=True)
            },
            "action_shape": list(policy.action_space.shape),
            "context_len": int(policy.context_len),
            "window_width": int(inputs[0].shape[-1]),
            "uses_rewards": graph.uses_rewards,
            "policy": type(policy).__name__,
        }
        onnx.helper.set_model_props(model, {METADATA_KEY: json.dumps(metadata)})
        onnx.save(model, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
        policy.set_training_mode(was_training)
    return path


def observation_arrays(observation: Any, keys: tuple[str, ...] | list[str]) -> list[np.ndarray]:
    """The observation (one array, or a goal dict) as float32 arrays in the graph's input order."""
    if isinstance(observation, dict):
        return [np.asarray(observation[k], dtype=np.float32) for k in keys]
    return [np.asarray(observation, dtype=np.float32)]
