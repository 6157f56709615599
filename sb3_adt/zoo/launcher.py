"""Registers the sb3_adt algorithms in rl-zoo3's ``ALGOS`` and runs rl-zoo3's own train and enjoy scripts."""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Sequence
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


def register_algorithms() -> dict[str, type]:
    """
    Add the sb3_adt algorithms to ``rl_zoo3.ALGOS`` (those whose module is present), and make rl-zoo3's
    periodic evaluation feed rewards to ``predict`` (DT's return-to-go).

    :return: the names and classes added
    """
    import rl_zoo3
    import rl_zoo3.exp_manager

    import sb3_adt.datasets  # noqa: F401  (registers sb3_adt/Stitch-v0 for --env)
    from sb3_adt.common.evaluation import RewardFeedingEvalCallback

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
    # ExperimentManager builds its EvalCallback by this module-level name; the replacement takes the same
    # arguments and evaluates through sb3_adt.common.evaluation.evaluate_policy (same results for every algorithm
    # except DT, which also gets the rewards).
    # A monkeypatch of the class that rl_zoo3 imported, which mypy refuses as an assignment to a type.
    rl_zoo3.exp_manager.EvalCallback = RewardFeedingEvalCallback  # type: ignore[misc]
    if importlib.util.find_spec("gymnasium_robotics") is not None:
        import gymnasium as gym
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    return added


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


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in ("train", "enjoy"):
        print(USAGE)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    command, rest = argv[0], argv[1:]
    register_algorithms()
    rest = zoo_arguments(command, rest)
    old_argv = sys.argv
    sys.argv = [f"rl_zoo3.{command}", *rest]
    try:
        if command == "train":
            from rl_zoo3.train import train

            train()
        else:
            from rl_zoo3.enjoy import enjoy

            enjoy()
    finally:
        sys.argv = old_argv
    return 0
