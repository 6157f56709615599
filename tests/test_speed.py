"""The speed options keep what they speed up: bf16 autocast learns as well as fp32, data stays where it is."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_adt import VADT
from sb3_adt.common.offline_algorithm import bf16_is_fast

SMALL = dict(context_len=5, batch_size=8, critic_steps=10, critic_batch_size=16, warmup_steps=2,
             policy_kwargs=dict(d_model=16, n_layers=1))  # fmt: skip


def random_policy_return(n_episodes: int, seed: int) -> float:
    rng, env, returns = np.random.default_rng(0), gym.make("Pendulum-v1"), []
    for i in range(n_episodes):
        env.reset(seed=seed + i)
        ret, done = 0.0, False
        while not done:
            _, r, term, trunc, _ = env.step(rng.uniform(-2, 2, size=1))
            ret, done = ret + r, term or trunc
        returns.append(ret)
    return float(np.mean(returns))


@pytest.mark.slow
def test_bf16_learns_as_well_as_fp32(pendulum_dataset, tmp_path):
    """One pretrained critic, then the same transformer training (same seed, same batches) with and without bf16."""
    th.manual_seed(0)
    model = VADT(dataset="test/pendulum-mixed-v0", context_len=10, batch_size=64, warmup_steps=100, learning_rate=3e-4,
                 critic_steps=3000, reward_scale=0.1, policy_kwargs=dict(d_model=64, n_layers=2), seed=0)  # fmt: skip
    model.learn(0)  # pretrains the critic only
    model.save(tmp_path / "critic_only.zip")
    scores = {}
    for bf16 in (False, True):
        th.manual_seed(0)
        run = VADT.load(tmp_path / "critic_only.zip", dataset="test/pendulum-mixed-v0", bf16=bf16)
        assert run.bf16_enabled is bf16 and run.critic_pretrained
        run.learn(1200)
        scores[bf16], _ = evaluate_policy(run, make_vec_env("Pendulum-v1", n_envs=4, seed=123), n_eval_episodes=8)
    random_score = random_policy_return(8, seed=123)
    print(f"fp32 {scores[False]:.1f}, bf16 {scores[True]:.1f}, random {random_score:.1f}")
    assert scores[False] > random_score + 400 and scores[True] > random_score + 400, (scores, random_score)
    assert abs(scores[True] - scores[False]) < 150, scores


def test_bf16_auto_follows_the_hardware(pendulum_dataset):
    model = VADT(dataset="test/pendulum-mixed-v0", bf16="auto", device="cpu", **SMALL)
    cpu_has_bf16 = th.cpu._is_amx_tile_supported() or th.cpu._is_avx512_bf16_supported()
    assert model.bf16_enabled is bf16_is_fast("cpu") is bool(cpu_has_bf16)
    assert VADT(dataset="test/pendulum-mixed-v0", **SMALL).bf16_enabled is False
    with pytest.raises(ValueError, match="bf16 must be True, False or 'auto'"):
        VADT(dataset="test/pendulum-mixed-v0", bf16="yes", **SMALL)


@pytest.mark.parametrize("bf16", [False, True])
def test_train_step_keeps_fp32_master_weights(pendulum_dataset, bf16):
    model = VADT(dataset="test/pendulum-mixed-v0", bf16=bf16, **SMALL).learn(3)
    logs = model.train_step()
    assert logs["actor_loss"].dtype == th.float32 and np.isfinite(float(logs["actor_loss"]))
    assert all(p.dtype == th.float32 for p in model.policy.transformer.parameters())
    state = model.policy.optimizer.state_dict()["state"]
    assert state and all(s["exp_avg"].dtype == th.float32 for s in state.values())
    assert model.policy.optimizer.defaults["fused"], "AdamW runs fused"
    batch = model._segment_sampler.sample(4)
    assert all(t.device == model.device for t in batch[:-1]), "batches are made on the model's device"
