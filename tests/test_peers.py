"""d3rlpy's peers against sb3_adt's runs: the same data rows, reward map, evaluation steps and episodes, and the
budget the docs state. These need d3rlpy (`make bench-deps`); CI installs it in a step of its own."""

import numpy as np
import pytest

from sb3_adt.benchmark.peers import evaluation_steps
from sb3_adt.benchmark.suites import SUITES


def package_evaluation_steps(steps: int, eval_freq: int) -> list[int]:
    # The schedule of sb3_adt's runs (training.train_and_evaluate): every eval_freq steps, and the last step.
    freq = max(1, min(eval_freq, steps))
    return list(range(freq, steps + 1, freq)) + ([steps] if steps % freq else [])


@pytest.mark.parametrize("suite", sorted(SUITES))
def test_peers_are_evaluated_as_often_and_as_evenly_as_the_package(suite):
    suite = SUITES[suite]
    ours = package_evaluation_steps(suite.steps, suite.eval_freq)
    n = max(1, suite.steps // max(1, min(suite.eval_freq, suite.steps)))  # the budget's n_evaluations
    # d3rlpy's DT trains for sb3_adt's steps: the very same steps.
    assert evaluation_steps(suite.steps, n) == ours
    # d3rlpy's IQL trains for critic_steps: as many evaluations, at the same fractions of its budget, the last at
    # its end (and no remainder evaluation after it, which would shift the evaluation env's episodes).
    peer = evaluation_steps(suite.critic_steps, n)
    assert len(peer) == len(ours) and peer[-1] == suite.critic_steps
    np.testing.assert_allclose(np.array(peer) / suite.critic_steps, np.array(ours) / suite.steps, atol=1e-4)


@pytest.fixture
def smoke_root(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path


def test_peers_get_the_packages_rows_rewards_budget_and_episodes(smoke_root, monkeypatch):
    import sys

    d3rlpy = pytest.importorskip("d3rlpy")
    from sb3_adt import IQL
    from sb3_adt.benchmark.peers import mdp_dataset, train_d3rlpy_iql
    from sb3_adt.benchmark.runner import run_benchmark
    from sb3_adt.benchmark.suites import load_offline_data
    from sb3_adt.benchmark.training import reward_scale_of

    monkeypatch.setitem(sys.modules, "ray", None)  # in-process
    suite = SUITES["smoke"]
    results = {r.algorithm: r for r in run_benchmark("smoke", ["iql", "dt", "d3rlpy-iql", "d3rlpy-dt"], ["stitch"],
                                                      seeds=1, out=smoke_root / "out", progress=False)}  # fmt: skip
    assert all(r.error is None for r in results.values()), {a: r.error for a, r in results.items()}
    # The same data rows, and as many episodes in each evaluation.
    assert len({r.dataset_fingerprint for r in results.values()}) == 1
    assert {len(r.final_returns) for r in results.values()} == {suite.n_eval_episodes}
    # The same evaluation steps as the package's own runs: d3rlpy's DT at DT's, d3rlpy's IQL as many at the same
    # fractions of its critic_steps (so that its k-th evaluation meets the k-th evaluation's reset states).
    ours = package_evaluation_steps(suite.steps, suite.eval_freq)
    assert results["iql"].steps == results["dt"].steps == results["d3rlpy-dt"].steps == ours
    assert results["d3rlpy-iql"].steps == [suite.critic_steps * s // suite.steps for s in ours]

    # The rows d3rlpy trains on, its reward map and its budget, straight from the algorithm it fits.
    data, _, _ = load_offline_data(suite.datasets["stitch"])
    dataset = mdp_dataset(d3rlpy, data)
    np.testing.assert_array_equal(np.concatenate([ep.observations for ep in dataset.episodes]), data.states)
    np.testing.assert_array_equal(np.concatenate([ep.actions for ep in dataset.episodes]), data.actions)
    np.testing.assert_array_equal(np.concatenate([ep.rewards[:, 0] for ep in dataset.episodes]), data.rewards)
    scale = reward_scale_of(suite.datasets["stitch"], data) or 0.5
    iql = IQL(dataset=data, reward_scale=scale, reward_shift=-0.25, policy_kwargs=dict(net_arch=[16]))
    seen = []

    def evaluate(policy):
        seen.append(policy.algo)
        return [0.0]

    budget = {"critic_steps": 30, "critic_batch_size": 16, "net_arch": [16], "n_evaluations": 3}
    settings = {"reward_scale": scale, "reward_shift": -0.25, "expectile": 0.8, "beta": 2.0, "gamma": 0.95}
    steps, returns = train_d3rlpy_iql(data, settings, budget, 0, evaluate)
    assert steps == [10, 20, 30] and len(returns) == len(seen) == 3
    algo = seen[-1]
    rewards = data.rewards.astype(np.float32)
    # d3rlpy maps the rewards as sb3_adt's critic does: scale first, then shift.
    np.testing.assert_allclose(algo.config.reward_scaler.transform_numpy(rewards),
                               rewards * iql.reward_scale + iql.reward_shift, rtol=1e-6)  # fmt: skip
    # The stated budget (peers.py): the actor learns with the critic, at the critic's batch size and for its steps.
    assert algo.config.batch_size == budget["critic_batch_size"] and algo.grad_step == budget["critic_steps"]
    assert (algo.config.expectile, algo.config.weight_temp, algo.config.gamma) == (0.8, 2.0, 0.95)
