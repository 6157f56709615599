"""Online DT's policy: DT(stochastic=True), its likelihood and entropy terms, sampling, saving, fine-tuning."""

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import configure
from test_online import STITCH_ENV_ID, d_only_data
from test_save_load import differing

from sb3_adt import DT, VADT
from sb3_adt.common.losses import squashed_gaussian_terms

SMALL = dict(context_len=5, batch_size=32, warmup_steps=1, return_scale=0.1, policy_kwargs=dict(d_model=16, n_layers=1))


@pytest.fixture(scope="module")
def d_only(minari_root):
    return d_only_data()


def test_the_likelihood_is_the_squashed_gaussians_and_the_entropy_its_estimate():
    th.manual_seed(0)
    mean, log_std = th.randn(4, 3, 2) * 0.5, th.randn(4, 3, 2) * 0.3 - 1.0
    masks = th.tensor([[1.0, 1.0, 0.0]] * 4)
    squashed = th.distributions.TransformedDistribution(
        th.distributions.Normal(mean, log_std.exp()), [th.distributions.TanhTransform(cache_size=1)]
    )
    target = squashed.sample().clamp(-0.999, 0.999)
    nll, _ = squashed_gaussian_terms(mean, log_std, target, masks)
    expected = -(squashed.log_prob(target).sum(-1) * masks).sum() / masks.sum()
    assert float(nll) == pytest.approx(float(expected), rel=1e-4)
    # The one-sample estimate averages to the entropy (Monte Carlo over many draws).
    estimates = th.stack([squashed_gaussian_terms(mean, log_std, target, masks)[1] for _ in range(4000)])
    samples = squashed.rsample((20000,))
    entropy = -(squashed.log_prob(samples.clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1).mean(0) * masks).sum() / masks.sum()
    assert float(estimates.mean()) == pytest.approx(float(entropy), abs=0.02)


def test_a_stochastic_dt_learns_the_spread_of_its_data_and_tunes_its_temperature(d_only):
    # The data's actions are uniform on [-1, 1]^2 (entropy 2 log 2, above the target -2): the policy's spread
    # must grow from its initial std of 0.22, and the temperature of the entropy bonus must fall.
    model = DT(dataset=d_only, seed=0, stochastic=True, learning_rate=1e-3, **SMALL)
    model.set_logger(configure(None, []))
    batch = model._make_segment_sampler().sample(256)

    def spread_and_nll():
        transformer = model.policy.transformer
        transformer.eval()
        with th.no_grad():
            mean, log_std = transformer.distribution(batch.prompts, batch.states, batch.actions, batch.timesteps)
            nll, _ = squashed_gaussian_terms(mean, log_std, batch.actions, batch.masks)
        return float(log_std.exp().mean()), float(nll)

    std_before, nll_before = spread_and_nll()
    model.learn(400)
    std_after, nll_after = spread_and_nll()
    assert std_before == pytest.approx(np.exp(-1.5), rel=0.15)
    assert std_after > 1.5 * std_before, (std_before, std_after)
    assert nll_after < nll_before - 0.3, (nll_before, nll_after)
    assert float(model.log_temperature.detach().exp()) < 0.1
    assert model.target_entropy == -2.0
    logged = model.train_step()
    assert {"nll", "entropy", "temperature"} <= set(logged)


def test_sampled_actions_spread_and_the_deterministic_one_is_the_mean(d_only):
    model = DT(dataset=d_only, seed=0, stochastic=True, **SMALL)
    obs = np.zeros((8, 2), np.float32)
    th.manual_seed(0)
    sampled, _ = model.predict(obs, episode_start=np.ones(8, bool), deterministic=False)
    mean, _ = model.predict(obs, episode_start=np.ones(8, bool), deterministic=True)
    assert np.ptp(sampled, axis=0).min() > 0.05, "samples of the same observation differ"
    assert np.ptp(mean, axis=0).max() == 0.0
    deterministic = DT(dataset=d_only, seed=0, **SMALL)
    assert not deterministic.policy.transformer.stochastic
    same, _ = deterministic.predict(obs, episode_start=np.ones(8, bool), deterministic=False)
    assert np.ptp(same, axis=0).max() == 0.0, "a deterministic DT ignores deterministic=False"


def test_a_stochastic_dt_saves_its_temperature_and_resumes_exactly(d_only, tmp_path):
    straight = DT(dataset=d_only, seed=0, stochastic=True, **SMALL).learn(30)
    straight.save(tmp_path / "model.zip")
    straight.learn(20, reset_num_timesteps=False)
    loaded = DT.load(tmp_path / "model.zip", dataset=d_only)
    assert loaded.stochastic and loaded.policy.transformer.stochastic
    loaded.learn(20, reset_num_timesteps=False)
    assert differing(loaded, straight) == []
    assert float(loaded.log_temperature.detach()) == float(straight.log_temperature.detach())


@pytest.mark.parametrize("stochastic", [True, False])
def test_a_stochastic_dt_explores_online_by_sampling(d_only, stochastic):
    model = DT(dataset=d_only, env=STITCH_ENV_ID, seed=0, stochastic=stochastic, **SMALL).learn(20)
    model.learn_online(60, learning_starts=60)  # no update: the policy that acted is the one checked
    data = model.replay_buffer.as_data()
    assert data.episode_lengths.tolist() == [20, 20, 20]
    first = data.states[data.episode_starts]  # an episode's first action depends on its first state alone
    means, _ = model.predict(first, episode_start=np.ones(3, bool), deterministic=True)
    taken = data.actions[data.episode_starts]
    if stochastic:
        assert np.abs(taken - means).min() > 1e-4, "the actions taken were samples, not the mean"
    else:
        np.testing.assert_allclose(taken, means, atol=1e-6)


def test_bad_stochastic_settings_are_refused(d_only):
    with pytest.raises(ValueError, match="only DT trains one"):
        VADT(dataset=d_only, policy_kwargs=dict(stochastic=True))
    with pytest.raises(ValueError, match=r"pass DT\(stochastic=True\)"):
        DT(dataset=d_only, policy_kwargs=dict(stochastic=True))
    with pytest.raises(ValueError, match="stochastic must be True or False"):
        DT(dataset=d_only, stochastic=1)
    with pytest.raises(ValueError, match="init_temperature"):
        DT(dataset=d_only, stochastic=True, init_temperature=0.0)
    with pytest.raises(RuntimeError, match="stochastic transformer"):
        DT(dataset=d_only, **SMALL).policy.transformer.distribution(*[th.zeros(1, 1, n) for n in (1, 2, 2)],
                                                                     th.zeros(1, 1, dtype=th.long))  # fmt: skip
