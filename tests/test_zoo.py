"""rl-zoo3 integration: the algorithms in ALGOS, the YAML files, and train then enjoy through rl-zoo3's scripts."""

import inspect
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from sb3_adt.zoo import ZOO_CONFIGS, register_algorithms

CONFIGS = sorted(ZOO_CONFIGS.glob("**/*.yml"))
# rl-zoo3's own keys, consumed by its ExperimentManager before the model is built.
ZOO_KEYS = {"n_timesteps", "policy", "n_envs", "normalize", "env_wrapper", "env_kwargs", "callback", "frame_stack"}


def test_register_algorithms_adds_them_to_rl_zoo3():
    import rl_zoo3

    added = register_algorithms()
    assert {"vadt", "dt", "iql"} <= set(added)
    for name, cls in added.items():
        assert rl_zoo3.ALGOS[name] is cls


@pytest.mark.parametrize("path", CONFIGS, ids=[str(p.relative_to(ZOO_CONFIGS)) for p in CONFIGS])
def test_configs_parse_safely_and_name_real_arguments(path):
    algos = register_algorithms()
    algo = path.stem.split("_")[0]
    if algo not in algos:
        pytest.skip(f"{algo} is not available")
    cls = algos[algo]
    accepted = set()
    for klass in cls.__mro__:
        if "__init__" in klass.__dict__:
            accepted |= set(inspect.signature(klass.__init__).parameters)
    config = yaml.safe_load(path.read_text())
    assert config, path
    for env_id, hyperparams in config.items():
        assert isinstance(hyperparams["dataset"], str) and hyperparams["n_timesteps"] > 0, env_id
        unknown = set(hyperparams) - ZOO_KEYS - accepted
        assert not unknown, f"{path.name} [{env_id}]: {sorted(unknown)} are not arguments of {cls.__name__}"
        assert isinstance(hyperparams.get("policy_kwargs", {}), dict)  # a string would be eval()'d by rl-zoo3
        assert hyperparams["policy"] in cls.policy_aliases


def test_paper_values_in_configs():
    vadt = yaml.safe_load((ZOO_CONFIGS / "vadt.yml").read_text())
    assert vadt["Hopper-v5"]["context_len"] == 20 and vadt["Hopper-v5"]["value_prompt_scale"] == 0.001
    assert vadt["AntMaze_UMaze-v5"]["beta"] == 1.0 and vadt["AntMaze_Large_Diverse_GR-v5"]["beta"] == 6.0
    alt = yaml.safe_load((ZOO_CONFIGS / "vadt_antmaze_alt.yml").read_text())
    assert [alt[k]["beta"] for k in alt] == [3.0, 6.0, 15.0]
    # The paper draws segment starts; V-ADT's default draws ends (see its docs page).
    assert {vadt[k]["segment_anchor"] for k in vadt} == {alt[k]["segment_anchor"] for k in alt} == {"start"}
    gadt = yaml.safe_load((ZOO_CONFIGS / "gadt.yml").read_text())
    assert gadt["AntMaze_UMaze-v5"]["context_len"] == 10 and gadt["AntMaze_UMaze-v5"]["way_steps"] == 30
    assert gadt["FrankaKitchen-v1"]["way_steps"] == 20 and gadt["AntMaze_UMaze-v5"]["n_timesteps"] == 100_000
    assert {gadt[k]["segment_anchor"] for k in gadt} == {"start"}  # the paper's; GADT's default draws ends
    assert {gadt[k]["context_actions"] for k in gadt} == {True}  # the paper's; GADT's default leaves them out


def _zoo(args, cwd, minari_root):
    env = {**os.environ, "MINARI_DATASETS_PATH": str(minari_root), "SB3_ADT_TEST_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "sb3_adt.zoo", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)  # fmt: skip


@pytest.mark.parametrize("algo", ["vadt", "dt"])
def test_train_then_enjoy_through_rl_zoo3(algo, pendulum_dataset, minari_root, tmp_path):
    logs = tmp_path / "logs"
    params = ["dataset:'test/pendulum-mixed-v0'", "batch_size:8", "context_len:4", "warmup_steps:2",
              "policy_kwargs:dict(d_model=16, n_layers=1)"]  # fmt: skip
    if algo == "vadt":
        params.append("critic_steps:10")
    train = _zoo(["train", "--algo", algo, "--env", "Pendulum-v1", "-conf", str(ZOO_CONFIGS / "cpu" / f"{algo}.yml"),
                  "-f", str(logs), "-n", "12", "--eval-freq", "6", "--eval-episodes", "1", "--num-threads", "1",
                  "--seed", "0", "-params", *params], tmp_path, minari_root)  # fmt: skip
    assert train.returncode == 0, train.stdout[-3000:] + train.stderr[-3000:]
    run = logs / algo / "Pendulum-v1_1"
    assert (run / "Pendulum-v1.zip").is_file() and (run / "evaluations.npz").is_file()
    assert "test/pendulum-mixed-v0" in (run / "Pendulum-v1" / "config.yml").read_text()  # the saved dataset id
    enjoy = _zoo(["enjoy", "--algo", algo, "--env", "Pendulum-v1", "-f", str(logs), "--no-render", "-n", "201",
                  "--num-threads", "1"], tmp_path, minari_root)  # fmt: skip
    assert enjoy.returncode == 0, enjoy.stdout[-3000:] + enjoy.stderr[-3000:]
    assert "Episode Reward" in enjoy.stdout and "Mean reward" in enjoy.stdout


def test_usage_without_command():
    out = subprocess.run([sys.executable, "-m", "sb3_adt.zoo"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "train" in out.stdout and Path(ZOO_CONFIGS).is_dir()


def test_the_launcher_runs_at_one_thread_and_evaluates_within_the_budget():
    from sb3_adt.zoo.launcher import zoo_arguments

    train = zoo_arguments("train", ["--algo", "vadt", "--env", "Pendulum-v1", "-conf", "zoo_configs/cpu/vadt.yml"])
    assert train[train.index("--num-threads") + 1] == "1"
    steps = yaml.safe_load((ZOO_CONFIGS / "cpu" / "vadt.yml").read_text())["Pendulum-v1"]["n_timesteps"]
    assert steps < 25_000  # below rl-zoo3's default --eval-freq: without ours it would never evaluate
    assert int(train[train.index("--eval-freq") + 1]) == steps // 5
    given = zoo_arguments("train", ["--algo", "vadt", "--env", "Pendulum-v1", "--num-threads", "2", "--eval-freq", "7"])
    assert given.count("--num-threads") == 1 and given.count("--eval-freq") == 1
    assert zoo_arguments("enjoy", ["--algo", "vadt"])[-2:] == ["--num-threads", "1"]


def test_an_rl_zoo3_normalize_is_refused_before_training(tmp_path, capsys):
    """rl-zoo3's normalize: true wraps the env in VecNormalize, whose observations the model normalizes again."""
    from sb3_adt.zoo.launcher import check_no_normalize, main

    config = tmp_path / "vadt.yml"
    hyperparams = yaml.safe_load((ZOO_CONFIGS / "cpu" / "vadt.yml").read_text())["Pendulum-v1"]
    config.write_text(yaml.safe_dump({"Pendulum-v1": {**hyperparams, "normalize": True}}))
    train = ["train", "--algo", "vadt", "--env", "Pendulum-v1", "-conf", str(config), "-f", str(tmp_path / "logs")]
    assert main(train) == 2
    assert "`normalize` in" in capsys.readouterr().err and not (tmp_path / "logs").exists()
    with pytest.raises(ValueError, match=r"`-params normalize:True` .*VecNormalize.*normalized twice"):
        check_no_normalize(["--env", "Pendulum-v1", "-params", "batch_size:8", "normalize:True"])
    check_no_normalize(["--env", "Pendulum-v1", "-params", "normalize:False"])


def test_the_configs_ship_inside_the_package():
    """A wheel has no checkout: the configs live in the package, and -conf finds them by their repository path."""
    import configparser

    import sb3_adt
    from sb3_adt.zoo.launcher import shipped_config

    package = Path(sb3_adt.__file__).resolve().parent
    assert Path(ZOO_CONFIGS).resolve().is_relative_to(package.parent) and (ZOO_CONFIGS / "cpu" / "vadt.yml").is_file()
    assert str(ZOO_CONFIGS).startswith(str(package))
    setup = configparser.ConfigParser()
    setup.read(package.parent / "setup.cfg")
    assert "configs/*.yml" in setup["options.package_data"]["sb3_adt.zoo"]
    assert Path(shipped_config("zoo_configs/cpu/vadt.yml")).is_file()
    assert Path(shipped_config("cpu/vadt.yml")).is_file()
