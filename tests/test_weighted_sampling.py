"""Segments drawn by their weight mass: the same expected loss as the uniform draw, with the mass spread evenly."""

import numpy as np
import pytest
import torch as th

from sb3_adt.common.losses import effective_sample_share
from sb3_adt.common.samplers import SegmentSampler


def _sampler(draw: str, anchor: str, weights: np.ndarray, lengths: list[int], seed: int = 0) -> SegmentSampler:
    n = int(sum(lengths))
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    timesteps = np.concatenate([np.arange(length) for length in lengths])
    rng = np.random.default_rng(1)
    return SegmentSampler(
        rng.normal(size=(n, 3)), rng.uniform(-1, 1, size=(n, 2)), rng.normal(size=(n, 1)), weights, timesteps,
        starts, np.asarray(lengths), context_len=4, seed=seed, anchor=anchor, draw=draw,
    )  # fmt: skip


def _uniform_expectation(sampler: SegmentSampler, per_row_loss: np.ndarray) -> float:
    """E over a uniform anchor row (and, for "mixed", a fair coin for its kind) of sum_k w_k l_k, by enumeration."""
    weights = sampler.weights.numpy().astype(np.float64)
    kinds = {"start": [True], "end": [False], "mixed": [True, False]}[sampler.anchor]
    total = 0.0
    for first, length in zip(sampler.episode_starts, sampler.episode_lengths, strict=True):
        for j in range(length):
            for is_start in kinds:
                lo, hi = (j, min(j + 3, length - 1)) if is_start else (max(j - 3, 0), j)
                rows = np.arange(first + lo, first + hi + 1)
                total += float((weights[rows] * per_row_loss[rows]).sum()) / len(kinds)
    return total / len(weights)


@pytest.mark.parametrize("anchor", ["start", "end", "mixed"])
def test_weighted_draw_keeps_the_expected_loss(anchor):
    rng = np.random.default_rng(0)
    lengths = [3, 9, 14, 6]
    # Heavy-tailed weights, as AWR's exp(beta * A) are: a few rows hold most of the mass.
    weights = np.minimum(np.exp(3.0 * rng.normal(size=sum(lengths))), 100.0)
    per_row_loss = rng.uniform(0, 1, size=sum(lengths))
    sampler = _sampler("weighted", anchor, weights, lengths)
    exact = _uniform_expectation(sampler, per_row_loss)
    batch = sampler.sample(200_000)
    estimate = float((batch.weights.double() * th.as_tensor(per_row_loss)[batch.indices]).sum(-1).mean())
    assert estimate == pytest.approx(exact, rel=0.01)
    # The uniform draw's estimate of the same expectation, as a check that the enumeration is right.
    uniform = _sampler("uniform", anchor, weights, lengths).sample(200_000)
    estimate = float((uniform.weights.double() * th.as_tensor(per_row_loss)[uniform.indices]).sum(-1).mean())
    assert estimate == pytest.approx(exact, rel=0.05)


def test_weighted_draw_spreads_the_mass_evenly():
    rng = np.random.default_rng(0)
    lengths = [50] * 20
    weights = np.minimum(np.exp(3.0 * rng.normal(size=sum(lengths))), 100.0)
    weighted = _sampler("weighted", "end", weights, lengths).sample(4096)
    uniform = _sampler("uniform", "end", weights, lengths).sample(4096)
    masses = weighted.weights.sum(-1)
    # Every drawn segment carries the mean mass, where the uniform draw's segments range over orders of magnitude.
    mean_mass = float(_sampler("weighted", "end", weights, lengths).segment_masses().mean())
    assert th.allclose(masses, th.full_like(masses, mean_mass), rtol=1e-4)
    assert effective_sample_share(masses) > 0.99
    assert effective_sample_share(uniform.weights.sum(-1)) < 0.5


def test_uniform_draw_is_unchanged_by_the_option():
    # The draws of "uniform" are the sampler's draws of before the option (the kept runs stay reproducible).
    rng = np.random.default_rng(0)
    lengths = [7, 12]
    weights = rng.uniform(0.1, 2.0, size=sum(lengths))
    batch = _sampler("uniform", "end", weights, lengths, seed=3).sample(32)
    g = np.random.default_rng(3)
    episodes = (np.cumsum(lengths) / sum(lengths)).searchsorted(g.random(32), side="right")
    drawn = (g.random(32) * np.asarray(lengths)[episodes]).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    assert np.array_equal(batch.indices[:, -1], starts[episodes] + drawn)


def test_weighted_draw_rejects_an_unknown_name():
    with pytest.raises(ValueError, match="draw"):
        _sampler("by_weight", "end", np.ones(10), [10])


def test_vadt_and_iql_train_on_weighted_segments_and_keep_the_choice(pendulum_dataset, tmp_path):
    from sb3_adt import IQL, VADT

    for cls, extra in ((VADT, {"context_len": 5, "policy_kwargs": {"d_model": 16, "n_layers": 1}}), (IQL, {})):
        model = cls(dataset=pendulum_dataset, critic_steps=20, batch_size=16, warmup_steps=2, seed=0,
                    segment_sampling="weighted", **extra)  # fmt: skip
        model.learn(4)
        assert model._segment_sampler.draw == "weighted"
        masses = model._segment_sampler.sample(64).weights.sum(-1)
        assert th.allclose(masses, masses[:1].expand_as(masses), rtol=1e-4)
        model.save(tmp_path / "model")
        assert cls.load(tmp_path / "model", dataset=pendulum_dataset).segment_sampling == "weighted"
    with pytest.raises(ValueError, match="segment_sampling"):
        VADT(dataset=pendulum_dataset, segment_sampling="by_weight")


def test_mixed_anchors_train_the_first_and_last_steps_of_an_episode():
    # With K = 4, a middle step is in 4 segments of either kind; the first step starts only its own segment and
    # ends 4 (truncated) ones, so drawn starts give it a quarter of a middle step's loss, mixed anchors 2.5 / 4.
    def shares(anchor: str) -> np.ndarray:
        batch = _sampler("uniform", anchor, np.ones(30), [30]).sample(40_000)
        counts = np.bincount(batch.indices[batch.masks.numpy() > 0], minlength=30).astype(float)
        return counts / counts[10:20].mean()

    start, end, mixed = shares("start"), shares("end"), shares("mixed")
    assert start[0] == pytest.approx(0.25, abs=0.03) and start[-1] == pytest.approx(1.0, abs=0.05)
    assert end[-1] == pytest.approx(0.25, abs=0.03) and end[0] == pytest.approx(1.0, abs=0.05)
    assert mixed[0] == pytest.approx(0.625, abs=0.04) and mixed[-1] == pytest.approx(0.625, abs=0.04)
