import numpy as np
import pytest
import torch as th

from sb3_adt.common.losses import awr_weights, weighted_regression
from sb3_adt.common.samplers import TransitionSampler
from sb3_adt.critics.iql import IQLCritic, expectile_loss


def test_expectile_loss():
    diff = th.tensor([2.0, -2.0])
    assert expectile_loss(diff, 0.5).item() == pytest.approx(2.0)  # 0.5 * mean(4, 4)
    assert expectile_loss(diff, 0.9).item() == pytest.approx((0.9 * 4 + 0.1 * 4) / 2)
    assert expectile_loss(th.tensor([1.0]), 0.9).item() == pytest.approx(0.9)
    assert expectile_loss(th.tensor([-1.0]), 0.9).item() == pytest.approx(0.1)


def test_awr_weights_are_clipped_and_loss_is_masked():
    w = awr_weights(th.tensor([0.0, 1.0, 100.0]), beta=2.0, clip=100.0)
    np.testing.assert_allclose(w.numpy(), [1.0, np.exp(2.0), 100.0], rtol=1e-5)
    pred, target = th.zeros(1, 3, 1), th.tensor([[[1.0], [2.0], [100.0]]])
    loss = weighted_regression(pred, target, th.ones(1, 3), th.tensor([[1.0, 1.0, 0.0]]))
    assert loss.item() == pytest.approx((1 + 4) / 2)


def test_iql_recovers_chain_values():
    """Chain 0 -> 1 -> ... -> 4 -> terminal, reward 1 on the last step: V(i) = gamma^(4 - i)."""
    th.manual_seed(0)
    n, gamma = 5, 0.9
    eye = np.eye(n, dtype=np.float32)
    states, next_states = eye, np.vstack([eye[1:], np.zeros((1, n), np.float32)])
    rewards = np.r_[np.zeros(n - 1), 1.0].astype(np.float32)
    terminals = np.r_[np.zeros(n - 1), 1.0].astype(np.float32)
    # A second, worse action at every state (reward 0, stays in place) checks that V is the in-sample max.
    states2 = np.vstack([states, eye])
    actions = np.r_[np.ones(n), -np.ones(n)].astype(np.float32)[:, None]
    sampler = TransitionSampler(states2, actions, np.r_[rewards, np.zeros(n)], np.vstack([next_states, eye]),
                                np.r_[terminals, np.zeros(n)], seed=0)  # fmt: skip
    critic = IQLCritic(n, 1, net_arch=[64, 64], learning_rate=3e-3, gamma=gamma, tau=0.95, polyak=0.05)
    for _ in range(3000):
        critic.train_step(sampler.sample(64))
    with th.no_grad():
        v = critic.value(th.as_tensor(eye)).numpy()
        adv = critic.advantage(th.as_tensor(states2), th.as_tensor(actions)).numpy()
    np.testing.assert_allclose(v, gamma ** np.arange(n - 1, -1, -1), atol=0.08)
    assert np.all(adv[:n] > adv[n:])
