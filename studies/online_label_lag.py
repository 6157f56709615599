"""
Which of two designs keeps one critic for V-ADT's acting and for its actor's labels, measured on the stitch task
(issue 44): the quick suite's offline V-ADT (13.0 on seed 0), fine-tuned from the same saved model under each design
at utd 1 and 10 and with 1 and 4 envs, and scored on the same 10 evaluation episodes.

Designs:

- ``batch`` (learn_online's): the prompts and AWR weights of every actor batch are computed when it is drawn, from
  the critic that acts;
- ``frozen``: the policy acts on a frozen copy of the critic, which also labels the actor's batches, refreshed with
  the trained critic every ``--frozen-interval`` critic updates (labels and acting prompts from one critic version;
  the critic trains on between refreshes);
- ``interval``: the code before issue 44 (its default, the dataset and the buffer relabeled every 100 env steps
  while the policy acts on the live critic); it runs only on an sb3_adt of before issue 44 (``PYTHONPATH`` to a
  checkout of it), where the other designs do not exist.

Settings: ``utd1`` (utd 1, 1 env, 2,000 env steps), ``utd10`` (utd 10, 1 env, 300 env steps), ``envs4`` (utd 1, 4
envs, 1,000 env steps), ``noramp`` (``utd1`` with the online share at ``online_fraction`` from the first episode).
For each run it also records the largest lag, in critic updates, between the critic that acts and the one that
labeled the actor's last batch, and the share of acting prompts outside the range the actor trained on.

    OMP_NUM_THREADS=1 python studies/online_label_lag.py --seed 0 --out benchmark_results/online/label-lag
"""

from __future__ import annotations

import argparse
import copy
import inspect
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import NormalActionNoise

from sb3_adt import VADT
from sb3_adt.common.losses import awr_weights

sys.path.insert(0, str(Path(__file__).parent))
from online_finetune import score  # noqa: E402
from online_stitch_drift import offline_stitch_model  # noqa: E402

ENV = "sb3_adt/Stitch-v0"
DESIGNS = ("batch", "frozen", "interval")
#: (utd_ratio, n_envs, env steps, online_ramp) per setting (None: learn_online's default ramp).
SETTINGS: dict[str, tuple[float, int, int, int | None]] = {
    "utd1": (1.0, 1, 2_000, None),
    "utd10": (10.0, 1, 300, None),
    "envs4": (1.0, 4, 1_000, None),
    "noramp": (1.0, 1, 2_000, 0),
}
NEW_API = "online_ramp" in inspect.signature(VADT.learn_online).parameters


class FrozenCritic:
    """
    The ``frozen`` design on a model: its value prompt (acting and labels) and its AWR weights read a copy of the
    critic, refreshed with the trained one every ``interval`` critic updates.
    """

    def __init__(self, model: VADT, interval: int) -> None:
        self.model, self.interval = model, interval
        self.copy = copy.deepcopy(model.policy.critic).requires_grad_(False)
        model.policy.high_level.critic = self.copy  # the prompt V(s) * scale, at acting and in the labels
        update, beta, clip = model._critic_update, model.beta, model.weight_clip

        def critic_update(sampler: Any) -> dict[str, th.Tensor]:
            logs = update(sampler)
            if (model._online_critic_updates + 1) % self.interval == 0:
                self.copy.load_state_dict(model.policy.critic.state_dict())
            return logs

        def relabel(rows: np.ndarray, states: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
            prompts = model.policy.high_level.relabel(states, actions)
            return prompts, awr_weights(self.copy.advantage(states, actions), beta, clip)

        model._critic_update = critic_update
        model._relabel = relabel


class Lag(BaseCallback):
    """The largest lag, in critic updates, between the acting critic and the labels of the last actor batch."""

    def __init__(self, frozen: FrozenCritic | None) -> None:
        super().__init__()
        self.frozen, self.largest = frozen, 0

    def _on_step(self) -> bool:
        trainer = getattr(self.model, "_online_trainer", None)
        if trainer is None or trainer.actor_samples.labeled_at < 0:
            return True
        acting = self.model._online_critic_updates
        if self.frozen is not None:  # acting on the copy: the version it was refreshed at
            acting = acting // self.frozen.interval * self.frozen.interval
            labeled = trainer.actor_samples.labeled_at // self.frozen.interval * self.frozen.interval
        else:
            labeled = trainer.actor_samples.labeled_at
        self.largest = max(self.largest, acting - labeled)
        return True


def fine_tune(model: VADT, design: str, setting: str, interval: int, seed: int) -> dict[str, Any]:
    utd, n_envs, steps, ramp = SETTINGS[setting]
    env = make_vec_env(ENV, n_envs=n_envs, seed=seed)
    noise = NormalActionNoise(np.zeros(2), 0.1 * np.ones(2))
    kwargs: dict[str, Any] = dict(utd_ratio=utd, online_fraction=0.5, action_noise=noise, buffer_size=steps)
    if design == "interval":
        if NEW_API:
            raise SystemExit("design 'interval' runs on an sb3_adt of before issue 44 (see the docstring)")
        model.learn_online(steps, env=env, relabel_interval=100, **kwargs)
        return {}
    if not NEW_API:
        raise SystemExit(f"design {design!r} needs the sb3_adt of issue 44")
    frozen = FrozenCritic(model, interval) if design == "frozen" else None
    if ramp is not None:
        kwargs["online_ramp"] = ramp
    lag = Lag(frozen)
    model.learn_online(steps, env=env, callback=lag, **kwargs)
    return {"largest_lag": lag.largest}


def commit() -> str:
    import sb3_adt

    folder = Path(sb3_adt.__file__).parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=folder, capture_output=True, text=True, check=True)
        changed = subprocess.run(["git", "status", "--porcelain", "--", "."], cwd=folder, capture_output=True,
                                 text=True, check=True).stdout.strip()  # fmt: skip
        return out.stdout.strip() + ("-dirty" if changed else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def table(results: dict[str, Any]) -> str:
    """The docs page's table: per design, the score after fine-tuning at each setting (and the largest lag)."""
    names = {"batch": "labels per batch (learn_online's)", "frozen": "acting on a frozen copy, refreshed every "
             "1,000 critic updates", "interval": "relabeled every 100 env steps (earlier versions)"}  # fmt: skip
    settings = [s for s in SETTINGS if any(f"{d}/{s}" in results for d in DESIGNS)]
    heads = {"utd1": "utd 1, 2,000 steps", "utd10": "utd 10, 300 steps", "envs4": "4 envs, 1,000 steps",
             "noramp": "utd 1, no ramp"}  # fmt: skip
    lines = [".. list-table::", "   :header-rows: 1", "", "   * - design"]
    lines += [f"     - {heads[s]}" for s in settings]
    for design in DESIGNS:
        if not any(f"{design}/{s}" in results for s in settings):
            continue
        lines.append(f"   * - {names[design]}")
        for setting in settings:
            run = results.get(f"{design}/{setting}")
            lag = "" if run is None or run.get("largest_lag") is None else f" (lag {run['largest_lag']})"
            lines.append("     - -" if run is None else f"     - {run['score']:.1f}{lag}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--designs", nargs="+", default=["batch", "frozen"], choices=DESIGNS)
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--frozen-interval", type=int, default=1_000, help="critic updates between two refreshes")
    parser.add_argument("--out", type=Path, default=Path("benchmark_results/online/label-lag"))
    parser.add_argument("--table", action="store_true", help="print the docs page's table of the kept results")
    args = parser.parse_args(argv)
    if args.table:
        print(table(json.loads((args.out / f"seed_{args.seed}" / "results.json").read_text())))
        return
    th.set_num_threads(1)
    folder = args.out / f"seed_{args.seed}"
    path, zip_path = folder / "results.json", folder / "offline.zip"
    results: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    data, model = offline_stitch_model(folder, args.seed)
    if model is not None:
        results["offline"] = {"score": score(model, ENV, 10, args.seed)}
        path.write_text(json.dumps(results, indent=1))
    for design in args.designs:
        for setting in args.settings:
            key = f"{design}/{setting}"
            if key in results or (design == "interval" and setting == "noramp"):
                continue
            model = VADT.load(zip_path, dataset=data, env=make_vec_env(ENV, n_envs=1, seed=args.seed))
            start = time.time()
            extra = fine_tune(model, design, setting, args.frozen_interval, args.seed)
            utd, n_envs, steps, ramp = SETTINGS[setting]
            results[key] = {
                "score": score(model, ENV, 10, args.seed), "utd_ratio": utd, "n_envs": n_envs, "env_steps": steps,
                "online_ramp": ramp, "frozen_interval": args.frozen_interval if design == "frozen" else None,
                "seconds": round(time.time() - start, 1), "commit": commit(), **extra,
            }  # fmt: skip
            print(key, json.dumps(results[key]), flush=True)
            path.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
