import numpy as np
import pytest
import torch as th

from sb3_adt.common.losses import awr_weights, weighted_regression
from sb3_adt.common.samplers import TransitionSampler
from sb3_adt.critics.iql import EnsembleMLP, IQLCritic, expectile_loss, mlp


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
    # The expectile of the two equally sampled actions' values (a good, b = gamma V(i) staying) is tau a + (1-tau) b,
    # so V(i) = c (c gamma)^(4 - i) with c = tau / (1 - (1 - tau) gamma): a little below gamma^(4 - i).
    c = 0.95 / (1 - 0.05 * gamma)
    expected = c * (c * gamma) ** np.arange(n - 1, -1, -1)
    # Neighbouring values are at least 0.07 apart, so an error within 0.02 tells every state from its neighbours.
    np.testing.assert_allclose(v, expected, atol=0.02)
    assert np.all(adv[:n] > adv[n:])


@pytest.mark.parametrize("layer_norm", [False, True])
def test_ensemble_members_are_independent_mlps(layer_norm):
    """Each member of the batched ensemble computes exactly the MLP of `mlp` with that member's weights."""
    from sb3_adt.critics.iql import EnsembleMLP, mlp

    th.manual_seed(0)
    ensemble = EnsembleMLP(2, 5, 3, [16, 8], layer_norm=layer_norm)
    with th.no_grad():
        for p in ensemble.parameters():
            p.add_(th.randn_like(p) * 0.1)  # LayerNorm affine parameters away from their ones and zeros
    x = th.randn(4, 7, 5)
    out = ensemble(x)
    assert out.shape == (2, 4, 7, 3)
    assert not th.allclose(out[0], out[1]), "members are initialized independently"
    for i in range(2):
        net = mlp(5, 3, [16, 8], layer_norm=layer_norm)
        linears = [m for m in net if isinstance(m, th.nn.Linear)]
        norms = [m for m in net if isinstance(m, th.nn.LayerNorm)]
        with th.no_grad():
            for j, linear in enumerate(linears):
                linear.weight.copy_(ensemble.weights[j][i].T)
                linear.bias.copy_(ensemble.biases[j][i, 0])
            for j, norm in enumerate(norms):
                norm.weight.copy_(ensemble.norm_weights[j][i, 0])
                norm.bias.copy_(ensemble.norm_biases[j][i, 0])
        th.testing.assert_close(out[i], net(x), rtol=1e-5, atol=1e-6)


def test_iql_twin_q_and_target_update():
    th.manual_seed(0)
    critic = IQLCritic(3, 2, net_arch=[8], polyak=0.25)
    s, a = th.randn(6, 3), th.randn(6, 2)
    q1, q2 = critic.q_nets(th.cat([s, a], -1)).squeeze(-1)
    th.testing.assert_close(critic.q_value(s, a, target=False), th.min(q1, q2))
    before = [p.clone() for p in critic.q_targets.parameters()]
    batch = TransitionSampler(s.numpy(), a.numpy(), np.ones(6), s.numpy(), np.zeros(6), seed=0).sample(6)
    logs = critic.train_step(batch)
    assert set(logs) == {"v_loss", "q_loss", "v_mean"} and all(np.isfinite(float(v)) for v in logs.values())
    for old, target, online in zip(before, critic.q_targets.parameters(), critic.q_nets.parameters(), strict=True):
        th.testing.assert_close(target, 0.75 * old + 0.25 * online)
    assert not any(p.requires_grad for p in critic.q_targets.parameters())
    assert critic.q_optimizer.defaults["fused"] and critic.v_optimizer.defaults["fused"]


def test_ensemble_draws_the_initialization_of_separate_mlps():
    """A seed gives the twin Q the weights two `mlp` networks built one after the other get."""
    from sb3_adt.critics.iql import EnsembleMLP, mlp

    th.manual_seed(3)
    ensemble = EnsembleMLP(2, 5, 1, [16, 8], layer_norm=True)
    th.manual_seed(3)
    nets = [mlp(5, 1, [16, 8], layer_norm=True) for _ in range(2)]
    for i, net in enumerate(nets):
        linears = [m for m in net if isinstance(m, th.nn.Linear)]
        for j, linear in enumerate(linears):
            th.testing.assert_close(ensemble.weights[j][i], linear.weight.T, rtol=0, atol=0)
            th.testing.assert_close(ensemble.biases[j][i, 0], linear.bias, rtol=0, atol=0)


@pytest.mark.parametrize("layer_norm", [False, True])
def test_ensemble_loads_the_state_of_separate_mlps(layer_norm):
    """Zips saved before the twin Q became one ensemble hold two separate MLPs; they must still load, exactly."""
    th.manual_seed(3)
    members = [mlp(5, 1, [8, 8], layer_norm=layer_norm) for _ in range(2)]
    for net in members:  # non-default LayerNorm parameters, so that their conversion is checked too
        for p in net.parameters():
            p.data.normal_()
    old_state = {f"{i}.{key}": value for i, net in enumerate(members) for key, value in net.state_dict().items()}
    ensemble = EnsembleMLP(2, 5, 1, [8, 8], layer_norm=layer_norm)
    ensemble.load_state_dict(old_state)
    x = th.randn(7, 5)
    th.testing.assert_close(ensemble(x), th.stack([net(x) for net in members]))


def test_twin_q_optimizer_state_of_separate_mlps_is_upgraded():
    """An Adam state saved per member MLP continues, stacked, exactly as it would have on the separate MLPs."""
    th.manual_seed(4)
    critic = IQLCritic(state_dim=3, action_dim=2, net_arch=[8, 8])
    members = [mlp(5, 1, [8, 8]) for _ in range(2)]
    old_optimizer = th.optim.Adam([p for net in members for p in net.parameters()], lr=1e-2)
    x, y = th.randn(16, 5), th.randn(16)

    def old_step():
        old_optimizer.zero_grad()
        sum((net(x).squeeze(-1) - y).pow(2).mean() for net in members).backward()
        old_optimizer.step()

    old_step()
    critic.q_nets.load_state_dict({f"{i}.{k}": v for i, net in enumerate(members) for k, v in net.state_dict().items()})
    critic.q_optimizer.load_state_dict(critic.upgrade_q_optimizer_state(old_optimizer.state_dict()))
    critic.q_optimizer.zero_grad()
    (critic.q_nets(x).squeeze(-1) - y).pow(2).mean(-1).sum().backward()
    critic.q_optimizer.step()
    old_step()
    th.testing.assert_close(critic.q_nets(x), th.stack([net(x) for net in members]))
    # A current state passes through unchanged.
    assert critic.upgrade_q_optimizer_state(critic.q_optimizer.state_dict()) == critic.q_optimizer.state_dict()
