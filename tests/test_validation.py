"""
Bad input fails at construction with a message that names the problem and the fix: spaces the policy cannot take
(dataset and env), goal algorithms without goals, absent datasets, and every hyperparameter out of its range.
"""

import math

import gymnasium as gym
import minari
import numpy as np
import pytest
import yaml
from gymnasium import spaces
from minari.data_collector import EpisodeBuffer

from sb3_adt import DT, GADT, IQL, VADT, DatasetNotFoundError
from sb3_adt.benchmark.runner import build_kwargs
from sb3_adt.benchmark.suites import ALGORITHMS, SUITES, algorithm_applies, import_object
from sb3_adt.common.transformer import CausalTransformer
from sb3_adt.common.validation import check_int, check_net_arch, check_range
from sb3_adt.critics.hiql import HIQLCritic
from sb3_adt.critics.iql import IQLCritic
from sb3_adt.hiql import HIQL
from sb3_adt.zoo import ZOO_CONFIGS, register_algorithms

#: Not present in the test storage: an argument error must come from the check, before any data is read.
ABSENT = "test/absent-v0"
PENDULUM = "test/pendulum-mixed-v0"
TINY = dict(policy_kwargs=dict(d_model=16, n_layers=1), critic_net_arch=[16], batch_size=8, critic_batch_size=8)
IMAGE = spaces.Box(0, 255, (8, 8, 3), np.uint8)
ACTIONS = spaces.Box(-1.0, 1.0, (1,), np.float32)


def make_spaces_dataset(
    dataset_id: str, observations: np.ndarray, observation_space: spaces.Space, action_space: spaces.Space = ACTIONS
) -> minari.MinariDataset:
    """A real two-episode Minari dataset with the given observation and action spaces."""
    n = len(observations) - 1
    actions = np.stack([action_space.sample() for _ in range(n)])
    buffers = [
        EpisodeBuffer(observations=observations, actions=actions, rewards=[0.0] * n, terminations=[False] * n,
                      truncations=[False] * (n - 1) + [True], infos={})
        for _ in range(2)
    ]  # fmt: skip
    return minari.create_dataset_from_buffers(
        dataset_id=dataset_id, buffer=buffers, observation_space=observation_space, action_space=action_space,
        algorithm_name="random", author="tests", author_email="tests@example.org", description="spaces",
        code_permalink="https://example.org/tests", data_format="hdf5",
    )  # fmt: skip


def pendulum_with(observation_space: spaces.Space, observation: object) -> gym.Env:
    """The real Pendulum env whose observations are replaced by ``observation`` (of ``observation_space``)."""
    return gym.wrappers.TransformObservation(gym.make("Pendulum-v1"), lambda _: observation, observation_space)


# ---- spaces: dataset path and env path ------------------------------------------------------------------------


def test_image_dataset_is_refused(minari_root):
    make_spaces_dataset("test/images-v0", np.zeros((6, 8, 8, 3), np.uint8), IMAGE)
    with pytest.raises(ValueError, match=r"Dataset 'test/images-v0' has image observations.*flat vector.*[Ee]ncode"):
        VADT(dataset="test/images-v0")


@pytest.mark.parametrize(
    "space, observations",
    [(spaces.Discrete(5), np.arange(6) % 5), (spaces.MultiDiscrete([3, 4]), np.zeros((6, 2), np.int64))],
    ids=["discrete", "multidiscrete"],
)
def test_discrete_observation_dataset_is_refused(minari_root, space, observations):
    dataset_id = f"test/{type(space).__name__.lower()}-obs-v0"
    make_spaces_dataset(dataset_id, observations, space)
    with pytest.raises(ValueError, match=rf"Dataset '{dataset_id}' has observation space {type(space).__name__}.*"
                                         r"takes Box \(vector\) observations.*One-hot encode"):  # fmt: skip
        VADT(dataset=dataset_id)


def test_unbounded_action_dataset_is_refused(minari_root):
    unbounded = spaces.Box(-np.inf, np.inf, (1,), np.float32)
    make_spaces_dataset("test/unbounded-v0", np.zeros((6, 3), np.float32), spaces.Box(-1, 1, (3,)), unbounded)
    with pytest.raises(ValueError, match="unbounded action space .* bounds must be finite"):
        VADT(dataset="test/unbounded-v0")


@pytest.mark.parametrize("with_dataset", [False, True], ids=["env-only", "env-and-dataset"])
def test_env_with_images_or_discrete_spaces_is_refused(pendulum_dataset, with_dataset):
    dataset = dict(dataset=PENDULUM) if with_dataset else {}
    # The env's own spaces are checked before they are compared with the dataset's.
    with pytest.raises(ValueError, match=r"The env has image observations.*flat vector"):
        VADT(env=pendulum_with(IMAGE, np.zeros((8, 8, 3), np.uint8)), **dataset)
    with pytest.raises(ValueError, match=r"The env has observation space Discrete\(5\).*One-hot encode"):
        VADT(env=pendulum_with(spaces.Discrete(5), 0), **dataset)
    with pytest.raises(ValueError, match="The env has action space Discrete.*only continuous Box action spaces"):
        VADT(env=gym.make("CartPole-v1"), **dataset)


@pytest.mark.parametrize("cls", [GADT, HIQL])
def test_goal_algorithms_refuse_an_env_without_goals(cls):
    # The dataset path is tests/test_gadt.py::test_needs_goal_observations.
    with pytest.raises(ValueError, match=r"The env has observation space Box.*needs goal dict observations.*V-ADT"):
        cls(env=gym.make("Pendulum-v1"))


def test_absent_dataset_id_says_how_to_get_it(minari_root):
    # The algorithms look the id up before flattening (the OfflineData path is tests/test_data.py).
    how = rf"'{ABSENT}' is not in the local Minari storage .*minari download {ABSENT}.*download=True.*sb3_adt.datasets"
    with pytest.raises(DatasetNotFoundError, match=how):
        VADT(dataset=ABSENT)


def test_an_env_id_in_the_dataset_argument_says_where_the_env_goes(minari_root):
    """SB3's habit, VADT("TransformerPolicy", "Pendulum-v1"), reported only a missing Minari dataset."""
    with pytest.raises(DatasetNotFoundError, match=r"'Pendulum-v1' is a Gymnasium env id, not a Minari dataset.*"
                                                   r"second argument .* is the dataset.*env goes in env="):  # fmt: skip
        VADT("TransformerPolicy", "Pendulum-v1")


# ---- hyperparameters: checked at construction, before any data is read -------------------------------------

BAD_ARGUMENTS = [
    (VADT, dict(context_len=0), ValueError, r"context_len must be an integer >= 1, got 0"),
    (VADT, dict(context_len=2.0), TypeError, r"context_len must be an integer >= 1, got 2.0 \(float\)"),
    (VADT, dict(batch_size=0), ValueError, r"batch_size must be an integer >= 1, got 0"),
    (VADT, dict(critic_batch_size=-4), ValueError, r"critic_batch_size must be an integer >= 1, got -4"),
    (VADT, dict(learning_rate=-1e-4), ValueError, r"learning_rate must be > 0, got -0.0001"),
    (VADT, dict(learning_rate="1e-4"), TypeError, r"learning_rate must be a number > 0 or a schedule, got '1e-4'"),
    (VADT, dict(warmup_steps=-1), ValueError, r"warmup_steps must be an integer >= 0, got -1"),
    (VADT, dict(max_grad_norm=0.0), ValueError, r"max_grad_norm must be > 0, got 0.0"),
    (VADT, dict(critic_steps=-1), ValueError, r"critic_steps must be an integer >= 0, got -1"),
    (VADT, dict(critic_steps=1e4), TypeError, r"critic_steps must be an integer >= 0, got 10000.0 \(float\)"),
    (VADT, dict(reward_scale=math.nan), ValueError, r"reward_scale must be a finite number, got nan"),
    (VADT, dict(reward_shift=math.inf), ValueError, r"reward_shift must be a finite number, got inf"),
    (VADT, dict(beta=-1.0), ValueError, r"beta must be > 0, got -1.0"),
    (VADT, dict(beta=math.nan), ValueError, r"beta must be > 0, got nan"),
    (VADT, dict(value_prompt_scale=0.0), ValueError, r"value_prompt_scale must be > 0, got 0.0"),
    (VADT, dict(weight_clip=0.0), ValueError, r"weight_clip must be > 0, got 0.0"),
    (VADT, dict(gamma=0.0), ValueError, r"gamma must be in \(0, 1\], got 0.0"),
    (VADT, dict(gamma=1.01), ValueError, r"gamma must be in \(0, 1\], got 1.01"),
    (VADT, dict(expectile=1.0), ValueError, r"expectile must be in \(0, 1\), got 1.0"),
    (VADT, dict(expectile=0.0), ValueError, r"expectile must be in \(0, 1\), got 0.0"),
    (VADT, dict(critic_learning_rate=0.0), ValueError, r"critic_learning_rate must be > 0, got 0.0"),
    (VADT, dict(critic_polyak=0.0), ValueError, r"critic_polyak must be in \(0, 1\], got 0.0"),
    (VADT, dict(critic_polyak=1.5), ValueError, r"critic_polyak must be in \(0, 1\], got 1.5"),
    (VADT, dict(critic_net_arch=[64, 0]), ValueError, r"every layer size of critic_net_arch must be .*>= 1, got 0"),
    (VADT, dict(critic_net_arch=256), TypeError, r"critic_net_arch must be a list of layer sizes"),
    (DT, dict(return_scale=-0.001), ValueError, r"return_scale must be > 0, got -0.001"),
    (DT, dict(target_return=math.inf), ValueError, r"target_return must be a finite number, got inf"),
    (DT, dict(context_len=0), ValueError, r"context_len must be an integer >= 1, got 0"),
    (IQL, dict(beta=0.0), ValueError, r"beta must be > 0, got 0.0"),
    (IQL, dict(expectile=1.2), ValueError, r"expectile must be in \(0, 1\), got 1.2"),
    (IQL, dict(max_grad_norm=-1.0), ValueError, r"max_grad_norm must be > 0, got -1.0"),
    (GADT, dict(way_steps=0), ValueError, r"way_steps must be an integer >= 1, got 0"),
    (GADT, dict(way_steps=2.5), TypeError, r"way_steps must be an integer >= 1, got 2.5 \(float\)"),
    (GADT, dict(gamma=1.0), ValueError, r"gamma must be in \(0, 1\) for the geometric goal offset, got 1.0"),
    (GADT, dict(beta=-1.0), ValueError, r"beta must be > 0, got -1.0"),
    (GADT, dict(high_level_beta=0.0), ValueError, r"high_level_beta must be > 0, got 0.0"),
    (GADT, dict(weight_clip=-1.0), ValueError, r"weight_clip must be > 0, got -1.0"),
    (GADT, dict(goal_radius=0.0), ValueError, r"goal_radius must be > 0, got 0.0"),
    (GADT, dict(expectile=1.5), ValueError, r"expectile must be in \(0, 1\), got 1.5"),
    (GADT, dict(critic_learning_rate=-1.0), ValueError, r"critic_learning_rate must be > 0, got -1.0"),
    (GADT, dict(critic_polyak=0.0), ValueError, r"critic_polyak must be in \(0, 1\], got 0.0"),
    (GADT, dict(high_level_net_arch=[0]), ValueError, r"every layer size of high_level_net_arch .*>= 1, got 0"),
    (GADT, dict(critic_net_arch=[512, -1]), ValueError, r"every layer size of critic_net_arch .*>= 1, got -1"),
    (GADT, dict(prompt_space="latent"), ValueError, r"prompt_space must be one of 'observation', 'goal', got 'latent'"),
    (GADT, dict(low_level_loss="mse"), ValueError, r"low_level_loss must be one of 'awr', 'regression', got 'mse'"),
    (HIQL, dict(way_steps=-3), ValueError, r"way_steps must be an integer >= 1, got -3"),
    (HIQL, dict(batch_size=0), ValueError, r"batch_size must be an integer >= 1, got 0"),
]


@pytest.mark.parametrize(
    "cls, kwargs, error, match", BAD_ARGUMENTS, ids=[f"{c.__name__}-{next(iter(k))}" for c, k, _, _ in BAD_ARGUMENTS]
)
def test_bad_hyperparameters_are_refused_before_reading_data(minari_root, cls, kwargs, error, match):
    # The absent id: without the check, construction would fail on the dataset instead.
    with pytest.raises(error, match=match):
        cls(dataset=ABSENT, **kwargs)


BAD_POLICY_KWARGS = [
    (VADT, dict(d_model=30, n_heads=4), r"d_model must be divisible by n_heads, got d_model=30 and n_heads=4"),
    (VADT, dict(n_heads=0), r"n_heads must be an integer >= 1, got 0"),
    (VADT, dict(n_layers=0), r"n_layers must be an integer >= 1, got 0"),
    (VADT, dict(d_model=0), r"d_model must be an integer >= 1, got 0"),
    (VADT, dict(dropout=1.0), r"dropout must be in \[0, 1\), got 1.0"),
    (VADT, dict(dropout=-0.1), r"dropout must be in \[0, 1\), got -0.1"),
    (VADT, dict(weight_decay=-1e-4), r"weight_decay must be >= 0, got -0.0001"),
    (VADT, dict(tokens_per_step=4), r"tokens_per_step must be 2 or 3, got 4"),
    (DT, dict(max_timestep=0), r"max_timestep must be an integer >= 1, got 0"),
    (IQL, dict(net_arch=[256, -1]), r"every layer size of net_arch must be an integer >= 1, got -1"),
]


@pytest.mark.parametrize(
    "cls, policy_kwargs, match",
    BAD_POLICY_KWARGS,
    ids=[f"{c.__name__}-{next(iter(k))}" for c, k, _ in BAD_POLICY_KWARGS],
)
def test_bad_policy_kwargs_are_refused(pendulum_dataset, cls, policy_kwargs, match):
    extra = dict(critic_net_arch=[16]) if cls is not DT else {}
    with pytest.raises(ValueError, match=match):
        cls(dataset=PENDULUM, policy_kwargs=dict(policy_kwargs), **extra)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: IQLCritic(3, 1, tau=1.0), r"tau must be in \(0, 1\), got 1.0"),
        (lambda: IQLCritic(3, 1, gamma=0.0), r"gamma must be in \(0, 1\], got 0.0"),
        (lambda: IQLCritic(3, 1, polyak=-0.1), r"polyak must be in \(0, 1\], got -0.1"),
        (lambda: IQLCritic(3, 1, learning_rate=0.0), r"learning_rate must be > 0, got 0.0"),
        (lambda: IQLCritic(3, 1, net_arch=[0]), r"every layer size of net_arch must be an integer >= 1, got 0"),
        (lambda: IQLCritic(0, 1), r"state_dim must be an integer >= 1, got 0"),
        (lambda: IQLCritic(3, 0), r"action_dim must be an integer >= 1, got 0"),
        (lambda: HIQLCritic(4, 2, 4, expectile=0.0), r"expectile must be in \(0, 1\), got 0.0"),
        (lambda: HIQLCritic(4, 2, 4, gamma=2.0), r"gamma must be in \(0, 1\], got 2.0"),
        (lambda: HIQLCritic(4, 2, 4, polyak=0.0), r"polyak must be in \(0, 1\], got 0.0"),
        (lambda: HIQLCritic(4, 2, 4, high_level_beta=-1.0), r"high_level_beta must be > 0, got -1.0"),
        (lambda: HIQLCritic(4, 2, 4, weight_clip=0.0), r"weight_clip must be > 0, got 0.0"),
        (lambda: HIQLCritic(4, 0, 4), r"goal_dim must be an integer >= 1, got 0"),
        (lambda: HIQLCritic(4, 2, 4, net_arch=[0]), r"every layer size of net_arch must be an integer >= 1, got 0"),
        (lambda: HIQLCritic(4, 2, 4, high_level_net_arch=[8, 0]), r"every layer size of high_level_net_arch .* 0"),
        (lambda: HIQLCritic(4, 2, 4, learning_rate=-1.0), r"learning_rate must be > 0, got -1.0"),
        # The transformer on its own (the algorithms derive these from the spaces, or check them first).
        (lambda: CausalTransformer(0, 1, 2), r"state_dim must be an integer >= 1, got 0"),
        (lambda: CausalTransformer(3, -1, 2), r"prompt_dim must be an integer >= 0, got -1"),
        (lambda: CausalTransformer(3, 1, 0), r"action_dim must be an integer >= 1, got 0"),
        (lambda: CausalTransformer(3, 1, 2, context_len=0), r"context_len must be an integer >= 1, got 0"),
    ],
)
def test_critics_and_transformer_check_their_arguments(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_valid_edge_values_are_accepted(pendulum_dataset):
    model = VADT(
        dataset=PENDULUM, gamma=1.0, critic_polyak=1.0, critic_steps=0, warmup_steps=0, max_grad_norm=math.inf,
        learning_rate=lambda progress: 1e-4 * progress, context_len=1, expectile=0.5, batch_size=1,
        policy_kwargs=dict(d_model=8, n_heads=4, n_layers=1, dropout=0.0, weight_decay=0.0), critic_net_arch=[8],
    )  # fmt: skip
    model.learn(2)
    assert model.num_timesteps == 2 and model.policy.transformer.context_len == 1
    dt = DT(dataset=PENDULUM, target_return=-100.0, context_len=np.int64(3), policy_kwargs=TINY["policy_kwargs"])
    assert dt.policy.transformer.context_len == 3


def test_check_helpers_reject_nan_bools_and_name_the_range():
    with pytest.raises(ValueError, match=r"x must be in \[0, 1\), got nan"):
        check_range("x", math.nan, 0.0, 1.0, high_open=True)
    with pytest.raises(TypeError, match=r"n must be an integer >= 1, got True \(bool\)"):
        check_int("n", True)
    with pytest.raises(TypeError, match=r"lr must be a number > 0, got None"):
        check_range("lr", None, 0.0, low_open=True)
    with pytest.raises(TypeError, match="list of layer sizes"):
        check_net_arch("net_arch", "256,256")
    check_range("x", 1.0, 0.0, 1.0, low_open=True)  # the closed end is valid
    check_int("n", np.int32(0), 0)
    check_net_arch("net_arch", (64, np.int64(32)))


# ---- the shipped configurations pass the checks ----------------------------------------------------------------

ZOO_KEYS = {"n_timesteps", "policy", "n_envs", "normalize", "env_wrapper", "env_kwargs", "callback", "frame_stack"}


def test_zoo_configs_and_benchmark_grid_pass_the_argument_checks(minari_root):
    algos = register_algorithms()
    calls = []
    for path in sorted(ZOO_CONFIGS.glob("**/*.yml")):
        cls = algos.get(path.stem.split("_")[0])
        for hyperparams in (yaml.safe_load(path.read_text()) or {}).values():
            if cls is not None:
                kwargs = {k: v for k, v in hyperparams.items() if k not in ZOO_KEYS | {"dataset", "policy_kwargs"}}
                calls.append((f"{path.name}", cls, kwargs))
    for suite_name, suite in SUITES.items():
        for name, spec in ALGORITHMS.items():
            for dataset in suite.datasets.values():
                if algorithm_applies(name, dataset) and not spec.peer:
                    kwargs = build_kwargs(suite, name, dataset, 0)
                    kwargs.pop("policy_kwargs")
                    calls.append((f"{suite_name}/{name}", import_object(spec.path), kwargs))
    assert len(calls) > 10
    for where, cls, kwargs in calls:
        try:
            cls(dataset=ABSENT, **kwargs)
        except DatasetNotFoundError:
            continue  # every argument passed, so the only error left is the absent dataset
        except (TypeError, ValueError) as error:
            pytest.fail(f"{where}: {error}")
        pytest.fail(f"{where}: constructed without its dataset")
