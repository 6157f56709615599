"""Tests of the local dataset recipes (sb3_adt.datasets): real Minari storage, real envs, tiny sizes."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch

import sb3_adt.datasets as datasets
from sb3_adt.datasets import (
    STITCH_ENV_ID,
    DatasetExistsError,
    make_mujoco_dataset,
    make_pointmaze_dataset,
    make_stitch_dataset,
    stitched_policy,
)
from sb3_adt.datasets.__main__ import main
from sb3_adt.datasets.stitch import (
    POINT_A,
    POINT_B,
    POINT_C,
    POINT_D,
    POINT_E,
    POINT_F,
    STITCH_EPISODE_STEPS,
    StitchEnv,
)

torch.set_num_threads(1)

SHARED_BEHAVIOR = Path(__file__).resolve().parents[2] / "shared" / "behavior"
HOPPER_MEDIUM = SHARED_BEHAVIOR / "hopper-medium-sac.zip"
HOPPER_EXPERT = SHARED_BEHAVIOR / "hopper-expert-sac.zip"
HOPPER_REPLAY = SHARED_BEHAVIOR / "hopper-medium-replay.npz"
WALKER_EXPERT = SHARED_BEHAVIOR / "walker2d-expert-sac.zip"
needs_hopper = pytest.mark.skipif(
    not (HOPPER_MEDIUM.is_file() and HOPPER_EXPERT.is_file()), reason="shared Hopper behavior policies not present"
)


@pytest.fixture
def minari_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private Minari storage for the test."""
    path = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(path))
    return path


def episodes_of(dataset: minari.MinariDataset) -> list:
    return list(dataset.iterate_episodes())


def assert_same_data(first: minari.MinariDataset, second: minari.MinariDataset) -> None:
    episodes_a, episodes_b = episodes_of(first), episodes_of(second)
    assert len(episodes_a) == len(episodes_b)
    for ep_a, ep_b in zip(episodes_a, episodes_b, strict=True):
        if isinstance(ep_a.observations, dict):
            for key in ep_a.observations:
                np.testing.assert_array_equal(ep_a.observations[key], ep_b.observations[key])
        else:
            np.testing.assert_array_equal(ep_a.observations, ep_b.observations)
        for name in ("actions", "rewards", "terminations", "truncations"):
            np.testing.assert_array_equal(getattr(ep_a, name), getattr(ep_b, name))


def assert_minari_layout(dataset: minari.MinariDataset) -> None:
    """T+1 observations, T of everything else, and the episode ends only at its last step."""
    total = 0
    for episode in episodes_of(dataset):
        n = len(episode.rewards)
        total += n
        observations = episode.observations
        rows = {len(v) for v in observations.values()} if isinstance(observations, dict) else {len(observations)}
        assert rows == {n + 1}
        assert len(episode.actions) == len(episode.terminations) == len(episode.truncations) == n
        ends = episode.terminations | episode.truncations
        assert ends[-1] and not ends[:-1].any()
        assert not (episode.terminations & episode.truncations).any()
        assert dataset.action_space.contains(episode.actions[0])
    assert total == dataset.total_steps


def assert_reference_scores(dataset: minari.MinariDataset) -> None:
    ref_min = dataset.storage.metadata["ref_min_score"]
    ref_max = dataset.storage.metadata["ref_max_score"]
    assert ref_max > ref_min
    np.testing.assert_allclose(minari.get_normalized_score(dataset, np.array([ref_min, ref_max])), [0.0, 1.0])


# ---------------------------------------------------------------- PointMaze


@pytest.mark.parametrize(
    "maze, data_id, eval_id",
    [
        ("umaze", "PointMaze_UMaze-v3", "PointMaze_UMaze-v3"),
        ("medium", "PointMaze_Medium-v3", "PointMaze_Medium_Diverse_GR-v3"),
        ("large", "PointMaze_Large-v3", "PointMaze_Large_Diverse_GR-v3"),
    ],
)
def test_pointmaze_dataset(minari_dir: Path, maze: str, data_id: str, eval_id: str) -> None:
    episode_length = 250
    n_steps = 3 * episode_length + 100  # the last episode is a shorter remainder
    make_pointmaze_dataset(maze, n_steps=n_steps, seed=1, episode_length=episode_length, n_ref_episodes=2)
    dataset = minari.load_dataset(f"sb3_adt/pointmaze-{maze}-diverse-v0")
    assert (minari_dir / "sb3_adt" / f"pointmaze-{maze}-diverse-v0").is_dir()

    assert isinstance(dataset.observation_space, gym.spaces.Dict)
    assert set(dataset.observation_space.spaces) == {"observation", "achieved_goal", "desired_goal"}
    assert dataset.observation_space["observation"].shape == (4,)
    assert dataset.action_space.shape == (2,)
    assert dataset.total_steps == n_steps
    assert dataset.total_episodes == 4
    assert_minari_layout(dataset)

    episodes = episodes_of(dataset)
    assert [len(ep.rewards) for ep in episodes] == [episode_length] * 3 + [100]
    reached = 0
    for episode in episodes:
        obs = episode.observations
        # PointMaze's task is continuing: its data has no terminations, only truncations.
        assert not episode.terminations.any() and episode.truncations[-1]
        assert obs["observation"].dtype == np.float64 and episode.actions.dtype == np.float32
        np.testing.assert_array_equal(obs["achieved_goal"], obs["observation"][:, :2])
        # Each observation shows the goal pursued from it: the reward of step t is for that goal.
        distance = np.linalg.norm(obs["achieved_goal"][1:] - obs["desired_goal"][:-1], axis=1)
        np.testing.assert_array_equal(episode.rewards, (distance <= 0.45).astype(np.float64))
        reached += int(episode.rewards.sum())
    assert reached > 0, "the noisy controller never reached a goal"
    # One continuing stream: an episode starts where the previous one stopped.
    for previous, nxt in zip(episodes[:-1], episodes[1:], strict=True):
        for key in ("observation", "desired_goal"):
            np.testing.assert_array_equal(previous.observations[key][-1], nxt.observations[key][0])

    env = dataset.recover_environment()
    assert env.spec.id == data_id
    assert env.spec.kwargs["continuing_task"] and env.spec.kwargs["reset_target"]
    assert env.spec.max_episode_steps == episode_length
    eval_env = dataset.recover_environment(eval_env=True)
    assert eval_env.spec.id == eval_id
    obs, _ = eval_env.reset(seed=0)
    assert dataset.observation_space.contains(obs)
    assert_reference_scores(dataset)


def test_pointmaze_same_seed_same_data(minari_dir: Path) -> None:
    kwargs = {"maze": "medium", "n_steps": 500, "episode_length": 200, "n_ref_episodes": 1}
    first = make_pointmaze_dataset(dataset_id="sb3_adt/pm-a-v0", seed=3, **kwargs)
    second = make_pointmaze_dataset(dataset_id="sb3_adt/pm-b-v0", seed=3, **kwargs)
    other = make_pointmaze_dataset(dataset_id="sb3_adt/pm-c-v0", seed=4, **kwargs)
    assert_same_data(first, second)
    assert first.storage.metadata["ref_max_score"] == second.storage.metadata["ref_max_score"]
    assert not np.array_equal(episodes_of(first)[0].actions, episodes_of(other)[0].actions)


def test_pointmaze_truncate_on_success_and_dense(minari_dir: Path) -> None:
    dataset = make_pointmaze_dataset(
        "umaze", n_steps=600, seed=0, truncate_on_success=True, reward_type="dense", n_ref_episodes=1
    )
    assert dataset.spec.dataset_id == "sb3_adt/pointmaze-umaze-dense-diverse-v0"
    assert_minari_layout(dataset)
    assert dataset.total_episodes > 1
    rewards = np.concatenate([ep.rewards for ep in episodes_of(dataset)])
    assert ((rewards > 0) & (rewards < 1)).all()  # exp(-distance)
    assert dataset.recover_environment().spec.kwargs["reward_type"] == "dense"


# ---------------------------------------------------------------- MuJoCo


@needs_hopper
def test_mujoco_medium_dataset(minari_dir: Path) -> None:
    kwargs = {
        "n_episodes": 2,
        "max_episode_steps": 100,
        "n_ref_episodes": 1,
        "seed": 5,
        "behavior_dir": SHARED_BEHAVIOR,
    }
    dataset = make_mujoco_dataset("hopper", "medium", **kwargs)
    assert minari.load_dataset("sb3_adt/hopper-medium-v0").total_steps == dataset.total_steps
    assert dataset.observation_space.shape == (11,) and dataset.action_space.shape == (3,)
    assert dataset.total_episodes == 2
    assert_minari_layout(dataset)
    for episode in episodes_of(dataset):
        # An episode shorter than the time limit ended because the hopper fell.
        assert episode.truncations[-1] == (len(episode.rewards) == 100)
        assert episode.terminations[-1] == (len(episode.rewards) < 100)
    env = dataset.recover_environment(eval_env=True)
    assert env.spec.id == "Hopper-v5" and env.spec.max_episode_steps == 100
    assert dataset.recover_environment().spec.id == "Hopper-v5"
    assert_reference_scores(dataset)

    again = make_mujoco_dataset("hopper", "medium", dataset_id="sb3_adt/hopper-medium-again-v0", **kwargs)
    assert_same_data(dataset, again)


@needs_hopper
def test_mujoco_medium_expert_is_medium_plus_expert(minari_dir: Path) -> None:
    kwargs = {
        "n_episodes": 1,
        "max_episode_steps": 60,
        "ref_min_score": 0.0,
        "ref_max_score": 3000.0,
        "behavior_dir": SHARED_BEHAVIOR,
    }
    medium = make_mujoco_dataset("hopper", "medium", action_noise=0.1, **kwargs)
    expert = make_mujoco_dataset("hopper", "expert", action_noise=0.1, **kwargs)
    mixed = make_mujoco_dataset("hopper", "medium-expert", action_noise=0.1, **kwargs)
    assert mixed.spec.dataset_id == "sb3_adt/hopper-medium-expert-v0"
    assert mixed.total_episodes == 2
    assert mixed.total_steps == medium.total_steps + expert.total_steps
    mixed_episodes = episodes_of(mixed)
    np.testing.assert_array_equal(mixed_episodes[0].actions, episodes_of(medium)[0].actions)
    np.testing.assert_array_equal(mixed_episodes[1].actions, episodes_of(expert)[0].actions)
    assert mixed.storage.metadata["ref_max_score"] == 3000.0
    assert_minari_layout(mixed)


@pytest.mark.skipif(not WALKER_EXPERT.is_file(), reason="shared Walker2d expert policy not present")
def test_mujoco_old_expert_zip_loads(minari_dir: Path) -> None:
    # The rl-zoo3 zips were saved by an older SB3 with older spaces (behavior README).
    dataset = make_mujoco_dataset(
        "walker2d",
        "expert",
        n_episodes=1,
        max_episode_steps=50,
        n_ref_episodes=1,
        deterministic=True,
        behavior_dir=SHARED_BEHAVIOR,
    )
    assert dataset.observation_space.shape == (17,)
    assert dataset.recover_environment().spec.id == "Walker2d-v5"
    assert_reference_scores(dataset)


def test_mujoco_medium_replay_from_buffer(minari_dir: Path, tmp_path: Path) -> None:
    # A real Hopper-v5 stream with a short time limit: terminations (falls), timeouts, and an unfinished tail.
    env = gym.make("Hopper-v5", max_episode_steps=30)
    env.action_space.seed(0)
    rows: dict[str, list] = {k: [] for k in ("observations", "next_observations", "actions", "rewards", "dones")}
    rows["timeouts"] = []
    obs, _ = env.reset(seed=0)
    for _ in range(200):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(rows, (obs, next_obs, action, reward, terminated or truncated, truncated), strict=True):
            rows[key].append(value)
        obs = env.reset()[0] if terminated or truncated else next_obs
    arrays = {key: np.array(value) for key, value in rows.items()}
    arrays["observations"] = arrays["observations"].astype(np.float32)
    arrays["next_observations"] = arrays["next_observations"].astype(np.float32)
    assert not arrays["dones"][-1], "the synthetic buffer should end inside an episode"
    path = tmp_path / "replay.npz"
    np.savez(path, **arrays)

    dataset = make_mujoco_dataset(
        "hopper", "medium-replay", replay=path, ref_min_score=0.0, ref_max_score=1.0, behavior_dir=tmp_path
    )
    assert dataset.total_steps == 200
    assert_minari_layout(dataset)
    episodes = episodes_of(dataset)
    n_terminations = int((arrays["dones"] & ~arrays["timeouts"]).sum())
    assert sum(int(ep.terminations.sum()) for ep in episodes) == n_terminations
    assert sum(int(ep.truncations.sum()) for ep in episodes) == int(arrays["timeouts"].sum()) + 1
    assert episodes[-1].truncations[-1] and not episodes[-1].terminations.any()
    assert len(episodes) == int(arrays["dones"].sum()) + 1
    np.testing.assert_array_equal(np.concatenate([ep.actions for ep in episodes]), arrays["actions"])
    first_end = len(episodes[0].rewards)
    np.testing.assert_allclose(episodes[0].observations[-1], arrays["next_observations"][first_end - 1])


@pytest.mark.skipif(not (HOPPER_REPLAY.is_file() and HOPPER_EXPERT.is_file()), reason="shared buffer not present")
def test_mujoco_medium_replay_shared_buffer(minari_dir: Path) -> None:
    dataset = make_mujoco_dataset(
        "hopper", "medium-replay", ref_min_score=0.0, ref_max_score=3000.0, behavior_dir=SHARED_BEHAVIOR
    )
    assert dataset.total_steps == 120_000
    terminations = sum(int(ep.terminations.sum()) for ep in episodes_of(dataset))
    assert terminations == 1134  # the behavior README's count; the unfinished tail is one more episode
    assert dataset.total_episodes == 1135


def test_mujoco_missing_policy_is_a_clear_error(minari_dir: Path, tmp_path: Path, capsys) -> None:
    code = main(["mujoco", "--env", "hopper", "--level", "medium", "--behavior-dir", str(tmp_path), "--no-progress"])
    assert code == 2
    assert "--policy" in capsys.readouterr().err
    assert not minari.list_local_datasets()


# ---------------------------------------------------------------- stitching task


def test_stitch_env_registered() -> None:
    assert STITCH_ENV_ID in gym.registry
    env = gym.make(STITCH_ENV_ID)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs) and isinstance(env.action_space, gym.spaces.Box)
    np.testing.assert_array_equal(env.action_space.low, -1.0)
    np.testing.assert_array_equal(env.action_space.high, 1.0)
    assert np.linalg.norm(obs - POINT_A) < 0.1  # the evaluation start


def test_stitch_dataset(minari_dir: Path) -> None:
    dataset = make_stitch_dataset(n_episodes=60, seed=0, n_ref_episodes=5)
    loaded = minari.load_dataset("sb3_adt/stitch-v0")
    assert loaded.total_steps == dataset.total_steps == 60 * 20
    assert dataset.observation_space.shape == (2,) and dataset.action_space.shape == (2,)
    assert_minari_layout(dataset)
    episodes = episodes_of(dataset)
    assert all(not ep.terminations.any() and ep.truncations[-1] for ep in episodes)
    assert dataset.recover_environment().spec.kwargs["start"] == "both"
    assert_reference_scores(dataset)

    from_a = [ep for ep in episodes if np.linalg.norm(ep.observations[0] - POINT_A) < 0.2]
    from_d = [ep for ep in episodes if np.linalg.norm(ep.observations[0] - POINT_D) < 0.2]
    assert len(from_a) + len(from_d) == len(episodes) and from_a and from_d
    # From a, two kinds of trajectory: a->b->c and the a->f branch to the dead end f.
    a_to_f = [ep for ep in from_a if np.linalg.norm(ep.observations[-1] - POINT_F) < 0.3]
    a_to_c = [ep for ep in from_a if np.linalg.norm(ep.observations[-1] - POINT_C) < 0.3]
    assert a_to_f and a_to_c and len(a_to_f) + len(a_to_c) == len(from_a)
    # The d->b->e and a->b->c trajectories go through the shared middle state b; the a->f ones do not, and their
    # first move (up-right) differs from the a->b one (down-right).
    for episode in from_d + a_to_c:
        assert np.linalg.norm(episode.observations - POINT_B, axis=1).min() < 0.25
    for episode in a_to_f:
        assert np.linalg.norm(episode.observations - POINT_B, axis=1).min() > 0.8
        assert episode.actions[0, 1] > 0.5
    for episode in a_to_c:
        assert episode.actions[0, 1] < -0.5

    # The optimum from the evaluation start, reached in the real env by stitching a->b with b->e ...
    eval_env = dataset.recover_environment(eval_env=True)
    stitched_returns = []
    for seed in range(5):
        obs, _ = eval_env.reset(seed=seed)
        assert np.linalg.norm(obs - POINT_A) < 0.2
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = eval_env.step(stitched_policy(obs))
            total += reward
            done = terminated or truncated
        assert np.linalg.norm(obs - POINT_E) < 0.3
        stitched_returns.append(total)
    optimum = min(stitched_returns)
    assert optimum >= 10.0
    # ... is in no trajectory of the data that starts there (none reaches e), though the data do reach e from d.
    for episode in from_a:
        assert np.linalg.norm(episode.observations - POINT_E, axis=1).min() > 0.5
    assert max(float(ep.rewards.sum()) for ep in from_d) >= 0.9 * optimum
    # The trap for return conditioning: the best return from a in the data is the dead end's, well above a->b->c
    # and well below the optimum (and below the return DT is prompted with, the dataset's best).
    best_via_b = max(float(ep.rewards.sum()) for ep in a_to_c)
    best_via_f = min(float(ep.rewards.sum()) for ep in a_to_f)
    assert best_via_b < 0.15 * optimum
    assert 2 * best_via_b < best_via_f
    best_from_a = max(float(ep.rewards.sum()) for ep in from_a)
    assert best_from_a == max(float(ep.rewards.sum()) for ep in a_to_f) < 0.45 * optimum
    assert np.isclose(dataset.storage.metadata["ref_max_score"], np.mean(stitched_returns), atol=1.0)
    assert minari.get_normalized_score(dataset, np.array([best_from_a]))[0] < 0.45


def test_stitch_env_rewards() -> None:
    # Walk from a (no start noise) to each point and stay there: the reward per step of c, e, f and b.
    env = StitchEnv(start_noise=0.0)
    rewards = {}
    for name, point in (("c", POINT_C), ("e", POINT_E), ("f", POINT_F), ("b", POINT_B)):
        obs, _ = env.reset(seed=0)
        for _ in range(STITCH_EPISODE_STEPS):
            obs, reward, *_ = env.step(np.clip((point - obs) / env.step_size, -1.0, 1.0).astype(np.float32))
        assert np.linalg.norm(obs - point) < 1e-6
        rewards[name] = reward
    assert rewards == {"c": 0.1, "e": 1.0, "f": 0.25, "b": 0.0}
    with pytest.raises(ValueError):
        StitchEnv(start="f")


def test_stitch_same_seed_same_data(minari_dir: Path) -> None:
    first = make_stitch_dataset(n_episodes=10, seed=7, dataset_id="sb3_adt/stitch-a-v0", n_ref_episodes=1)
    second = make_stitch_dataset(n_episodes=10, seed=7, dataset_id="sb3_adt/stitch-b-v0", n_ref_episodes=1)
    other = make_stitch_dataset(n_episodes=10, seed=8, dataset_id="sb3_adt/stitch-c-v0", n_ref_episodes=1)
    assert_same_data(first, second)
    assert not np.array_equal(episodes_of(first)[0].actions, episodes_of(other)[0].actions)


# ---------------------------------------------------------------- overwrite and CLI


def test_refuses_overwrite(minari_dir: Path, capsys) -> None:
    make_stitch_dataset(n_episodes=4, seed=0, n_ref_episodes=1)
    with pytest.raises(DatasetExistsError, match="overwrite"):
        make_stitch_dataset(n_episodes=8, seed=0, n_ref_episodes=1)
    with pytest.raises(DatasetExistsError, match="overwrite"):
        make_pointmaze_dataset("umaze", n_steps=10, dataset_id="sb3_adt/stitch-v0")
    assert main(["stitch", "--episodes", "8"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert minari.load_dataset("sb3_adt/stitch-v0").total_episodes == 4  # nothing deleted

    make_stitch_dataset(n_episodes=8, seed=0, n_ref_episodes=1, overwrite=True)
    assert minari.load_dataset("sb3_adt/stitch-v0").total_episodes == 8
    assert main(["stitch", "--episodes", "6", "--overwrite"]) == 0
    assert minari.load_dataset("sb3_adt/stitch-v0").total_episodes == 6


def test_cli_pointmaze_and_list(minari_dir: Path, capsys) -> None:
    args = ["pointmaze", "--maze", "medium", "--steps", "400", "--episode-length", "200", "--seed", "2"]
    assert main([*args, "--ref-episodes", "1", "--no-progress"]) == 0
    dataset = minari.load_dataset("sb3_adt/pointmaze-medium-diverse-v0")
    assert dataset.total_steps == 400 and dataset.total_episodes == 2
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for recipe in ("pointmaze", "mujoco", "stitch", "pendulum"):
        assert recipe in out
    assert "sb3_adt/pointmaze-medium-diverse-v0" in out


def test_cli_rejects_unknown_recipe() -> None:
    with pytest.raises(SystemExit):
        main(["nope"])


def test_pendulum_recipe_via_cli(minari_dir: Path) -> None:
    pytest.importorskip("sb3_adt.datasets.pendulum")
    assert main(["pendulum", "--episodes", "2", "--dataset-id", "sb3_adt/pendulum-test-v0"]) == 0
    dataset = minari.load_dataset("sb3_adt/pendulum-test-v0")
    assert dataset.total_episodes == 2
    assert dataset.recover_environment().spec.id == "Pendulum-v1"
    assert callable(datasets.make_pendulum_dataset)


def test_the_weak_pendulum_controller_leaves_room_to_improve(minari_dir: Path) -> None:
    from sb3_adt.datasets.pendulum import make_pendulum_dataset

    args = ["pendulum", "--episodes", "6", "--max-noise", "2.0"]
    assert main([*args, "--controller", "pump", "--dataset-id", "sb3_adt/pendulum-pump-test-v0"]) == 0
    assert main([*args, "--dataset-id", "sb3_adt/pendulum-swing-test-v0"]) == 0
    returns = {}
    for name in ("pump", "swing"):
        dataset = minari.load_dataset(f"sb3_adt/pendulum-{name}-test-v0")
        returns[name] = np.mean([episode.rewards.sum() for episode in dataset.iterate_episodes()])
        assert dataset.total_episodes == 6
    # Energy pumping swings the pendulum up and through the top, but never holds it there: its best episodes stay
    # far below the swing-up controller's, whose reference max the data shares.
    assert returns["pump"] < returns["swing"] - 200
    assert "pump controller" in minari.load_dataset("sb3_adt/pendulum-pump-test-v0").storage.metadata["algorithm_name"]
    with pytest.raises(ValueError, match="controller must be one of"):
        make_pendulum_dataset("sb3_adt/pendulum-bad-v0", controller="pid")
    assert not (minari_dir / "sb3_adt" / "pendulum-bad-v0").exists()


def test_mujoco_trains_a_behavior_policy_when_none(minari_dir: Path, tmp_path: Path) -> None:
    # A target every policy reaches stops SAC at its first evaluation, still inside its random warm-up.
    train_kwargs = {"eval_freq": 300, "n_eval_episodes": 1, "learning_starts": 1000}
    kwargs = {
        "n_episodes": 1,
        "max_episode_steps": 30,
        "behavior_dir": tmp_path,
        "train_target_return": -1e9,
        "train_kwargs": train_kwargs,
        "ref_min_score": 0.0,
        "ref_max_score": 1.0,
    }
    medium = make_mujoco_dataset("hopper", "medium", **kwargs)
    assert medium.total_episodes == 1
    trained = sorted(p.name for p in tmp_path.glob("hopper-sac-*"))
    assert trained == ["hopper-sac-target-1e+09-seed0-replay.npz", "hopper-sac-target-1e+09-seed0.zip"]
    replay = make_mujoco_dataset("hopper", "medium-replay", **kwargs)  # reuses the trained files
    assert replay.total_steps == len(np.load(tmp_path / trained[0])["rewards"]) > 0
    assert_minari_layout(replay)


def test_a_recipe_called_again_with_the_same_arguments_returns_its_dataset(minari_dir: Path) -> None:
    """The README's snippets run twice: same arguments, same dataset (the same seed gives the same data)."""
    first = make_stitch_dataset(n_episodes=4, seed=0, n_ref_episodes=1)
    path = Path(first.storage.data_path) / "main_data.hdf5"
    stamp = path.stat().st_mtime_ns
    again = make_stitch_dataset(n_episodes=4, seed=0, n_ref_episodes=1)
    assert again.total_episodes == 4 and path.stat().st_mtime_ns == stamp  # found, not written again
    assert again.storage.metadata["sb3_adt_recipe"]["arguments"]["n_episodes"] == 4
    with pytest.raises(DatasetExistsError, match=r"made with n_episodes=4 \(now 5\).*overwrite=True"):
        make_stitch_dataset(n_episodes=5, seed=0, n_ref_episodes=1)


def test_default_behavior_files_are_looked_up_in_the_folder_the_environment_names(tmp_path, monkeypatch):
    from sb3_adt.datasets.mujoco import default_behavior_dir, default_behavior_file

    monkeypatch.delenv("SB3_ADT_BEHAVIOR_DIR", raising=False)
    assert default_behavior_dir() == Path("behavior")
    (tmp_path / "hopper-medium-sac.zip").write_bytes(b"")
    monkeypatch.setenv("SB3_ADT_BEHAVIOR_DIR", str(tmp_path))
    assert default_behavior_file("hopper", "medium") == tmp_path / "hopper-medium-sac.zip"
    assert default_behavior_file("hopper", "expert") is None
    # No replay buffer there: the error names the folder it looked in.
    with pytest.raises(FileNotFoundError, match=str(tmp_path)):
        make_mujoco_dataset("hopper", "medium-replay", dataset_id="test/no-replay-v0")


def test_a_timid_pendulum_controller_keeps_to_its_torque_limit(minari_dir: Path) -> None:
    from sb3_adt.datasets.pendulum import make_pendulum_dataset

    args = ["pendulum", "--episodes", "3", "--max-noise", "0.0", "--controller", "pump"]
    assert main([*args, "--torque-limit", "0.3", "--dataset-id", "sb3_adt/pendulum-timid-test-v0"]) == 0
    dataset = minari.load_dataset("sb3_adt/pendulum-timid-test-v0")
    actions = np.concatenate([episode.actions for episode in dataset.iterate_episodes()])
    # Bang-bang pumping clipped to the limit: every torque is +-0.3, none of the env's larger ones.
    np.testing.assert_allclose(np.abs(actions), 0.3, rtol=1e-6)
    assert "torques clipped to 0.3" in dataset.storage.metadata["algorithm_name"]
    for bad in (0.0, 2.5):
        with pytest.raises(ValueError, match="torque_limit must be in"):
            make_pendulum_dataset("sb3_adt/pendulum-bad-v0", torque_limit=bad)
    assert not (minari_dir / "sb3_adt" / "pendulum-bad-v0").exists()
