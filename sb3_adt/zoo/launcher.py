"""Registers the sb3_adt algorithms in rl-zoo3's ``ALGOS`` and runs rl-zoo3's own train and enjoy scripts."""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

#: The rl-zoo3 configs: the repository's ``zoo_configs`` folder, shipped in the package as ``sb3_adt/zoo/configs``.
ZOO_CONFIGS = Path(__file__).resolve().parent / "configs"
#: rl-zoo3's default ``--eval-freq``; CPU configs train fewer steps than that and would never evaluate.
ZOO_EVAL_FREQ = 25_000

_ALGORITHMS = {
    "vadt": "sb3_adt.vadt:VADT",
    "gadt": "sb3_adt.gadt:GADT",
    "dt": "sb3_adt.dt:DT",
    "iql": "sb3_adt.iql:IQL",
    "hiql": "sb3_adt.hiql:HIQL",
}

USAGE = """usage: python -m sb3_adt.zoo {train,enjoy} [rl-zoo3 arguments]

  train   rl-zoo3's train script (rl_zoo3.train) with the sb3_adt algorithms registered;
          -conf defaults to zoo_configs/<algo>.yml (a -conf path that does not exist is looked up in the
          configs shipped with sb3_adt, e.g. -conf cpu/vadt.yml); --eval-freq defaults to a fifth of the
          config's n_timesteps when that is below rl-zoo3's 25000
  enjoy   rl-zoo3's enjoy script (rl_zoo3.enjoy) with the sb3_adt algorithms registered

  Both run at one torch thread unless --num-threads is given (the fastest and steadiest on small or shared
  CPUs; rl-zoo3 otherwise leaves torch's default of one thread per core).

examples:
  python -m sb3_adt.datasets pendulum
  python -m sb3_adt.zoo train --algo vadt --env Pendulum-v1 -conf zoo_configs/cpu/vadt.yml -f logs
  python -m sb3_adt.zoo enjoy --algo vadt --env Pendulum-v1 -f logs --no-render -n 400
"""


#: What ``python -m sb3_adt.zoo`` says without rl-zoo3.
ZOO_MISSING = "python -m sb3_adt.zoo needs rl-zoo3: pip install 'sb3_adt[zoo]'"


def _import_rl_zoo3() -> None:
    try:
        import rl_zoo3  # noqa: F401
    except ImportError as error:
        raise ImportError(ZOO_MISSING) from error


def register_algorithms() -> dict[str, type]:
    """
    Add the sb3_adt algorithms to ``rl_zoo3.ALGOS`` (those whose module is present). Nothing else of rl-zoo3
    changes: the launcher's evaluation with rewards is :func:`rewards_fed_to_evaluation`.

    :return: the names and classes added
    """
    _import_rl_zoo3()
    import rl_zoo3

    import sb3_adt.datasets  # noqa: F401  (registers sb3_adt/Stitch-v0 for --env)

    added = {}
    for name, path in _ALGORITHMS.items():
        module, _, cls = path.partition(":")
        if importlib.util.find_spec(module) is None:
            continue
        try:
            added[name] = getattr(importlib.import_module(module), cls)
        except (ImportError, AttributeError):
            continue
    rl_zoo3.ALGOS.update(added)
    if importlib.util.find_spec("gymnasium_robotics") is not None:
        import gymnasium as gym
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    return added


@contextlib.contextmanager
def rewards_fed_to_evaluation() -> Iterator[None]:
    """
    While inside, rl-zoo3's periodic evaluation is
    :class:`~sb3_adt.common.evaluation.RewardFeedingEvalCallback` (DT's return-to-go counts down; the same
    results and printed lines as SB3's ``EvalCallback`` for the other algorithms); rl-zoo3 is restored after.
    """
    import rl_zoo3.exp_manager

    from sb3_adt.common.evaluation import RewardFeedingEvalCallback

    # rl-zoo3 (2.x) has no hook for its evaluation callback: ExperimentManager.create_callbacks builds
    # ``EvalCallback`` by its module-level name, and the ``callback`` hyperparameter can only add callbacks, not
    # replace that one or reach the eval env it makes. So the name is swapped, but only around the launcher's own
    # train / enjoy call, and put back after, so that importing sb3_adt.zoo or registering the algorithms never
    # changes rl-zoo3 for the rest of a process. mypy refuses an assignment to a class, hence the ignore.
    original = rl_zoo3.exp_manager.EvalCallback
    rl_zoo3.exp_manager.EvalCallback = RewardFeedingEvalCallback  # type: ignore[misc]
    try:
        yield
    finally:
        rl_zoo3.exp_manager.EvalCallback = original  # type: ignore[misc]


def default_config(algo: str) -> Path | None:
    """``zoo_configs/<algo>.yml`` when it exists."""
    path = ZOO_CONFIGS / f"{algo}.yml"
    return path if path.is_file() else None


def _option(argv: list[str], *names: str) -> str | None:
    for i, arg in enumerate(argv):
        for name in names:
            if arg == name and i + 1 < len(argv):
                return argv[i + 1]
            if arg.startswith(name + "="):
                return arg.split("=", 1)[1]
    return None


def shipped_config(path: str) -> str:
    """``path`` when it exists, else the shipped config it names (``zoo_configs/cpu/vadt.yml``, ``cpu/vadt.yml``)."""
    if Path(path).exists():
        return path
    relative = Path(path).parts[1:] if Path(path).parts[:1] == ("zoo_configs",) else Path(path).parts
    shipped = ZOO_CONFIGS.joinpath(*relative)
    return str(shipped) if shipped.is_file() else path


def zoo_arguments(command: str, rest: list[str]) -> list[str]:
    """
    rl-zoo3's arguments for ``command``: the config (default, or shipped), one torch thread, and for ``train`` an
    evaluation frequency that the config's budget reaches, each unless given.

    :param command: ``"train"`` or ``"enjoy"``
    :param rest: the arguments after the command
    """
    import yaml

    rest = list(rest)
    if _option(rest, "--num-threads") is None:
        rest += ["--num-threads", "1"]
    if command != "train":
        return rest
    algo, config = _option(rest, "--algo"), _option(rest, "-conf", "--conf-file")
    if config is None and algo is not None and default_config(algo) is not None:
        config = str(default_config(algo))
        rest += ["-conf", config]
    elif config is not None and shipped_config(config) != config:
        index = next(i for i, arg in enumerate(rest) if arg in ("-conf", "--conf-file") or arg.startswith("-conf"))
        rest[index : index + (1 if "=" in rest[index] else 2)] = ["-conf", shipped_config(config)]
        config = shipped_config(config)
    env = _option(rest, "--env")
    if _option(rest, "--eval-freq") is None and config is not None and env is not None and Path(config).is_file():
        steps = (yaml.safe_load(Path(config).read_text()) or {}).get(env, {}).get("n_timesteps")
        steps = int(float(_option(rest, "-n", "--n-timesteps") or steps or 0))
        if 0 < steps < ZOO_EVAL_FREQ:
            rest += ["--eval-freq", str(max(1, steps // 5))]
    return rest


def check_no_normalize(rest: list[str]) -> None:
    """
    Refuse rl-zoo3's ``normalize`` (in the config of ``--env`` or in ``-params``): rl-zoo3 would wrap the env in
    ``VecNormalize``, and the model, which normalizes observations with its dataset's statistics, would see them
    normalized twice. The model's constructor refuses such an env too; this says it before rl-zoo3 starts, and
    names the setting.

    :param rest: rl-zoo3's arguments (after :func:`zoo_arguments`)
    """
    import yaml

    config, env = _option(rest, "-conf", "--conf-file"), _option(rest, "--env")
    found = None
    hyperparams = (yaml.safe_load(Path(config).read_text()) or {}) if config and Path(config).is_file() else {}
    if env is not None and (hyperparams.get(env) or {}).get("normalize"):
        found = f"`normalize` in {config} [{env}]"
    start = next((i for i, arg in enumerate(rest) if arg in ("-params", "--hyperparams")), len(rest))
    for arg in rest[start + 1 :]:
        if arg.startswith("-"):
            break
        if arg.startswith("normalize:") and arg.split(":", 1)[1].strip() not in ("False", "false", "0", "None"):
            found = f"`-params {arg}`"
    if found is not None:
        raise ValueError(
            f"{found} asks rl-zoo3 to wrap the env in VecNormalize, but sb3_adt models normalize observations "
            "themselves with their dataset's statistics: the observations would be normalized twice. Remove it "
            "(the model's normalization is saved with it, and enjoy needs none)."
        )


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in ("train", "enjoy"):
        print(USAGE)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    command, rest = argv[0], argv[1:]
    try:
        _import_rl_zoo3()
    except ImportError:
        print(ZOO_MISSING, file=sys.stderr)
        return 1
    register_algorithms()
    rest = zoo_arguments(command, rest)
    try:
        check_no_normalize(rest)
    except ValueError as error:
        print(error, file=sys.stderr)
        return 2
    old_argv = sys.argv
    sys.argv = [f"rl_zoo3.{command}", *rest]
    try:
        with rewards_fed_to_evaluation():
            if command == "train":
                from rl_zoo3.train import train

                train()
            else:
                from rl_zoo3.enjoy import enjoy

                enjoy()
    finally:
        sys.argv = old_argv
    return 0
