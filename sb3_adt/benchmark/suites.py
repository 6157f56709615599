"""
What the benchmark runs: the algorithms (and the paper's ablations) by name, the datasets (made locally with the
recipes of :mod:`sb3_adt.datasets`) and the suites, each a grid of (algorithm, dataset) with one budget.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import minari

from sb3_adt.common.datasets import OfflineData


@dataclass(frozen=True)
class AlgorithmSpec:
    """
    An algorithm of the benchmark: a class (by import path, so that workers import it) and its arguments.

    :param path: ``"module:Class"``
    :param kwargs: constructor arguments on top of the dataset's domain settings
    :param policy_kwargs: policy arguments on top of the suite's architecture
    :param uses_critic: whether ``critic_steps`` applies
    :param uses_transformer: whether the suite's transformer architecture applies
    :param description: one line for the report
    :param peer: an outside library's implementation (``path`` is then a function of
        :mod:`sb3_adt.benchmark.peers`, run on the same data, budget and evaluation episodes)
    :param critic_share: under a CPU budget, the share of it that the critic pretrains for (None: the suite's)
    """

    path: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    policy_kwargs: dict[str, Any] = field(default_factory=dict)
    uses_critic: bool = True
    uses_transformer: bool = True
    description: str = ""
    peer: bool = False
    critic_share: float | None = None


#: The algorithms by name: V-ADT, its three ablations of section 5.2, the baselines, then G-ADT and HIQL.
ALGORITHMS: dict[str, AlgorithmSpec] = {
    "vadt": AlgorithmSpec("sb3_adt.vadt:VADT", description="V-ADT: value prompt, AWR loss, [prompt ; state] tokens"),
    "vadt-noprompt": AlgorithmSpec(
        "sb3_adt.vadt:VADT", policy_kwargs={"prompt": "none"}, description="ablation: no prompt (AWR transformer)"
    ),
    "vadt-regression": AlgorithmSpec(
        "sb3_adt.vadt:VADT", kwargs={"low_level_loss": "regression"}, description="ablation: DT regression loss"
    ),
    "vadt-3tokens": AlgorithmSpec(
        "sb3_adt.vadt:VADT", policy_kwargs={"tokens_per_step": 3}, description="ablation: separate prompt token"
    ),
    "dt": AlgorithmSpec(
        "sb3_adt.dt:DT", uses_critic=False, description="DT: return-to-go prompt, regression loss, no critic"
    ),
    "iql": AlgorithmSpec(
        "sb3_adt.iql:IQL", uses_transformer=False, description="IQL: the embedded critic and an AWR MLP actor"
    ),
    "gadt": AlgorithmSpec("sb3_adt.gadt:GADT", description="G-ADT: subgoal prompt (goal datasets)"),
    "hiql": AlgorithmSpec(
        "sb3_adt.hiql:HIQL", uses_transformer=False, description="HIQL: goal value, high and low MLP policies"
    ),
    "d3rlpy-iql": AlgorithmSpec(
        "sb3_adt.benchmark.peers:train_d3rlpy_iql",
        uses_transformer=False,
        peer=True,
        description="d3rlpy's IQL on the same data (critic and actor trained jointly for critic_steps)",
    ),
    "d3rlpy-dt": AlgorithmSpec(
        "sb3_adt.benchmark.peers:train_d3rlpy_dt",
        uses_critic=False,
        peer=True,
        description="d3rlpy's DecisionTransformer on the same data and architecture",
    ),
}

#: Algorithms that need goal-conditioned (dict observation) datasets.
GOAL_ALGORITHMS = ("gadt", "hiql")
#: Outside implementations, run when their library is installed (``make bench-deps``) on non-goal datasets.
PEER_ALGORITHMS = ("d3rlpy-iql", "d3rlpy-dt")


@dataclass(frozen=True)
class DatasetSpec:
    """
    A benchmark dataset made locally by a recipe, and the domain settings every algorithm gets on it.

    :param dataset_id: Minari id under the chosen ``MINARI_DATASETS_PATH``
    :param recipe: ``"module:function"`` of :mod:`sb3_adt.datasets`
    :param recipe_kwargs: arguments of the recipe (``dataset_id`` is added)
    :param domain: per-algorithm settings, keyed by algorithm family (``"vadt"``, ``"dt"``, ``"iql"``, ``"*"``)
    :param goal: whether observations are goal dicts
    :param n_eval_episodes: evaluation episodes on this dataset's env (default: the suite's)
    :param reward_normalization: ``"returns"`` scales the critic's rewards by ``1000 / (max - min)`` of the
        dataset's episode returns, IQL's normalization for MuJoCo (the paper's critic follows IQL's settings)
    :param paper: the paper's scores on the D4RL dataset of the same name (algorithm -> score), for orientation
        only: other data, other budget
    """

    dataset_id: str
    recipe: str
    recipe_kwargs: dict[str, Any] = field(default_factory=dict)
    domain: dict[str, dict[str, Any]] = field(default_factory=dict)
    goal: bool = False
    n_eval_episodes: int | None = None
    reward_normalization: str | None = None
    paper: dict[str, float] = field(default_factory=dict)

    def settings(self, algorithm: str) -> dict[str, Any]:
        """The domain settings of one algorithm: the common ones, then its family's."""
        family = algorithm.split("-")[0]
        return {**self.domain.get("*", {}), **self.domain.get(family, {})}


# Domain settings from the paper (Table 3, appendix A) and IQL, at their scale: MuJoCo prompt/return scale 0.001,
# beta 3; the tiny tasks use scales that put the prompt near [-1, 1].
_STITCH_DOMAIN = {
    "*": {"gamma": 0.99},
    "vadt": {"beta": 3.0, "value_prompt_scale": 0.1, "expectile": 0.9},
    "iql": {"beta": 3.0, "expectile": 0.9},
    "dt": {"return_scale": 0.1},
}
_PENDULUM_DOMAIN = {
    "*": {"reward_scale": 0.1},
    "vadt": {"beta": 3.0, "value_prompt_scale": 0.1},
    "iql": {"beta": 3.0},
    "dt": {"return_scale": 0.001},
}
_MUJOCO_DOMAIN = {
    "vadt": {"beta": 3.0, "value_prompt_scale": 0.001, "expectile": 0.7},
    "iql": {"beta": 3.0, "expectile": 0.7},
    "dt": {"return_scale": 0.001},
}
_MAZE_DOMAIN = {
    # Sparse goal rewards shifted by -1 as for AntMaze in IQL, so that every step before the goal costs; expectile
    # 0.9, value prompt scale 1. G-ADT and HIQL relabel their own goal rewards, and train their critic on HIQL's
    # batch of 1024.
    "*": {"reward_shift": -1.0},
    "vadt": {"beta": 6.0, "value_prompt_scale": 1.0, "expectile": 0.9},
    "iql": {"beta": 10.0, "expectile": 0.9},
    "dt": {"return_scale": 0.01},
    "gadt": {"reward_shift": 0.0, "critic_batch_size": 1024, "context_len": 10},
    "hiql": {"reward_shift": 0.0, "critic_batch_size": 1024},
}


# The CPU suite's MuJoCo settings: IQL's reward normalization for the critic (V-ADT and IQL alike, as in IQL and
# in d3rlpy's IQL), which puts V(s) within about [0, 100]; the value prompt scale 0.01 then keeps the prompt near
# the scale of the normalized state features (the paper's 0.001 is for raw rewards, where V reaches ~300).
_MUJOCO_CPU_DOMAIN = {
    "vadt": {"beta": 3.0, "value_prompt_scale": 0.01, "expectile": 0.7},
    "iql": {"beta": 3.0, "expectile": 0.7},
    "dt": {"return_scale": 0.001},
}

# The CPU suite's mazes: HIQL's critic at batch 1024 with 3 x 256 layers (its 3 x 512 triples the step time on a
# CPU) and one subgoal horizon k = 25 for G-ADT and HIQL, so that both stand on the same pretrained critic.
_MAZE_CPU_DOMAIN: dict[str, dict[str, Any]] = {
    **_MAZE_DOMAIN,
    "gadt": {**_MAZE_DOMAIN["gadt"], "critic_net_arch": [256, 256, 256], "way_steps": 25},
    "hiql": {**_MAZE_DOMAIN["hiql"], "critic_net_arch": [256, 256, 256], "way_steps": 25},
}

#: The paper's scores (Tables 1 and 2: IQL, DT, V-ADT, HIQL, G-ADT) on the D4RL datasets named like ours. For
#: PointMaze the paper has none: AntMaze's maze of the same size is given.
_PAPER = {
    "hopper-medium-replay": {"iql": 94.7, "dt": 43.3, "vadt": 83.5},
    "walker2d-medium-replay": {"iql": 73.8, "dt": 58.9, "vadt": 86.3},
    "halfcheetah-medium-replay": {"iql": 44.2, "dt": 35.4, "vadt": 42.8},
    "hopper-medium-expert": {"iql": 91.5, "dt": 100.6, "vadt": 101.6},
    "walker2d-medium-expert": {"iql": 109.6, "dt": 89.6, "vadt": 112.1},
    "pointmaze-medium": {"iql": 70.0, "dt": 0.0, "vadt": 52.6, "hiql": 87.0, "gadt": 83.4},
    "pointmaze-large": {"iql": 47.5, "dt": 0.0, "vadt": 36.4, "hiql": 81.2, "gadt": 65.4},
}


def _stitch(dataset_id: str, n_episodes: int) -> DatasetSpec:
    return DatasetSpec(dataset_id, "sb3_adt.datasets.stitch:make_stitch_dataset", {"n_episodes": n_episodes},
                       _STITCH_DOMAIN)  # fmt: skip


def _pendulum(dataset_id: str, n_episodes: int) -> DatasetSpec:
    return DatasetSpec(dataset_id, "sb3_adt.datasets.pendulum:make_pendulum_dataset", {"n_episodes": n_episodes},
                       _PENDULUM_DOMAIN)  # fmt: skip


def _mujoco(env: str, level: str, n_episodes: int, tag: str = "") -> DatasetSpec:
    return DatasetSpec(f"bench/{env}-{level}{tag}-v0", "sb3_adt.datasets.mujoco:make_mujoco_dataset",
                       {"env": env, "level": level, "n_episodes": n_episodes}, _MUJOCO_DOMAIN)  # fmt: skip


def _pointmaze(maze: str, n_steps: int, tag: str = "") -> DatasetSpec:
    return DatasetSpec(f"bench/pointmaze-{maze}{tag}-v0", "sb3_adt.datasets.pointmaze:make_pointmaze_dataset",
                       {"maze": maze, "n_steps": n_steps}, _MAZE_DOMAIN, goal=True)  # fmt: skip


def _cpu_mujoco(env: str, level: str) -> DatasetSpec:
    # medium-expert: 100 medium then 100 expert episodes (about 0.1-0.2M steps, a tenth of D4RL's).
    return DatasetSpec(f"bench/{env}-{level}-cpu-v0", "sb3_adt.datasets.mujoco:make_mujoco_dataset",
                       {"env": env, "level": level, "n_episodes": 100}, _MUJOCO_CPU_DOMAIN,
                       reward_normalization="returns", paper=_PAPER[f"{env}-{level}"])  # fmt: skip


def _cpu_pointmaze(maze: str, episode_length: int) -> DatasetSpec:
    # Half a million steps in episodes of 600 / 800 steps: long enough to cross the maze, short enough that
    # reaching a far goal takes stitching pieces of several episodes.
    return DatasetSpec(f"bench/pointmaze-{maze}-cpu-v0", "sb3_adt.datasets.pointmaze:make_pointmaze_dataset",
                       {"maze": maze, "n_steps": 500_000, "episode_length": episode_length}, _MAZE_CPU_DOMAIN,
                       goal=True, n_eval_episodes=30, paper=_PAPER[f"pointmaze-{maze}"])  # fmt: skip


@dataclass(frozen=True)
class Suite:
    """
    A benchmark grid: every (algorithm, dataset, seed) gets the same budget.

    :param datasets: dataset name -> spec
    :param algorithms: default algorithm names
    :param steps: gradient steps of the actor (transformer or MLP)
    :param critic_steps: gradient steps of the critic pretraining (algorithms with a critic)
    :param eval_freq: actor gradient steps between evaluations (the last step is always evaluated)
    :param n_eval_episodes: episodes per evaluation
    :param common: arguments of every algorithm (batch sizes, warm-up, context length)
    :param transformer: policy arguments of the transformer algorithms (architecture)
    :param mlp: policy arguments of the MLP algorithms
    :param seeds: default number of seeds
    :param description: one line
    :param cpu_minutes: a CPU-time budget per run (:mod:`sb3_adt.benchmark.budget`) in place of ``steps`` and
        ``critic_steps`` (None: the step budget)
    :param eval_fractions: under a CPU budget, the fractions of it at which each run is evaluated
    :param critic_share: under a CPU budget, the share of it that a critic pretrains for (the rest trains the actor)
    """

    datasets: dict[str, DatasetSpec]
    algorithms: tuple[str, ...]
    steps: int
    critic_steps: int
    eval_freq: int
    n_eval_episodes: int
    common: dict[str, Any] = field(default_factory=dict)
    transformer: dict[str, Any] = field(default_factory=dict)
    mlp: dict[str, Any] = field(default_factory=dict)
    seeds: int = 1
    description: str = ""
    cpu_minutes: float | None = None
    eval_fractions: tuple[float, ...] = (0.125, 0.25, 0.5, 1.0)
    critic_share: float = 0.25


_CORE = ("vadt", "dt", "iql")
_ABLATIONS = ("vadt-noprompt", "vadt-regression", "vadt-3tokens")

#: The `cpu` suite (the `cpu-time` suite is its rows under a CPU-time budget; the studies' probe suites,
#: ``studies/probes.py``, are its budget on some of its datasets).
_CPU = Suite(
    datasets={
        **{f"{env}-medium-replay": _cpu_mujoco(env, "medium-replay") for env in ("hopper", "walker2d", "halfcheetah")},
        **{f"{env}-medium-expert": _cpu_mujoco(env, "medium-expert") for env in ("hopper", "walker2d")},
        "pointmaze-medium": _cpu_pointmaze("medium", 600),
        "pointmaze-large": _cpu_pointmaze("large", 800),
        "stitch": _stitch("bench/stitch-v0", 200),
    },
    # The rows kept from before segment ends (and G-ADT's context without past actions) became the defaults are
    # the studies' (studies/probes.py registers them and reports them beside these).
    algorithms=_CORE + GOAL_ALGORITHMS + PEER_ALGORITHMS,
    steps=3000,
    critic_steps=20_000,
    eval_freq=1000,
    n_eval_episodes=10,
    common={"batch_size": 64, "critic_batch_size": 256, "warmup_steps": 300, "context_len": 20},
    transformer={"d_model": 128, "n_layers": 3, "n_heads": 1, "dropout": 0.1},
    mlp={"net_arch": [256, 256]},
    seeds=3,
    description="about 35 hours of run time, some 17 hours on 2 cores, over several sittings (resumable, "
    "down to the last evaluation or critic save), 3 seeds: the paper's architecture "
    "at a CPU budget on MuJoCo medium-replay / medium-expert, PointMaze and the stitch task, with d3rlpy's "
    "IQL and DT on the same data",
)

SUITES: dict[str, Suite] = {
    "smoke": Suite(
        datasets={"stitch": _stitch("bench/stitch-smoke-v0", 60), "pendulum": _pendulum("bench/pendulum-smoke-v0", 8)},
        algorithms=_CORE,
        steps=40,
        critic_steps=60,
        eval_freq=20,
        n_eval_episodes=2,
        common={"batch_size": 16, "critic_batch_size": 64, "warmup_steps": 10, "context_len": 5},
        transformer={"d_model": 16, "n_layers": 1},
        mlp={"net_arch": [32, 32]},
        description="seconds: checks that every piece runs and writes the table and the plots",
    ),
    "quick": Suite(
        datasets={
            "stitch": _stitch("bench/stitch-v0", 200),
            "pendulum": _pendulum("bench/pendulum-mixed-v0", 100),
        },
        algorithms=_CORE + _ABLATIONS,
        steps=3000,
        critic_steps=5000,
        eval_freq=1000,
        n_eval_episodes=10,
        common={"batch_size": 64, "critic_batch_size": 256, "warmup_steps": 500, "context_len": 10},
        transformer={"d_model": 64, "n_layers": 2},
        mlp={"net_arch": [256, 256]},
        description="< 40 minutes on 2 cores, one seed: V-ADT, DT, IQL and the three ablations on two small tasks",
    ),
    "cpu": _CPU,
    "cpu-time": replace(
        _CPU,
        datasets={
            **{
                f"{env}-{level}": _cpu_mujoco(env, level)
                for env in ("hopper", "walker2d")
                for level in ("medium-replay", "medium-expert")
            },
            "stitch": _stitch("bench/stitch-v0", 200),
            "pointmaze-large": _cpu_pointmaze("large", 800),
        },
        algorithms=("vadt", "dt", "iql", "d3rlpy-iql", "gadt", "hiql"),
        cpu_minutes=15.0,
        description="15 CPU-minutes per run (process CPU time: the flattening, the critic and the actor; not the "
        "evaluations), evaluated at 1/8, 1/4, 1/2 and all of it: the cpu suite's rows, settings and architecture, "
        "each algorithm spending the same compute as its settings say (a critic takes the first quarter)",
    ),
    "paper": Suite(
        datasets={
            **{
                f"{env}-{level}": _mujoco(env, level, 200)
                for env in ("halfcheetah", "hopper", "walker2d")
                for level in ("medium", "medium-replay", "medium-expert")
            },
            **{f"pointmaze-{maze}": _pointmaze(maze, 1_000_000) for maze in ("umaze", "medium", "large")},
            "stitch": _stitch("bench/stitch-v0", 200),
        },
        algorithms=_CORE + _ABLATIONS + GOAL_ALGORITHMS,
        steps=1_000_000,
        critic_steps=1_000_000,
        eval_freq=50_000,
        n_eval_episodes=10,
        common={"batch_size": 256, "critic_batch_size": 256, "warmup_steps": 10_000, "context_len": 20},
        transformer={"d_model": 128, "n_layers": 3, "n_heads": 1, "dropout": 0.1},
        mlp={"net_arch": [256, 256]},
        seeds=5,
        description="the paper's grid (Table 3 settings, 1M gradient steps, 5 seeds): days on a CPU, use a cluster",
    ),
}
# The smoke suite with 25 times its actor steps, evaluated at each quarter: a transformer run takes 5-20 s on one
# core, long enough for the cluster test to stop a node in the middle of one (docs/guide/cluster.rst).
SUITES["smoke-long"] = replace(
    SUITES["smoke"],
    steps=1000,
    eval_freq=250,
    description="under a minute on 2 cores: the smoke suite with 1000 actor steps, evaluated every 250, long "
    "enough to stop a node of a Ray cluster in the middle of a run",
)


def algorithm_names() -> list[str]:
    return sorted(ALGORITHMS)


def algorithm_applies(algorithm: str, dataset: DatasetSpec) -> bool:
    """Goal algorithms (G-ADT, HIQL and their variants) run on goal datasets only; the others on every dataset."""
    return dataset.goal or algorithm.split("-")[0] not in GOAL_ALGORITHMS


def import_object(path: str) -> Callable[..., Any]:
    """``"module:name"`` -> the object."""
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def ensure_dataset(spec: DatasetSpec) -> minari.MinariDataset:
    """Make the dataset with its recipe unless it is already in the current Minari storage."""
    import sb3_adt.datasets  # noqa: F401  (registers sb3_adt/Stitch-v0)

    if spec.dataset_id in minari.list_local_datasets():
        return minari.load_dataset(spec.dataset_id)
    return import_object(spec.recipe)(dataset_id=spec.dataset_id, **spec.recipe_kwargs)


def load_offline_data(spec: DatasetSpec) -> tuple[OfflineData, Any, tuple[float, float] | None]:
    """The flattened data, the evaluation env spec and the reference scores (min, max) of a dataset."""
    dataset = ensure_dataset(spec)
    data = OfflineData.from_minari(dataset)
    # The spec (not the env) travels to the workers; recover_environment is Minari's public reader of it.
    env = dataset.recover_environment(eval_env=True)
    eval_spec = env.spec
    env.close()
    meta = dataset.storage.metadata
    refs = None
    if meta.get("ref_min_score") is not None and meta.get("ref_max_score") is not None:
        refs = (float(meta["ref_min_score"]), float(meta["ref_max_score"]))
    return data, eval_spec, refs
