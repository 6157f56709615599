"""
What a critic-based run learned, measured on its own dataset: the critic's V against the discounted Monte Carlo
returns, the advantages Q - V, the AWR weights' effective sample share and the prompt's scale next to the state's.

When an expected ordering of the benchmark does not hold, these numbers tell a critic that did not learn (V far
from the returns), weights that carry no signal (an ESS near 1: behavior cloning) or a few rows (an ESS near 0),
and a prompt too small to steer the transformer apart. :func:`actor_fit` says how closely the trained actor fits
its own loss on the data: an actor that fits it and still scores low fails off the data, not in training.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch as th

from sb3_adt.common.datasets import OfflineData
from sb3_adt.common.datasets import discounted_returns as episode_discounted_returns
from sb3_adt.common.losses import effective_sample_share
from sb3_adt.common.relabel import CHUNK_ROWS, dataset_tensors


def discounted_returns(data: OfflineData, rewards: np.ndarray, gamma: float) -> np.ndarray:
    """
    The discounted return from each row to its episode's end, ``G_t = r_t + gamma * G_{t+1}``.

    Episodes cut by a time limit stop there, so their last rows' returns are lower than the value of the states
    (which would go on): compare on rows far from a truncation, see :func:`critic_diagnostics`.

    :param data: the dataset
    :param rewards: the rewards the critic was trained on (scaled and shifted), one per row
    :param gamma: discount factor
    :return: ``G``, one per row
    """
    return episode_discounted_returns(rewards, data.episode_starts, data.episode_lengths, gamma)


def _quantiles(values: np.ndarray) -> dict[str, float]:
    q = np.quantile(values, [0.05, 0.5, 0.95])
    return {"mean": float(values.mean()), "std": float(values.std()), "p05": float(q[0]), "p50": float(q[1]),
            "p95": float(q[2])}  # fmt: skip


def critic_diagnostics(model: Any) -> dict[str, Any]:
    """
    Diagnostics of a model with an embedded IQL critic (V-ADT, IQL) on its dataset.

    - ``v_vs_mc``: V(s) against the discounted Monte Carlo return of the behavior, on rows whose episode ends by
      termination or lies more than ``3 / (1 - gamma)`` steps before a truncation. IQL's V with an expectile above
      0.5 estimates the best in-sample value, so it should lie at or above the behavior's return and correlate
      with it; ``corr`` near 0 means the critic learned nothing.
    - ``advantage``: Q(s, a) - V(s) over every row, and ``beta * advantage``, the exponent of the AWR weight.
    - ``weights``: the effective sample share of the AWR weights ``(sum w)^2 / (n sum w^2)`` (1: plain behavior
      cloning, near 0: a handful of rows) and the share of clipped weights.
    - ``prompt`` (V-ADT): the prompt ``V(s) * value_prompt_scale`` next to the normalized state features (std 1).

    :param model: a trained (or critic-pretrained) ``VADT`` or ``IQL`` with its dataset
    :return: the numbers, JSON-friendly
    """
    data = model._require_data()
    policy = model.policy
    critic = policy.critic
    states, _, actions = dataset_tensors(data, policy, model.device)
    with th.no_grad():
        values, advantages = [], []
        for i in range(0, len(states), CHUNK_ROWS):
            s, a = states[i : i + CHUNK_ROWS], actions[i : i + CHUNK_ROWS]
            values.append(critic.value(s))
            advantages.append(critic.advantage(s, a))
        v = th.cat(values).cpu().numpy().astype(np.float64)
        adv = th.cat(advantages)
    rewards = data.rewards * model.reward_scale + model.reward_shift
    mc = discounted_returns(data, rewards, model.gamma)
    horizon = round(3.0 / (1.0 - model.gamma))
    ends_truncated = np.repeat(data.truncations[data.episode_starts + data.episode_lengths - 1], data.episode_lengths)
    steps_to_end = np.repeat(data.episode_starts + data.episode_lengths, data.episode_lengths) - np.arange(len(v))
    rows = ~ends_truncated | (steps_to_end > horizon)
    out: dict[str, Any] = {"rows": int(len(v)), "mc_rows": int(rows.sum())}
    if rows.sum() > 1:
        out["v_vs_mc"] = {
            "corr": float(np.corrcoef(v[rows], mc[rows])[0, 1]),
            "v_mean": float(v[rows].mean()), "mc_mean": float(mc[rows].mean()),
            "v_minus_mc_mean": float((v[rows] - mc[rows]).mean()),
            "v_above_mc_frac": float((v[rows] >= mc[rows]).mean()),
        }  # fmt: skip
    beta = float(getattr(model, "beta", 1.0))
    clip = float(getattr(model, "weight_clip", 100.0))
    weights = th.clamp(th.exp(beta * adv), max=clip)
    out["advantage"] = _quantiles(adv.cpu().numpy().astype(np.float64))
    out["beta_advantage_std"] = float(beta * adv.std().item())
    out["weights"] = {"ess": effective_sample_share(weights), "clipped_frac": float((weights >= clip).float().mean())}
    scale = getattr(model, "value_prompt_scale", None)
    # IQL and the no-prompt ablation keep the attribute but feed no prompt.
    if scale is not None and getattr(policy, "prompt", "value") == "value":
        prompt = v * scale
        out["prompt"] = {"scale": float(scale), **_quantiles(prompt)}
    out["value"] = _quantiles(v)
    return out


def actor_fit(model: Any, n_batches: int = 100, batch_size: int = 64, seed: int = 0) -> dict[str, float]:
    """
    The trained low-level policy's squared action error on dataset segments drawn as in training (its context,
    prompts and loss weights), with dropout off, on the same draws for every model of a dataset and seed.

    - ``weighted_mse``: weighted by the loss weights, divided by their sum: the AWR loss per unit of weight, the
      plain error for DT.
    - ``mse``: unweighted, over every real step.
    - ``top_decile_mse``: on the steps whose weight is in the top tenth of the dataset's (the actions AWR imitates
      most).

    :param model: a model after ``learn`` (it holds its segment sampler)
    :param n_batches: batches of segments
    :param batch_size: segments per batch
    :param seed: seed of the draws (the model's own sampler is not advanced)
    :return: the three errors
    """
    if getattr(model, "_segment_sampler", None) is None:
        raise ValueError("actor_fit needs a model after learn(): it measures the fit on the segments it trained on")
    sampler = copy.copy(model._segment_sampler)
    sampler.rng = np.random.default_rng(seed)
    threshold = float(th.quantile(sampler.weights.float().cpu(), 0.9))
    policy = model.policy
    policy.set_training_mode(False)
    sums = np.zeros(6)  # weighted error, weight, error, steps, top-decile error, top-decile steps
    with th.no_grad():
        for _ in range(n_batches):
            batch = sampler.sample(batch_size)
            pred = policy.transformer(batch.prompts, batch.states, batch.actions, batch.timesteps)
            error = (pred.float() - batch.actions).pow(2).mean(-1) * batch.masks
            top = (batch.weights >= threshold).float() * batch.masks
            sums += [float(v) for v in ((error * batch.weights).sum(), (batch.weights * batch.masks).sum(),
                                        error.sum(), batch.masks.sum(), (error * top).sum(), top.sum())]  # fmt: skip
    return {"weighted_mse": float(sums[0] / max(sums[1], 1e-12)), "mse": float(sums[2] / max(sums[3], 1.0)),
            "top_decile_mse": float(sums[4] / max(sums[5], 1.0))}  # fmt: skip
