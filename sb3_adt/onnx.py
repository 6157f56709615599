"""
Deployment without torch: a policy exported by ``model.export_onnx(path)`` run with onnxruntime, behind SB3's
``predict(observation, state, episode_start, deterministic)``, so that ``evaluate_policy``, a control loop or a
VecEnv drive it as they drive the model.

    model.export_onnx("vadt.onnx")
    policy = OnnxPolicy("vadt.onnx")
    action, state = policy.predict(obs, state, episode_start=episode_starts)

onnxruntime comes with the ``onnx`` extra (``pip install "sb3_adt[onnx]"``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_adt.common.export import METADATA_KEY, observation_arrays
from sb3_adt.common.validation import check_finite_observations


@dataclass(frozen=True)
class OnnxContext:
    """
    The context window carried between :meth:`OnnxPolicy.predict` calls, batched by env (numpy, immutable: each
    call returns a new one).

    :param window: (n_envs, K, prompt_dim + state_dim + action_dim)
    :param window_timesteps: (n_envs, K)
    :param lengths: (n_envs,) valid timesteps per env
    :param steps: (n_envs,) steps of the current episode per env
    """

    window: np.ndarray
    window_timesteps: np.ndarray
    lengths: np.ndarray
    steps: np.ndarray

    @property
    def n_envs(self) -> int:
        return len(self.lengths)


class OnnxPolicy:
    """
    An exported V-ADT, G-ADT, DT, IQL or HIQL policy run by onnxruntime, with the model's ``predict`` contract: the
    same actions (to float rounding) for the same observations, states and episode starts.

    :param path: the ``.onnx`` file written by ``export_onnx``
    :param providers: onnxruntime execution providers (default: CPU)
    :param threads: intra-op threads of the session (1: steadiest on a busy machine, and the fastest at these sizes)
    """

    def __init__(self, path: str | os.PathLike, providers: list[str] | None = None, threads: int = 1) -> None:
        try:
            import onnxruntime as ort
        except ImportError as error:
            raise ImportError(
                'OnnxPolicy needs onnxruntime: pip install "sb3_adt[onnx]" (or onnxruntime). The export itself '
                "(model.export_onnx) needs only the onnx package."
            ) from error
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(os.fspath(path), options, providers=providers or ["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        if METADATA_KEY not in meta:
            raise ValueError(f"{path} was not written by sb3_adt's export_onnx (it has no '{METADATA_KEY}' metadata).")
        self.metadata: dict[str, Any] = json.loads(meta[METADATA_KEY])
        self.observation_keys: list[str] = self.metadata["observation_keys"]
        self.context_len: int = self.metadata["context_len"]
        self.uses_rewards: bool = self.metadata["uses_rewards"]
        self._inputs = {i.name for i in self.session.get_inputs()}

    def initial_context(self, n_envs: int) -> OnnxContext:
        """The empty context of ``n_envs`` envs (what ``predict`` starts from when given ``state=None``)."""
        k, width = self.context_len, self.metadata["window_width"]
        return OnnxContext(np.zeros((n_envs, k, width), np.float32), np.zeros((n_envs, k), np.int64),
                           np.zeros(n_envs, np.int64), np.zeros(n_envs, np.int64))  # fmt: skip

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: OnnxContext | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
        rewards: np.ndarray | None = None,
    ) -> tuple[np.ndarray, OnnxContext]:
        """
        Act on the current observation given the context in ``state``, as the model's ``predict`` does.

        :param observation: one observation or a batch from a VecEnv (dicts for goal envs); a NaN or inf in it is
            refused with an error naming the env, as by the model's ``predict``
        :param state: the context returned by the previous call (None at the start)
        :param episode_start: per env, whether ``observation`` starts a new episode (its context is cleared)
        :param deterministic: unused, the policy is deterministic
        :param rewards: per env, the reward received since the previous call (read by DT's return-to-go only)
        :return: the actions and the new context
        """
        arrays = observation_arrays(observation, self.observation_keys)
        first_shape = self.metadata["observation_shapes"][self.observation_keys[0]]
        vectorized = arrays[0].ndim > len(first_shape)
        if not vectorized:
            arrays = [a[None] for a in arrays]
        n = len(arrays[0])
        # As the model's predict: a NaN kept in the context would make every later action of its env NaN.
        check_finite_observations(dict(zip(self.observation_keys, arrays, strict=True)), n)
        ctx = self.initial_context(n) if state is None else state
        if ctx.n_envs != n:
            raise ValueError(f"The state holds {ctx.n_envs} envs but {n} observations came: pass the state of this "
                             "VecEnv, or state=None to start.")  # fmt: skip
        lengths, steps = ctx.lengths.copy(), ctx.steps.copy()
        if episode_start is not None:
            reset = np.asarray(episode_start, dtype=bool).reshape(n)
            lengths[reset], steps[reset] = 0, 0
        received = np.zeros(n, np.float32) if rewards is None else np.asarray(rewards, np.float32).reshape(n)
        feed = {"window": ctx.window, "window_timesteps": ctx.window_timesteps, "lengths": lengths, "steps": steps,
                "rewards": received, **dict(zip(self.observation_keys, arrays, strict=True))}  # fmt: skip
        actions, window, timesteps = self.session.run(None, {k: v for k, v in feed.items() if k in self._inputs})
        new_ctx = OnnxContext(window, timesteps, np.minimum(lengths + 1, self.context_len), steps + 1)
        return (actions if vectorized else actions[0]), new_ctx
