"""
A fixed policy's greedy actions at every state of a dataset's episodes, each taken on the episode's own history:
what off-policy evaluation (:class:`sb3_adt.fqe.FQE`) needs of the policy, computed once, in batches.

A transformer policy acts on a context of its last ``K`` steps. At the state of step ``t`` of a dataset episode,
the context here is that episode's steps ``t - K + 1 .. t``: their states, the policy's own prompts of those states
(V-ADT's value, G-ADT's subgoal, DT's return-to-go decremented by the episode's rewards), and the *dataset's*
actions, with ``t``'s own action slot empty, as ``predict`` leaves it. It is the context ``predict`` would have
had if the policy had taken the dataset's actions up to ``t``; when the policy acts otherwise, its own past actions
(and, for DT, its own rewards) would differ. ``context_actions_from="policy"`` puts the policy's own actions at
the episode's earlier states in their place (the context ``predict`` keeps, on the dataset's states), and
``context_len`` shortens the window. A Markov policy (IQL, HIQL: a context of one step) gets exactly the
action of ``predict``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import PyTorchObs

from sb3_adt.common.datasets import GOAL_KEYS, OfflineData, is_goal_space
from sb3_adt.common.policies import HierarchicalTransformerPolicy

#: Windows acted on at once: bounds the memory of a large dataset.
CHUNK_WINDOWS = 2048


@dataclass
class EpisodeActions:
    """
    The policy's actions, scaled to [-1, 1] as the policy outputs them.

    :param next_actions: at each row's next state (the state after ``actions[i]``), (N, action_dim)
    :param initial_actions: at each episode's first state, (E, action_dim)
    """

    next_actions: np.ndarray
    initial_actions: np.ndarray


def _extended_layout(data: OfflineData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    The episodes with their final observation: episode ``e`` of ``T`` steps holds ``T + 1`` states at the extended
    rows ``starts[e] + e .. starts[e] + e + T``.

    :return: the extended row of each dataset row's state, the extended row of each episode's final state, and the
        episode step of every extended row
    """
    of_row = np.arange(data.n_steps) + data.step_episode
    final = data.episode_starts + data.episode_lengths + np.arange(data.n_episodes)
    steps = np.empty(data.n_steps + data.n_episodes, dtype=np.int64)
    steps[of_row] = data.timesteps
    steps[final] = data.episode_lengths
    return of_row, final, steps


def _extend(rows: np.ndarray, last: np.ndarray, of_row: np.ndarray, final: np.ndarray) -> np.ndarray:
    """Row values ``rows`` (N, ...) and each episode's final value ``last`` (E, ...) in the extended layout."""
    out = np.empty((len(rows) + len(last), *rows.shape[1:]), dtype=rows.dtype)
    out[of_row] = rows
    out[final] = last
    return out


def _observations(data: OfflineData, of_row: np.ndarray, final: np.ndarray) -> np.ndarray | dict[str, np.ndarray]:
    """The raw observations of the extended layout (a dict of the goal parts for goal data)."""
    last_rows = data.episode_starts + data.episode_lengths - 1
    if is_goal_space(data.observation_space):
        return {key: _extend(data.parts[key], data.next_parts[key][last_rows], of_row, final) for key in GOAL_KEYS}
    return _extend(data.states, data.next_states[last_rows], of_row, final)


def _rewards_before(data: OfflineData, of_row: np.ndarray, final: np.ndarray) -> np.ndarray:
    """The rewards an episode received before each extended row (0 at its first state), (N + E,)."""
    rewards = data.rewards.astype(np.float64)
    totals = np.add.reduceat(rewards, data.episode_starts)
    within = np.cumsum(rewards) - rewards
    within -= within[data.episode_starts][data.step_episode]
    return _extend(within, totals, of_row, final).astype(np.float32)


#: Where the past actions of a transformer's context come from (:func:`policy_actions`).
CONTEXT_ACTIONS_FROM = ("dataset", "policy")


def policy_actions(
    policy: HierarchicalTransformerPolicy,
    data: OfflineData,
    chunk_windows: int = CHUNK_WINDOWS,
    context_actions_from: str = "dataset",
    context_len: int | None = None,
) -> EpisodeActions:
    """
    The greedy actions of ``policy`` at every next state of ``data`` and at each episode's first state, each
    taken on the episode's own history (see the module's docstring for what this context approximates).

    :param policy: the policy of a VADT, GADT, DT, IQL or HIQL model (its spaces must be those of ``data``)
    :param data: the dataset
    :param chunk_windows: context windows acted on at once
    :param context_actions_from: the past actions of the context: ``"dataset"`` the episode's own actions (one
        batched pass), or ``"policy"`` the policy's own actions at the episode's earlier states, each taken on the
        same kind of context (one pass per episode step)
    :param context_len: the steps of the context (at most the policy's ``context_len``; None: the policy's). 1 acts
        on the current state, its prompt and its clock alone
    :return: the actions, scaled to [-1, 1]
    """
    if context_actions_from not in CONTEXT_ACTIONS_FROM:
        raise ValueError(
            f"context_actions_from must be one of {CONTEXT_ACTIONS_FROM}, got {context_actions_from!r}: 'dataset' "
            "puts the episode's own actions in the context, 'policy' the policy's actions at its earlier states."
        )
    if context_len is not None and (not isinstance(context_len, int) or context_len < 1):
        raise ValueError(f"context_len must be a positive int or None (the policy's), got {context_len!r}.")
    device = policy.device
    of_row, final, steps = _extended_layout(data)
    observations = _observations(data, of_row, final)
    n_rows = len(steps)
    scaled = np.clip(policy.scale_action(data.actions), -1.0, 1.0).astype(np.float32)
    actions = _extend(scaled, np.zeros((data.n_episodes, policy.action_dim), np.float32), of_row, final)
    rewards_before = _rewards_before(data, of_row, final)
    k = policy.context_len if context_len is None else min(context_len, policy.context_len)
    p, s = policy.high_level.prompt_dim, policy.state_dim
    was_training = policy.training
    policy.set_training_mode(False)
    try:
        with th.inference_mode():
            # Every extended row as a window item [prompt ; state ; dataset action], and a zero row for the padding.
            items = []
            for start in range(0, n_rows, chunk_windows):
                chunk = slice(start, min(start + chunk_windows, n_rows))
                obs: PyTorchObs
                if isinstance(observations, dict):
                    obs = {key: th.as_tensor(value[chunk], device=device) for key, value in observations.items()}
                else:
                    obs = th.as_tensor(observations[chunk], device=device)
                states = policy.obs_to_state(obs)
                prompts = policy.observation_prompt(obs, states)
                if getattr(policy.high_level, "uses_rewards", False):
                    # DT's return-to-go: the target less what the episode received before the step.
                    prompts = cast(Any, policy.high_level).decrement(
                        prompts, th.as_tensor(rewards_before[chunk], device=device)
                    )
                items.append(th.cat([prompts, states, th.as_tensor(actions[chunk], device=device)], dim=-1))
            items.append(th.zeros(1, p + s + policy.action_dim, device=device))
            table = th.cat(items)
            times = th.as_tensor(np.append(steps, 0), device=device)
            out = np.empty((n_rows, policy.action_dim), dtype=np.float32)
            offsets = np.arange(k)
            rows = np.arange(n_rows)
            # The policy's own past actions depend on its earlier ones: one episode step at a time, each written
            # into the table before the next step reads it. The dataset's are all known: every row at once.
            groups = (
                [rows[steps == t] for t in range(int(steps.max()) + 1)] if context_actions_from == "policy" else [rows]
            )
            for group in groups:
                for start in range(0, len(group), chunk_windows):
                    query = group[start : start + chunk_windows]
                    # The window of a step holds its episode's last min(step, K - 1) steps before it, left-aligned.
                    positions = np.minimum(steps[query], k - 1)
                    index = query[:, None] - positions[:, None] + offsets[None]
                    index = np.where(offsets[None] <= positions[:, None], index, n_rows)
                    index_t = th.as_tensor(index, device=device)
                    window = table[index_t]
                    window[np.arange(len(query)), positions, p + s :] = 0.0  # the step's own action is not known yet
                    acted = policy.transformer.predict_last(
                        window[..., :p], window[..., p : p + s], window[..., p + s :], times[index_t], positions
                    ).float()
                    out[query] = acted.cpu().numpy()
                    if context_actions_from == "policy":
                        table[th.as_tensor(query, device=device), p + s :] = acted.to(table.dtype)
    finally:
        policy.set_training_mode(was_training)
    return EpisodeActions(next_actions=out[of_row + 1], initial_actions=out[final - data.episode_lengths])
