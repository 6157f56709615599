"""FQE: the policy's actions on the dataset's histories, the estimate's fixed points, the callback and the command."""

import dataclasses

import numpy as np
import pytest
import torch as th
from minari.data_collector import EpisodeBuffer
from stable_baselines3.common.callbacks import CheckpointCallback

from sb3_adt import DT, FQE, IQL, VADT
from sb3_adt.common.datasets import OfflineData
from sb3_adt.common.episode_actions import policy_actions
from sb3_adt.fqe import FQECheckpointCallback, load_model, rank_checkpoints
from sb3_adt.fqe.__main__ import main as fqe_main

from helpers import INFERENCE_ALGORITHMS, make_dataset, random_rollouts, tiny_model

GAMMA = 0.9
#: A fast FQE: a short horizon (gamma 0.9), a small network, a large step size and frequent target copies.
FAST = dict(gamma=GAMMA, net_arch=[64, 64], learning_rate=1e-3, target_update_interval=50, batch_size=128, seed=0)
TRANSFORMER = dict(d_model=16, n_layers=2)


@pytest.fixture(scope="module")
def datasets(minari_root):
    """Pendulum random rollouts with reward 1 (truncated), and with a reward that only the policy's actions earn."""
    rollouts = random_rollouts("Pendulum-v1", n_episodes=20, max_steps=50, seed=0)
    ones = [dataclasses.replace(b, rewards=[1.0] * len(b.rewards)) for b in rollouts]
    constant = make_dataset("test/fqe-constant-v0", "Pendulum-v1", ones)
    # The reward -(a - pi(s))^2 (actions scaled to [-1, 1]) of an untrained IQL: its value is 0, the data's less.
    policy_model = IQL(dataset=constant, critic_steps=1, batch_size=8, seed=0)
    relabeled = []
    for b in rollouts:
        obs = np.asarray(b.observations[:-1], dtype=np.float32)
        greedy, _ = policy_model.predict(obs)
        gap = policy_model.policy.scale_action(np.asarray(b.actions)) - policy_model.policy.scale_action(greedy)
        relabeled.append(dataclasses.replace(b, rewards=list(-(gap**2).sum(axis=1))))
    earned = make_dataset("test/fqe-policy-reward-v0", "Pendulum-v1", relabeled)
    return {"constant": constant, "earned": earned, "earned_model": policy_model}


def terminated_dataset() -> object:
    """Stitch-space episodes of 5 steps with reward 1 that end in a termination; x encodes the step."""
    rng = np.random.default_rng(0)
    buffers = []
    for _ in range(20):
        steps = np.arange(6)
        obs = np.stack([steps * 0.2 - 1.0, rng.uniform(-0.5, 0.5, 6)], axis=1).astype(np.float32)
        actions = rng.uniform(-1, 1, (5, 2)).astype(np.float32)
        buffers.append(EpisodeBuffer(observations=obs, actions=actions, rewards=[1.0] * 5,
                                     terminations=[False] * 4 + [True], truncations=[False] * 5, infos={}))  # fmt: skip
    return make_dataset("test/fqe-terminated-v0", "sb3_adt/Stitch-v0", buffers)


def predicted_actions(model, data: OfflineData) -> tuple[np.ndarray, np.ndarray]:
    """The actions of ``model.predict`` along each dataset episode (its observations, DT given its rewards)."""
    next_actions, initial_actions = [], []
    for start, length in zip(data.episode_starts, data.episode_lengths, strict=True):
        rows = np.arange(start, start + length)
        if data.parts:
            parts = {k: np.concatenate([data.parts[k][rows], data.next_parts[k][rows[-1:]]]) for k in data.parts}
            observations = [{k: v[t : t + 1] for k, v in parts.items()} for t in range(length + 1)]
        else:
            both = np.concatenate([data.states[rows], data.next_states[rows[-1:]]])
            observations = [both[t : t + 1] for t in range(length + 1)]
        state, acted = None, []
        for t, obs in enumerate(observations):
            extra = {"rewards": data.rewards[rows[t - 1] : rows[t - 1] + 1] if t else np.zeros(1)}
            action, state = model.predict(obs, state, episode_start=np.array([t == 0]),
                                          **(extra if isinstance(model, DT) else {}))  # fmt: skip
            acted.append(model.policy.scale_action(action[0]))
        initial_actions.append(acted[0])
        next_actions.extend(acted[1:])
    return np.array(next_actions), np.array(initial_actions)


@pytest.mark.parametrize("name", INFERENCE_ALGORITHMS)
def test_batched_actions_are_those_of_predict_along_the_episodes(name, inference_datasets):
    # Without the past actions in the context (the Markov actors, G-ADT's default, V-ADT's and DT's option), the
    # batched actions on the dataset's histories are predict's own, prompts (DT's return-to-go too) and clock included.
    data_name = "maze" if name in ("gadt", "hiql") else "pendulum"
    if name in ("vadt", "dt"):
        kwargs = dict(context_len=5, batch_size=8, warmup_steps=2, seed=0,
                      policy_kwargs={**TRANSFORMER, "context_actions": False})  # fmt: skip
        pendulum = inference_datasets["pendulum"]
        model = (VADT(dataset=pendulum, critic_steps=20, reward_scale=0.1, **kwargs) if name == "vadt"
                 else DT(dataset=pendulum, return_scale=0.01, **kwargs))  # fmt: skip
    else:
        model = tiny_model(name, inference_datasets)
    model.learn(3)
    data = OfflineData.from_minari(inference_datasets[data_name])
    if data_name == "maze":  # two episodes are enough, and predict steps one at a time
        keep = int(data.episode_starts[2])
        data = dataclasses.replace(
            data, episode_starts=data.episode_starts[:2], episode_lengths=data.episode_lengths[:2],
            **{f: getattr(data, f)[:keep] for f in ("states", "next_states", "actions", "rewards", "terminations",
                                                    "truncations", "timesteps")},
            parts={k: v[:keep] for k, v in data.parts.items()},
            next_parts={k: v[:keep] for k, v in data.next_parts.items()},
        )  # fmt: skip
    acted = policy_actions(model.policy, data)
    next_actions, initial_actions = predicted_actions(model, data)
    np.testing.assert_allclose(acted.next_actions, next_actions, atol=1e-5)
    np.testing.assert_allclose(acted.initial_actions, initial_actions, atol=1e-5)


def test_the_context_holds_the_dataset_actions(inference_datasets):
    # With past actions, an episode's first K steps see the episode from its start: the training forward's prefix.
    model = VADT(dataset=inference_datasets["pendulum"], context_len=5, critic_steps=20, batch_size=8, warmup_steps=2,
                 seed=0, policy_kwargs=TRANSFORMER).learn(3)  # fmt: skip
    data = OfflineData.from_minari(inference_datasets["pendulum"])
    acted = policy_actions(model.policy, data)
    policy = model.policy.set_training_mode(False) or model.policy
    with th.no_grad():
        states = policy.normalize(th.as_tensor(data.states[:5]))
        actions = th.as_tensor(np.clip(policy.scale_action(data.actions[:5]), -1, 1))
        forward = policy.transformer(policy.high_level(states)[None], states[None], actions[None],
                                     th.arange(5)[None])[0].numpy()  # fmt: skip
    np.testing.assert_allclose(acted.initial_actions[0], forward[0], atol=1e-5)
    np.testing.assert_allclose(acted.next_actions[:4], forward[1:], atol=1e-5)


@pytest.mark.parametrize("name", ["vadt", "dt"])
def test_the_policys_own_context_actions_are_those_of_predict(name, inference_datasets):
    # predict keeps its own past actions in its context: context_actions_from="policy" is that context, on the
    # dataset's states, and differs from the dataset's actions (the default) once the window holds past actions.
    pendulum = inference_datasets["pendulum"]
    kwargs = dict(context_len=5, batch_size=8, warmup_steps=2, seed=0, policy_kwargs=TRANSFORMER)
    model = (VADT(dataset=pendulum, critic_steps=20, reward_scale=0.1, **kwargs) if name == "vadt"
             else DT(dataset=pendulum, return_scale=0.01, **kwargs)).learn(3)  # fmt: skip
    data = OfflineData.from_minari(pendulum)
    own = policy_actions(model.policy, data, context_actions_from="policy")
    next_actions, initial_actions = predicted_actions(model, data)
    np.testing.assert_allclose(own.next_actions, next_actions, atol=1e-5)
    np.testing.assert_allclose(own.initial_actions, initial_actions, atol=1e-5)
    datas = policy_actions(model.policy, data)
    assert np.abs(datas.next_actions - own.next_actions).max() > 5e-5  # float rounding is about 1e-6
    # A one-step context reads no past action: both sources give the same actions.
    one = [policy_actions(model.policy, data, context_actions_from=src, context_len=1) for src in ("dataset", "policy")]
    np.testing.assert_allclose(one[0].next_actions, one[1].next_actions, atol=1e-6)
    assert np.abs(one[0].next_actions - datas.next_actions).max() > 5e-5
    with pytest.raises(ValueError, match="context_actions_from must be one of"):
        policy_actions(model.policy, data, context_actions_from="env")
    with pytest.raises(ValueError, match="context_actions_from must be one of"):
        FQE(model, dataset=pendulum, context_actions_from="own")


def test_constant_reward_value_is_r_over_one_minus_gamma(datasets):
    # A truncation does not end the bootstrap: every state's value is 1 / (1 - gamma), whatever the policy.
    model = VADT(dataset=datasets["constant"], context_len=4, critic_steps=10, batch_size=8, warmup_steps=2, seed=0,
                 policy_kwargs=TRANSFORMER)  # fmt: skip
    fqe = FQE(model, dataset=datasets["constant"], **FAST).learn(3000)
    assert fqe.estimate() == pytest.approx(1 / (1 - GAMMA), rel=0.05)


def test_a_termination_ends_the_bootstrap(minari_root):
    data = terminated_dataset()
    model = IQL(dataset=data, critic_steps=1, batch_size=8, seed=0)
    fqe = FQE(model, dataset=data, **FAST).learn(3000)
    assert fqe.estimate() == pytest.approx((1 - GAMMA**5) / (1 - GAMMA), rel=0.05)


def test_the_target_takes_the_policys_next_action_not_the_datas(datasets):
    # Every step of the policy earns 0, and the data's random actions about -1/3 a step (value about -3 at gamma 0.9):
    # a target with the dataset's next action in place of pi(s') estimates the data's value instead.
    fqe = FQE(datasets["earned_model"], dataset=datasets["earned"], **FAST).learn(4000)
    data = OfflineData.from_minari(datasets["earned"])
    assert data.rewards.mean() < -0.3
    assert abs(fqe.estimate()) < 0.3


def test_bad_input_gets_clear_errors(datasets, inference_datasets):
    model = IQL(dataset=datasets["constant"], critic_steps=1, batch_size=8, seed=0)
    with pytest.raises(ValueError, match="spaces .* do not match those of dataset 'sb3_adt/pointmaze-umaze"):
        FQE(model, dataset=inference_datasets["maze"])
    with pytest.raises(TypeError, match="Load the zip with its class first"):
        FQE("model.zip", dataset=datasets["constant"])
    with pytest.raises(ValueError, match="needs both the model to evaluate and the dataset"):
        FQE(model)
    with pytest.raises(ValueError, match="gamma must be in"):
        FQE(model, dataset=datasets["constant"], gamma=1.0)


def test_save_and_load_keep_the_estimate(datasets, tmp_path):
    model = IQL(dataset=datasets["constant"], critic_steps=1, batch_size=8, seed=0)
    fqe = FQE(model, dataset=datasets["constant"], **FAST).learn(200)
    fqe.save(tmp_path / "fqe")
    loaded = FQE.load(tmp_path / "fqe.zip")
    assert loaded.estimate() == pytest.approx(fqe.estimate(), rel=1e-6)
    assert loaded.num_timesteps == 200 and loaded.evaluated["algorithm"] == "IQL"
    with pytest.raises(ValueError, match="to train it further pass them to FQE.load"):
        loaded.learn(10)
    loaded = FQE.load(tmp_path / "fqe.zip", model=model, dataset=datasets["constant"])
    loaded.learn(10, reset_num_timesteps=False)
    assert loaded.num_timesteps == 210
    with pytest.raises(ValueError, match="holds a FQE model, not a IQL"):
        IQL.load(tmp_path / "fqe.zip")


def test_checkpoint_callback_ranks_without_changing_the_run(datasets, tmp_path, capsys):
    kwargs = dict(dataset=datasets["constant"], context_len=4, critic_steps=10, batch_size=8, warmup_steps=2, seed=0,
                  policy_kwargs=TRANSFORMER)  # fmt: skip
    plain = VADT(**kwargs).learn(10, callback=CheckpointCallback(5, str(tmp_path / "plain")))
    ranked = FQECheckpointCallback(5, str(tmp_path / "ranked"), dataset=datasets["constant"], fqe_steps=200,
                                   fqe_kwargs=FAST, verbose=1)  # fmt: skip
    model = VADT(**kwargs).learn(10, callback=ranked)
    # The FQE fits drew nothing from the run's random streams (dropout): the same weights as without them.
    for key, value in model.policy.state_dict().items():
        th.testing.assert_close(value, plain.policy.state_dict()[key])
    assert [score.num_timesteps for score in ranked.scores] == [5, 10]
    assert ranked.ranking()[0].estimate == max(score.estimate for score in ranked.scores)
    assert "rank" in capsys.readouterr().out
    # The same zips from the command line, and from the function.
    paths = [score.path for score in ranked.scores]
    scores = rank_checkpoints(paths, datasets["constant"], fqe_steps=200, fqe_kwargs=FAST)
    assert sorted(s.estimate for s in scores) == pytest.approx(sorted(s.estimate for s in ranked.scores))
    fqe_main(["rank", *paths, "--dataset", "test/fqe-constant-v0", "--steps", "20"])
    out = capsys.readouterr().out
    assert all(path in out for path in paths)
    assert type(load_model(paths[0])) is VADT


@pytest.mark.slow
@pytest.mark.parametrize("task", ["stitch", "pendulum"])
def test_estimate_is_within_ten_percent_of_the_true_value(task, minari_root):
    # The criterion, on checkpoints of studies/fqe_check.py that meet it (its settings): the envs can be put
    # in any dataset start state, so the truth is the policy rolled out from each of them. The two V-ADTs of 500
    # steps that do not meet it are documented on the docs page (the data's horizon on stitch, a diverging fit on
    # Pendulum). A target without the policy's next action, or one that stops at the truncations, is far outside.
    from sb3_adt.datasets import make_pendulum_dataset, make_stitch_dataset
    from sb3_adt.fqe.rollout import rollout_values

    if task == "stitch":
        env_id, reward_scale, steps = "sb3_adt/Stitch-v0", 1.0, 500
        data = OfflineData.from_minari(make_stitch_dataset(n_episodes=200, dataset_id="test/fqe-stitch-v0"))
    else:
        env_id, reward_scale, steps = "Pendulum-v1", 0.1, 2000
        data = OfflineData.from_minari(make_pendulum_dataset("test/fqe-pendulum-v0", n_episodes=100))
    model = IQL(dataset=data, critic_steps=5000, batch_size=64, reward_scale=reward_scale, seed=0).learn(steps)
    true = rollout_values(model, env_id, data.states[data.episode_starts], gamma=0.99, horizon=1000).mean()
    fqe = FQE(model, dataset=data, gamma=0.99, learning_rate=3e-4, target_update_interval=25, seed=0).learn(20_000)
    assert fqe.estimate() == pytest.approx(true, rel=0.1)
