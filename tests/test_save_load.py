"""Saving and loading: atomic saves, complete checkpoints, exact resume, reproducibility, metadata, load errors."""

import io
import json
import os
import pathlib
import stat
import struct
import threading
import zipfile

import minari
import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_adt import DT, GADT, IQL, VADT
from sb3_adt.__main__ import main
from sb3_adt.common.save_util import METADATA_FILE, format_model_info, model_info, package_versions, saved_version

DATASET = "test/pendulum-mixed-v0"
# Dropout stays on (the default 0.1), so that torch's generator matters to the weights.
# The warm-up ends within the first call of N steps (at most N / 10), as exact resume across calls needs.
SMALL = dict(context_len=5, batch_size=16, warmup_steps=1, critic_steps=50, critic_batch_size=64,
             reward_scale=0.1, policy_kwargs=dict(d_model=32, n_layers=1), seed=0)  # fmt: skip
N, M = 10, 10
GADT_SMALL = dict(way_steps=5, critic_steps=20, batch_size=8, context_len=5, critic_net_arch=[16],
                  policy_kwargs=dict(d_model=16, n_layers=1), seed=0)  # fmt: skip


#: Zips written by sb3_adt 0.1.0 (tiny VADT and GADT models of a PointMaze UMaze dataset) and the actions they took
#: then, stateful over 12 steps on 2 envs: tests/data/legacy_0.1.0_actions.json.
LEGACY = pathlib.Path(__file__).parent / "data"


def differing(a, b) -> list[str]:
    """Names of the saved tensors and values (weights, optimizer states) in which two models differ."""
    out = []

    def compare(x, y, name):
        if isinstance(x, dict):
            if x.keys() != y.keys():
                out.append(name)
            for key in x.keys() & y.keys():
                compare(x[key], y[key], f"{name}.{key}")
        elif isinstance(x, (list, tuple)):
            if len(x) != len(y):
                out.append(name)
            for i, (u, v) in enumerate(zip(x, y, strict=False)):
                compare(u, v, f"{name}[{i}]")
        elif isinstance(x, th.Tensor):
            if not th.equal(x, y):
                out.append(name)
        elif x != y:
            out.append(name)

    params_a, params_b = a.get_parameters(), b.get_parameters()
    compare(params_a, params_b, "")
    for attr in ("num_timesteps", "_n_updates", "_critic_num_timesteps", "critic_pretrained"):
        compare(getattr(a, attr), getattr(b, attr), attr)
    return out


def critic_state(model) -> dict[str, th.Tensor]:
    return {key: value.clone() for key, value in model.policy.critic.state_dict().items()}


@pytest.fixture(scope="module")
def umaze_dataset(minari_root):
    """Three short random PointMaze episodes (goal dict observations), for G-ADT."""
    import gymnasium_robotics  # noqa: F401

    from helpers import make_dataset, random_rollouts

    dataset_id = "test/umaze-save-load-v0"
    if dataset_id not in minari.list_local_datasets():
        make_dataset(dataset_id, "PointMaze_UMaze-v3", random_rollouts("PointMaze_UMaze-v3", 3, 15, seed=7))
    return dataset_id


@pytest.fixture(scope="module")
def reference(pendulum_dataset, tmp_path_factory):
    """One uninterrupted learn(N + M), checkpointed by SB3's CheckpointCallback at N and N + M."""
    folder = tmp_path_factory.mktemp("checkpoints")
    model = VADT(dataset=DATASET, **SMALL)
    model.learn(N + M, callback=CheckpointCallback(save_freq=N, save_path=str(folder), name_prefix="vadt"))
    return model, folder


# ---- nothing lost ---------------------------------------------------------------------------------------------


def test_a_failed_save_leaves_the_previous_file_whole(reference, tmp_path):
    model, _ = reference
    path = tmp_path / "vadt.zip"
    model.save(path)
    before = path.read_bytes()
    # A real failure midway: SB3 cannot serialize a lock (it has opened the file for writing by then).
    model.lock = threading.Lock()
    try:
        with pytest.raises(TypeError, match="lock"):
            model.save(path)
        stream = io.BytesIO()
        with pytest.raises(TypeError, match="lock"):
            model.save(stream)
    finally:
        del model.lock
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["vadt.zip"], "no temporary file is left behind"
    assert stream.getvalue() == b"", "a stream gets no partial zip"
    assert not hasattr(model, "_rng_state")
    assert VADT.load(path).num_timesteps == N + M


def test_save_paths_like_sb3(reference, tmp_path):
    model, _ = reference
    model.save(str(tmp_path / "new" / "folder" / "vadt"))  # no suffix: .zip is appended, folders are made
    path = tmp_path / "new" / "folder" / "vadt.zip"
    assert sorted(os.listdir(path.parent)) == ["vadt.zip"]
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask, "the permissions of a file made by open()"
    stream = io.BytesIO()
    model.save(stream)
    stream.seek(0)
    with zipfile.ZipFile(stream) as from_stream, zipfile.ZipFile(path) as from_file:
        assert from_stream.namelist() == from_file.namelist()
    stream.seek(0)
    assert differing(VADT.load(stream), model) == []
    (tmp_path / "folder.zip").mkdir()
    with pytest.raises(IsADirectoryError, match="is a folder"):
        model.save(tmp_path / "folder.zip")


def test_a_checkpoint_holds_the_critic_the_optimizers_and_the_counters(reference):
    model, folder = reference
    assert sorted(os.listdir(folder)) == sorted([f"vadt_{N}_steps.zip", f"vadt_{N + M}_steps.zip"])
    last = VADT.load(folder / f"vadt_{N + M}_steps.zip")
    assert differing(last, model) == []
    params = last.get_parameters()
    assert {"policy", "policy.optimizer", "policy.critic.q_optimizer", "policy.critic.v_optimizer"} <= set(params)
    assert any(key.startswith("critic.") for key in params["policy"])
    for name in ("policy.optimizer", "policy.critic.q_optimizer", "policy.critic.v_optimizer"):
        assert params[name]["state"], f"{name} keeps its moments"
    assert (last.num_timesteps, last._n_updates) == (N + M, N + M)
    assert last.critic_pretrained and last._critic_num_timesteps == SMALL["critic_steps"]


def test_resuming_a_checkpoint_gives_the_weights_of_one_run(reference):
    model, folder = reference
    resumed = VADT.load(folder / f"vadt_{N}_steps.zip", dataset=DATASET)
    critic = critic_state(resumed)
    th.rand(100)  # whatever runs between load and learn does not matter: learn restores the saved state
    resumed.learn(M, reset_num_timesteps=False)
    assert differing(resumed, model) == []
    # The critic is restored, never pretrained again.
    assert resumed.critic_pretrained and resumed._critic_num_timesteps == SMALL["critic_steps"]
    for key, value in resumed.policy.critic.state_dict().items():
        assert th.equal(value, critic[key]), key


def test_separate_learn_calls_with_a_save_between_give_the_weights_of_one_run(reference, tmp_path):
    model, _ = reference
    first = VADT(dataset=DATASET, **SMALL).learn(N)
    first.save(tmp_path / "first.zip")
    del first
    resumed = VADT.load(tmp_path / "first.zip", dataset=DATASET)
    VADT(dataset=DATASET, **{**SMALL, "seed": 5})  # reseeds torch's global generator between load and learn
    resumed.learn(M, reset_num_timesteps=False)
    assert differing(resumed, model) == []


@pytest.mark.parametrize("algorithm", [GADT, DT, IQL], ids=lambda cls: cls.__name__)
def test_every_algorithm_resumes_exactly(algorithm, pendulum_dataset, umaze_dataset, tmp_path):
    """G-ADT (HIQL critic, goal sampler), DT (no critic) and IQL (MLP actor) resume like V-ADT."""
    dataset, kwargs = {
        GADT: (umaze_dataset, GADT_SMALL),
        DT: (DATASET, dict(context_len=5, batch_size=16, warmup_steps=5, policy_kwargs=dict(d_model=16, n_layers=1),
                           seed=0)),
        IQL: (DATASET, dict(critic_steps=20, batch_size=16, seed=0)),
    }[algorithm]  # fmt: skip
    model = algorithm(dataset=dataset, **kwargs)
    model.learn(2 * N, callback=CheckpointCallback(save_freq=N, save_path=str(tmp_path), name_prefix="model"))
    resumed = algorithm.load(tmp_path / f"model_{N}_steps.zip", dataset=dataset)
    th.rand(100)
    resumed.learn(N, reset_num_timesteps=False)
    assert differing(resumed, model) == []


def test_a_learning_rate_schedule_follows_progress_and_resumes(pendulum_dataset, tmp_path):
    kwargs = {**SMALL, "learning_rate": lambda progress: 1e-3 * progress, "warmup_steps": 1}
    model = VADT(dataset=DATASET, **kwargs)
    model.learn(N + M, callback=CheckpointCallback(save_freq=N, save_path=str(tmp_path), name_prefix="vadt"))
    # The last step ran at progress 1 - (N + M - 1) / (N + M).
    assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 / (N + M))
    resumed = VADT.load(tmp_path / f"vadt_{N}_steps.zip", dataset=DATASET).learn(M, reset_num_timesteps=False)
    assert differing(resumed, model) == []


# ---- reproducibility -------------------------------------------------------------------------------------------


def test_the_same_seed_gives_the_same_weights_and_returns(reference):
    model, _ = reference
    again = VADT(dataset=DATASET, **SMALL).learn(N + M)
    other = VADT(dataset=DATASET, **{**SMALL, "seed": 1}).learn(N + M)
    assert differing(again, model) == []
    assert all(
        not th.equal(a, b)
        for a, b in zip(other.policy.transformer.parameters(), model.policy.transformer.parameters(), strict=True)
    ), "another seed gives other weights"

    def returns(m):
        env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
        return evaluate_policy(m, env, n_eval_episodes=2, return_episode_rewards=True)[0]

    assert returns(again) == returns(model)


# ---- metadata --------------------------------------------------------------------------------------------------


def test_model_info_shows_the_seed_the_dataset_and_the_versions(reference, tmp_path, capsys):
    model, _ = reference
    path = tmp_path / "vadt.zip"
    model.save(path)
    info = model_info(path)
    assert info["algorithm"] == "VADT" and info["seed"] == 0 and info["dataset_id"] == DATASET
    assert info["versions"] == package_versions()
    assert set(info["versions"]) == {"sb3_adt", "stable_baselines3", "torch", "gymnasium", "minari", "numpy", "python"}
    assert info["num_timesteps"] == N + M and info["critic_num_timesteps"] == SMALL["critic_steps"]
    assert json.loads(zipfile.ZipFile(path).read(METADATA_FILE)) == info
    text = format_model_info(info)
    lines = [line.split() for line in text.splitlines()]
    assert ["dataset_id", DATASET] in lines and ["seed", "0"] in lines
    assert ["version", "torch", th.__version__] in lines

    main(["info", str(path)])
    assert capsys.readouterr().out.strip() == text
    main(["info", str(path), "--json"])
    assert json.loads(capsys.readouterr().out) == info
    with pytest.raises(SystemExit) as exit_info:
        main(["info", str(tmp_path / "missing.zip")])
    assert exit_info.value.code == 1 and "missing.zip" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # the demo's own arguments are untouched
        main(["--help"])
    assert "--critic-steps" in capsys.readouterr().out


def test_metadata_names_the_dataset_trained_on_last(saved, minari_root, tmp_path):
    from sb3_adt.datasets.pendulum import make_pendulum_dataset

    make_pendulum_dataset("test/pendulum-more-v0", n_episodes=3, seed=5)
    model = VADT.load(saved, dataset="test/pendulum-more-v0")
    model.save(tmp_path / "more.zip")
    assert model_info(tmp_path / "more.zip")["dataset_id"] == "test/pendulum-more-v0"


# ---- load errors -----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def saved(reference, tmp_path_factory):
    path = tmp_path_factory.mktemp("saved") / "vadt.zip"
    reference[0].save(path)
    return path


def check_refused(path, message, algorithm=VADT, error=ValueError):
    before = path.read_bytes() if path.exists() else None
    with pytest.raises(error, match=message) as info:
        algorithm.load(path)
    assert str(path) in str(info.value), "the error names the file"
    assert (path.read_bytes() if path.exists() else None) == before, "the file is untouched"


def test_load_of_a_missing_file(tmp_path):
    check_refused(tmp_path / "nowhere", "No model file", error=FileNotFoundError)


def test_load_of_a_file_that_is_not_a_zip(tmp_path):
    path = tmp_path / "notes.zip"
    path.write_text("not a model\n")
    check_refused(path, "is not a zip file")
    (tmp_path / "empty.zip").write_bytes(b"")
    check_refused(tmp_path / "empty.zip", "is empty")


def test_load_of_a_truncated_zip(saved, tmp_path):
    path = tmp_path / "vadt.zip"
    path.write_bytes(saved.read_bytes()[: saved.stat().st_size // 2])
    check_refused(path, "is truncated or corrupted")


def test_load_of_a_zip_with_a_damaged_member(saved, tmp_path):
    data = bytearray(saved.read_bytes())
    with zipfile.ZipFile(saved) as archive:
        member = archive.getinfo("policy.pth")
    # The member's bytes start after its local header (30 bytes, then the name and the extra field).
    name_len, extra_len = struct.unpack("<HH", data[member.header_offset + 26 : member.header_offset + 30])
    data[member.header_offset + 30 + name_len + extra_len + member.compress_size // 2] ^= 0xFF
    path = tmp_path / "vadt.zip"
    path.write_bytes(bytes(data))
    check_refused(path, "is corrupted")


def test_load_of_a_zip_that_is_not_a_model(tmp_path):
    path = tmp_path / "other.zip"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("readme.txt", "hello")
    check_refused(path, "no 'data' entry")


def test_load_of_a_stable_baselines3_zip(tmp_path):
    path = tmp_path / "ppo.zip"
    PPO("MlpPolicy", "Pendulum-v1", n_steps=64, batch_size=64).save(path)
    check_refused(path, "not an sb3_adt model")


@pytest.fixture(scope="module")
def gadt_zip(umaze_dataset, tmp_path_factory):
    path = tmp_path_factory.mktemp("gadt") / "gadt.zip"
    GADT(dataset=umaze_dataset, **{**GADT_SMALL, "critic_steps": 1}).save(path)
    return path


def test_load_of_another_algorithms_zip(gadt_zip, saved):
    check_refused(gadt_zip, "holds a GADT model, not a VADT: load it with GADT.load")
    check_refused(saved, "holds a VADT model, not a GADT", algorithm=GADT)
    with pytest.raises(ValueError, match="holds a GADT model"):
        VADT.load(io.BytesIO(gadt_zip.read_bytes()))
    assert GADT.load(gadt_zip).way_steps == 5


def test_a_zip_saved_without_metadata_still_loads(tmp_path):
    """Zips of an sb3_adt that wrote no sb3_adt.json (0.1.0): loaded, the algorithm checked by the policy's module."""
    path = tmp_path / "old.zip"
    with zipfile.ZipFile(LEGACY / "vadt_0.1.0.zip") as source, zipfile.ZipFile(path, "w") as target:
        for member in source.namelist():
            if member != METADATA_FILE:
                target.writestr(member, source.read(member))
    obs = {key: np.zeros(shape, np.float32) for key, shape in (("observation", 4), ("achieved_goal", 2),
                                                                 ("desired_goal", 2))}  # fmt: skip
    assert np.isfinite(VADT.load(path).predict(obs)[0]).all()
    check_refused(path, "another sb3_adt algorithm", algorithm=GADT)
    with pytest.raises(ValueError, match="has no 'sb3_adt.json'"):
        model_info(path)


@pytest.mark.parametrize("algorithm", [VADT, GADT])
def test_zips_of_0_1_0_load_with_their_layout_and_act_exactly_as_before(algorithm, tmp_path):
    """0.1.0 built goal states as [observation ; desired_goal] and had no embedding LayerNorm: loaded, saved again
    and loaded again, such a zip takes the very actions it took under 0.1.0."""
    record = json.loads((LEGACY / "legacy_0.1.0_actions.json").read_text())
    obs = {key: np.asarray(value, np.float32) for key, value in record["observations"].items()}
    path = LEGACY / f"{algorithm.__name__.lower()}_0.1.0.zip"
    assert saved_version(model_info(path)) == (0, 1, 0)
    model = algorithm.load(path)
    assert model.policy.state_keys == ("observation", "desired_goal")
    assert not any("embed_ln" in name for name in model.policy.state_dict())
    model.save(tmp_path / "again.zip")
    assert saved_version(model_info(tmp_path / "again.zip")) >= (0, 2, 0)
    for loaded in (model, algorithm.load(tmp_path / "again.zip")):
        state, actions = None, []
        for t in range(len(record[algorithm.__name__])):
            starts = np.array([t == 0] * 2)
            action, state = loaded.predict({key: value[t] for key, value in obs.items()}, state, episode_start=starts)
            actions.append(action)
        np.testing.assert_allclose(np.array(actions), np.array(record[algorithm.__name__]), rtol=0, atol=1e-6)


def zip_without_attribute(path: pathlib.Path, old: pathlib.Path, name: str) -> pathlib.Path:
    """A copy of a model zip without one saved attribute, as a zip saved before the attribute existed."""
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(old, "w") as target:
        for item in source.infolist():
            payload = source.read(item)
            if item.filename == "data":
                data = json.loads(payload)
                del data[name]
                payload = json.dumps(data).encode()
            target.writestr(item, payload)
    return old


@pytest.mark.parametrize("algorithm", [VADT, GADT], ids=lambda cls: cls.__name__)
def test_a_zip_saved_before_a_default_changed_trains_on_as_it_was_trained(
    algorithm, pendulum_dataset, umaze_dataset, tmp_path
):
    # segment_anchor became "end" (V-ADT, then G-ADT); a zip written before that was trained on drawn starts.
    dataset, settings = {VADT: (DATASET, SMALL), GADT: (umaze_dataset, GADT_SMALL)}[algorithm]
    path = tmp_path / "new.zip"
    algorithm("TransformerPolicy", dataset, **settings).learn(2).save(path)
    old = zip_without_attribute(path, tmp_path / "before.zip", "segment_anchor")
    assert algorithm.load(path, dataset=dataset).segment_anchor == "end"
    loaded = algorithm.load(old, dataset=dataset)
    assert loaded.segment_anchor == "start"
    loaded.learn(1, reset_num_timesteps=False)
    assert loaded._segment_sampler.anchor == "start"
    assert algorithm.load(old, segment_anchor="end").segment_anchor == "end"  # a keyword of load still wins


def acted(model, obs: dict[str, np.ndarray]) -> np.ndarray:
    """The actions ``model`` takes on 2 envs over the recorded steps of ``obs``, its context carried along."""
    state, actions = None, []
    for t in range(len(obs["observation"])):
        starts = np.array([t == 0] * 2)
        action, state = model.predict({key: value[t] for key, value in obs.items()}, state, episode_start=starts,
                                      deterministic=True)  # fmt: skip
        actions.append(action)
    return np.array(actions)


def test_a_gadt_zip_saved_before_context_without_actions_acts_with_its_past_actions(umaze_dataset, tmp_path):
    # context_actions became False for G-ADT; a zip written before that was trained, and must act, on its past
    # actions, so the policy it rebuilds has to see them (the same weights load either way).
    model = GADT("TransformerPolicy", umaze_dataset, **GADT_SMALL).learn(2)
    assert model.context_actions is False and model.policy.transformer.context_actions is False
    path = tmp_path / "new.zip"
    model.save(path)
    old = zip_without_attribute(path, tmp_path / "before.zip", "context_actions")
    loaded = GADT.load(old)
    assert loaded.context_actions is True and loaded.policy.transformer.context_actions is True
    assert GADT.load(old, context_actions=False).policy.transformer.context_actions is False
    record = json.loads((LEGACY / "legacy_0.1.0_actions.json").read_text())  # PointMaze UMaze steps, 2 envs
    obs = {key: np.asarray(value, np.float32) for key, value in record["observations"].items()}
    without, with_past = acted(GADT.load(path), obs), acted(loaded, obs)
    # The first step has no past action; every later one reads them, as the weights with the past actions do.
    np.testing.assert_array_equal(with_past[0], without[0])
    assert all(not np.allclose(with_past[t], without[t], rtol=0, atol=1e-6) for t in range(1, len(with_past)))
    np.testing.assert_array_equal(with_past, acted(GADT.load(path, context_actions=True), obs))


def test_a_gadt_zip_whose_policy_kwargs_set_the_past_actions_acts_as_it_was_trained(umaze_dataset, tmp_path):
    # Zips of the calls of before the argument was the one way (the gadt-noactions probe's): the attribute says
    # True, the policy_kwargs False, and the policy was built with the policy_kwargs'.
    model = GADT("TransformerPolicy", umaze_dataset, **GADT_SMALL).learn(2)
    path = tmp_path / "new.zip"
    model.save(path)
    both = tmp_path / "both.zip"
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(both, "w") as target:
        for item in source.infolist():
            payload = source.read(item)
            if item.filename == "data":
                data = json.loads(payload)
                data["context_actions"] = True
                data["policy_kwargs"] = {**data["policy_kwargs"], "context_actions": False}
                payload = json.dumps(data).encode()
            target.writestr(item, payload)
    loaded = GADT.load(both)
    assert loaded.context_actions is False and loaded.policy.transformer.context_actions is False
    assert "context_actions" not in loaded.policy_kwargs
    record = json.loads((LEGACY / "legacy_0.1.0_actions.json").read_text())
    obs = {key: np.asarray(value, np.float32) for key, value in record["observations"].items()}
    np.testing.assert_array_equal(acted(loaded, obs), acted(GADT.load(path), obs))
