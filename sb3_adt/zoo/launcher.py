"""Registers the sb3_adt algorithms in rl-zoo3's ``ALGOS`` and runs rl-zoo3's own train and enjoy scripts."""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path

#: The repository's ``zoo_configs`` folder (present in a source checkout or an editable install).
ZOO_CONFIGS = Path(__file__).resolve().parents[2] / "zoo_configs"

_ALGORITHMS = {
    "vadt": "sb3_adt.vadt:VADT",
    "gadt": "sb3_adt.gadt:GADT",
    "dt": "sb3_adt.dt:DT",
    "iql": "sb3_adt.iql:IQL",
    "hiql": "sb3_adt.hiql:HIQL",
}

USAGE = """usage: python -m sb3_adt.zoo {train,enjoy} [rl-zoo3 arguments]

  train   rl-zoo3's train script (rl_zoo3.train) with the sb3_adt algorithms registered;
          -conf defaults to zoo_configs/<algo>.yml
  enjoy   rl-zoo3's enjoy script (rl_zoo3.enjoy) with the sb3_adt algorithms registered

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
    rl_zoo3.exp_manager.EvalCallback = RewardFeedingEvalCallback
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


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in ("train", "enjoy"):
        print(USAGE)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    command, rest = argv[0], argv[1:]
    register_algorithms()
    algo = _option(rest, "--algo")
    if command == "train" and algo is not None and _option(rest, "-conf", "--conf-file") is None:
        config = default_config(algo)
        if config is not None:
            rest += ["-conf", str(config)]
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
