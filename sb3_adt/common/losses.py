"""
The low-level policy objectives: advantage-weighted regression (ADT), plain regression (DT), the stochastic
policy's likelihood and entropy (Online DT), and how evenly the loss weights spread over the data.
"""

from __future__ import annotations

import numpy as np
import torch as th


def awr_weights(advantages: th.Tensor | np.ndarray, beta: float, clip: float = 100.0) -> th.Tensor:
    """
    Advantage weights ``min(exp(beta * A), clip)`` of the paper's equation (3), with ``beta = 1 / alpha``.

    :param advantages: A(s, a) per step, on unscaled values (the prompt scale never enters the weight)
    :param beta: inverse temperature
    :param clip: upper bound of the weight, 100 as in IQL and HIQL
    """
    advantages = th.as_tensor(advantages, dtype=th.float32)
    # Clamping the exponent first keeps exp finite for any advantage.
    return th.exp((beta * advantages).clamp(max=float(np.log(clip))))


def weighted_regression(
    pred: th.Tensor, target: th.Tensor, weights: th.Tensor, masks: th.Tensor, self_normalize: bool = False
) -> th.Tensor:
    """
    Masked, weighted per-timestep action regression, the loss of every low-level policy here.

    ``-log pi(a | s, p)`` of the paper is a squared error for the deterministic (tanh) transformer policy;
    AWR passes the advantage weights, DT passes ones.

    :param pred: predicted actions, (B, K, action_dim)
    :param target: dataset actions, (B, K, action_dim)
    :param weights: per-step weights, (B, K)
    :param masks: 1 on real steps, 0 on padding, (B, K)
    :param self_normalize: divide by the batch's sum of weights instead of its number of real steps (the
        self-normalized estimator): the step size then no longer swings with how large a batch's advantages
        happen to be, at the price of a small bias towards the batch's best steps
    """
    per_step = (pred - target).pow(2).mean(-1)
    masked = weights * masks
    if self_normalize:
        return (per_step * masked).sum() / masked.sum().clamp(min=1e-12)
    return (per_step * masked).sum() / masks.sum().clamp(min=1.0)


def _log_one_minus_tanh_squared(pre_tanh: th.Tensor) -> th.Tensor:
    # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), finite where tanh(u) rounds to +-1.
    return 2.0 * (np.log(2.0) - pre_tanh - th.nn.functional.softplus(-2.0 * pre_tanh))


def squashed_gaussian_terms(
    mean: th.Tensor, log_std: th.Tensor, target: th.Tensor, masks: th.Tensor, eps: float = 1e-6
) -> tuple[th.Tensor, th.Tensor]:
    """
    The two terms of Online DT's objective for a tanh-squashed Gaussian policy: the negative log-likelihood of the
    dataset's actions, and the policy's entropy, estimated by ``-log pi`` of one reparameterized sample per step
    (a squashed Gaussian has no closed-form entropy). Both are averaged over the real steps.

    The loss is ``nll - temperature * entropy``, with the temperature tuned towards a target entropy
    (:class:`~sb3_adt.dt.dt.DT`'s ``stochastic``); this replaces the squared error of
    :func:`weighted_regression`, which is the likelihood of a fixed-variance Gaussian.

    :param mean: the Gaussian's mean before the squashing, (B, K, action_dim)
    :param log_std: its log standard deviation, (B, K, action_dim)
    :param target: dataset actions in [-1, 1], (B, K, action_dim); clipped to ``1 - eps`` inside ``atanh``
    :param masks: 1 on real steps, 0 on padding, (B, K)
    :return: the negative log-likelihood and the entropy estimate, scalars
    """
    normal = th.distributions.Normal(mean, log_std.exp())
    pre_tanh = th.atanh(target.clamp(-1.0 + eps, 1.0 - eps))
    log_likelihood = (normal.log_prob(pre_tanh) - _log_one_minus_tanh_squared(pre_tanh)).sum(-1)
    sample = normal.rsample()
    sample_log_prob = (normal.log_prob(sample) - _log_one_minus_tanh_squared(sample)).sum(-1)
    steps = masks.sum().clamp(min=1.0)
    return -(log_likelihood * masks).sum() / steps, -(sample_log_prob * masks).sum() / steps


def effective_sample_share(weights: th.Tensor) -> float:
    """Kish's effective sample size of loss weights, ``(sum w)^2 / sum w^2``, as a share of their number."""
    weights = weights.double()
    total = float(weights.pow(2).sum()) * len(weights)
    return float(weights.sum() ** 2) / total if total > 0 else 0.0
