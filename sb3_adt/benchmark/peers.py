"""
The outside peers of the benchmark: d3rlpy's IQL and DecisionTransformer trained on the same flattened data as
sb3_adt's algorithms, with the same architecture, and evaluated by the same function on the same episodes (env spec,
seeds, number) as many times as sb3_adt's runs. They show whether sb3_adt's IQL and DT baselines are as strong as a
well-known library's on identical data.

The budgets: d3rlpy's DT gets sb3_adt's DT budget (``steps`` at ``batch_size``). d3rlpy's IQL does not get sb3_adt's
IQL budget: it trains critic and actor together, so its actor gets the ``critic_steps`` updates at
``critic_batch_size`` of the critic (the cpu suite: 20k at 256), where sb3_adt's IQL actor gets ``steps`` at
``batch_size`` after its critic (3k at 64). Compare it with sb3_adt's IQL at that actor budget, not the suite's.

d3rlpy is optional (``make bench-deps``); without it these runs fail with an error that says how to install it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_adt.benchmark.budget import CPUClock
from sb3_adt.benchmark.checkpoint import PeerCheckpoint
from sb3_adt.common.datasets import OfflineData

#: d3rlpy's version the peers were written against (its config names change between minor versions).
D3RLPY_VERSION = "2.8.1"


def import_d3rlpy() -> Any:
    """d3rlpy, with its info-level logs turned off, or an ImportError that names the install command."""
    try:
        import logging

        import structlog

        structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
        import d3rlpy
    except ImportError as error:
        raise ImportError(
            f"The d3rlpy peers need d3rlpy=={D3RLPY_VERSION}: run `make bench-deps` (or `pip install --no-deps "
            f"d3rlpy=={D3RLPY_VERSION} structlog colorama dataclasses-json scikit-learn`), or leave the d3rlpy-* "
            "algorithms out with --algos."
        ) from error
    return d3rlpy


def mdp_dataset(d3rlpy: Any, data: OfflineData) -> Any:
    """
    d3rlpy's ``MDPDataset`` of the same rows sb3_adt trains on: the flattened states (one row per action, so the
    T+1 observations of a Minari episode are already aligned with its T actions), raw actions and rewards, and the
    terminations and truncations as Minari recorded them.
    """
    # d3rlpy cuts episodes where terminals or timeouts are set; the last row of each episode is one or the other.
    timeouts = data.truncations.copy()
    last = data.episode_starts + data.episode_lengths - 1
    timeouts[last] |= ~data.terminations[last]
    return d3rlpy.dataset.MDPDataset(
        observations=data.states.astype(np.float32), actions=data.actions.astype(np.float32),
        rewards=data.rewards.astype(np.float32), terminals=data.terminations.astype(np.float32),
        timeouts=timeouts.astype(np.float32),
    )  # fmt: skip


class D3rlpyPolicy:
    """
    A d3rlpy algorithm behind SB3's ``predict(observation, state, episode_start, deterministic)``, for one env, so
    that :func:`sb3_adt.common.evaluation.evaluate_policy` runs it as it runs sb3_adt's models. With a target
    return it is d3rlpy's stateful Decision Transformer, fed each step's reward through ``rewards=``.
    """

    def __init__(self, algo: Any, target_return: float | None = None) -> None:
        self.algo, self.target_return = algo, target_return
        self.wrapper: Any = None

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
        rewards: np.ndarray | None = None,
    ) -> tuple[np.ndarray, None]:
        observation = np.asarray(observation, dtype=np.float32).reshape(1, -1)
        if self.target_return is None:
            return self.algo.predict(observation), None
        if self.wrapper is None or (episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0])):
            self.wrapper = self.algo.as_stateful_wrapper(target_return=self.target_return)
            reward = 0.0
        else:
            reward = 0.0 if rewards is None else float(np.asarray(rewards).reshape(-1)[0])
        return self.wrapper.predict(observation[0], reward)[None], None


def evaluation_steps(total_steps: int, n_evaluations: int) -> list[int]:
    """
    The steps after which a peer is evaluated: ``n_evaluations`` evenly spread, the last at ``total_steps``, as
    sb3_adt's runs are (every ``eval_freq`` of ``steps``). The same number of evaluations matters beyond the curve:
    the evaluation env is seeded once per run, so the k-th evaluation of the peer meets the same reset states as
    the k-th of sb3_adt's run only if neither evaluated more often before it.
    """
    n = max(1, min(n_evaluations, total_steps))
    return [round(total_steps * k / n) for k in range(1, n + 1)]


def _fit_and_evaluate(
    d3rlpy: Any,
    algo: Any,
    dataset: Any,
    total_steps: int,
    n_evaluations: int,
    evaluate: Callable[[Any], Any],
    policy: Callable[[Any], D3rlpyPolicy],
    checkpoint: PeerCheckpoint | None = None,
) -> tuple[list[int], list[list[float]]]:
    """
    Fit up to each of :func:`evaluation_steps`, evaluating there; returns the steps and the episode returns. With a
    checkpoint, each evaluation but the last is saved, and a saved run goes on from its last evaluation.
    """
    steps: list[int] = []
    returns: list[list[float]] = []
    resumed = None if checkpoint is None else checkpoint.load()
    if resumed is not None:
        algo, steps, returns = resumed
    done = steps[-1] if steps else 0
    for target in evaluation_steps(total_steps, n_evaluations)[len(steps) :]:
        n = target - done
        algo.fit(dataset, n_steps=n, n_steps_per_epoch=n, show_progress=False, save_interval=10**9,
                 logger_adapter=d3rlpy.logging.NoopAdapterFactory())  # fmt: skip
        done += n
        steps.append(done)
        returns.append(evaluate(policy(algo)))
        if checkpoint is not None and done < total_steps:
            checkpoint.save(algo, steps, returns)
    return steps, returns


class _BudgetSpent(Exception):
    """Raised from d3rlpy's step callback to end ``fit`` at the budget (d3rlpy has no other way to stop it)."""


def _fit_for_cpu_time(
    algo: Any,
    dataset: Any,
    clock: CPUClock,
    evaluate: Callable[[Any], Any],
    policy: Callable[[Any], D3rlpyPolicy],
) -> tuple[list[int], list[list[float]]]:
    """
    Fit until ``clock`` has spent its budget, evaluating each time it passes one of its points (the evaluations
    off the clock), as sb3_adt's runs under a CPU budget are; returns the steps and the episode returns.
    """
    import d3rlpy

    steps: list[int] = []
    returns: list[list[float]] = []

    def on_step(algo: Any, epoch: int, total_step: int) -> None:
        if clock.due():
            clock.evaluate(lambda: returns.append(evaluate(policy(algo))))
            steps.append(int(total_step))
        if clock.exhausted():
            raise _BudgetSpent

    with contextlib.suppress(_BudgetSpent):
        algo.fit(dataset, n_steps=10**9, n_steps_per_epoch=10**9, show_progress=False, save_interval=10**9,
                 logger_adapter=d3rlpy.logging.NoopAdapterFactory(), callback=on_step)  # fmt: skip
    return steps, returns


def train_d3rlpy_iql(
    data: OfflineData,
    settings: dict[str, Any],
    budget: dict[str, Any],
    seed: int,
    evaluate: Callable[[Any], Any],
    checkpoint: PeerCheckpoint | None = None,
    clock: CPUClock | None = None,
) -> tuple[list[int], list[list[float]]]:
    """
    d3rlpy's IQL: ``critic_steps`` joint updates (its critic and actor learn together) at the critic batch size, so
    its actor's budget is the critic's, not sb3_adt's IQL actor's ``steps`` at ``batch_size``; hidden layers of the
    suite's MLP, the dataset's expectile, beta and IQL's return-based reward normalization
    (when the suite's dataset uses it), states standardized.

    :param data: the flattened dataset
    :param settings: the dataset's IQL settings (``expectile``, ``beta``, ``gamma``, ``reward_scale``)
    :param budget: ``critic_steps``, ``critic_batch_size``, ``net_arch``, ``n_evaluations``
    :param seed: the run's seed
    :param evaluate: a policy -> its evaluation episodes' returns
    :param checkpoint: where the run is saved after each evaluation, and resumed from (None: not saved)
    :param clock: a CPU budget (:mod:`sb3_adt.benchmark.budget`) in place of the step budget
    """
    d3rlpy = import_d3rlpy()
    d3rlpy.seed(seed)
    encoder = d3rlpy.models.VectorEncoderFactory(list(budget["net_arch"]))
    scale, shift = float(settings.get("reward_scale", 1.0)), float(settings.get("reward_shift", 0.0))
    # The same affine map of the rewards as sb3_adt's critic: scale first, then shift.
    reward_scaler = d3rlpy.preprocessing.ConstantShiftRewardScaler(shift=shift, multiplier=scale, multiply_first=True)
    algo = d3rlpy.algos.IQLConfig(
        batch_size=budget["critic_batch_size"], actor_encoder_factory=encoder, critic_encoder_factory=encoder,
        value_encoder_factory=encoder, expectile=settings.get("expectile", 0.7),
        weight_temp=settings.get("beta", 3.0), gamma=settings.get("gamma", 0.99),
        observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(), reward_scaler=reward_scaler,
    ).create(device="cpu:0")  # fmt: skip
    dataset = mdp_dataset(d3rlpy, data)
    if clock is not None:
        return _fit_for_cpu_time(algo, dataset, clock, evaluate, D3rlpyPolicy)
    return _fit_and_evaluate(d3rlpy, algo, dataset, budget["critic_steps"], budget["n_evaluations"], evaluate,
                             D3rlpyPolicy, checkpoint)  # fmt: skip


def train_d3rlpy_dt(
    data: OfflineData,
    settings: dict[str, Any],
    budget: dict[str, Any],
    seed: int,
    evaluate: Callable[[Any], Any],
    checkpoint: PeerCheckpoint | None = None,
    clock: CPUClock | None = None,
) -> tuple[list[int], list[list[float]]]:
    """
    d3rlpy's DecisionTransformer with sb3_adt's DT settings: ``steps`` updates at ``batch_size``, context, width,
    layers, heads and dropout of the suite's transformer, AdamW 1e-4 with the suite's warm-up, the return-to-go
    scaled by ``return_scale`` and the target return of sb3_adt's DT (the best return in the dataset).

    :param data: the flattened dataset
    :param settings: the dataset's DT settings (``return_scale``)
    :param budget: ``steps``, ``batch_size``, ``context_len``, ``warmup_steps``, ``transformer``, ``n_evaluations``
    :param seed: the run's seed
    :param evaluate: a policy -> its evaluation episodes' returns
    :param checkpoint: where the run is saved after each evaluation, and resumed from (None: not saved)
    :param clock: a CPU budget (:mod:`sb3_adt.benchmark.budget`) in place of the step budget
    """
    d3rlpy = import_d3rlpy()
    d3rlpy.seed(seed)
    arch = budget["transformer"]
    dropout = float(arch.get("dropout", 0.1))
    algo = d3rlpy.algos.DecisionTransformerConfig(
        batch_size=budget["batch_size"], context_size=budget["context_len"], learning_rate=1e-4,
        num_heads=arch.get("n_heads", 1), num_layers=arch.get("n_layers", 3), attn_dropout=dropout,
        resid_dropout=dropout, embed_dropout=dropout, max_timestep=int(data.timesteps.max()) + 2,
        activation_type="gelu", position_encoding_type=d3rlpy.PositionEncodingType.SIMPLE,
        # The embedding size of d3rlpy's DT is its encoder's output size.
        encoder_factory=d3rlpy.models.VectorEncoderFactory([arch.get("d_model", 128)], exclude_last_activation=True),
        observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(),
        reward_scaler=d3rlpy.preprocessing.MultiplyRewardScaler(settings.get("return_scale", 0.001)),
        optim_factory=d3rlpy.optimizers.AdamWFactory(
            weight_decay=1e-4, clip_grad_norm=0.25,
            lr_scheduler_factory=d3rlpy.optimizers.WarmupSchedulerFactory(warmup_steps=budget["warmup_steps"]),
        ),
    ).create(device="cpu:0")  # fmt: skip
    dataset = mdp_dataset(d3rlpy, data)
    target = float(data.episode_returns().max())
    if clock is not None:
        return _fit_for_cpu_time(algo, dataset, clock, evaluate, lambda algo: D3rlpyPolicy(algo, target_return=target))
    return _fit_and_evaluate(d3rlpy, algo, dataset, budget["steps"], budget["n_evaluations"], evaluate,
                             lambda algo: D3rlpyPolicy(algo, target_return=target), checkpoint)  # fmt: skip
