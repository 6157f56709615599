"""
Does V-ADT's prompt drift online because its critic is unconverged, and does a critic pretrained to convergence
remove the drift (issue 44)? On the stitch task, V-ADT at the ``quick`` suite's settings is trained offline with its
critic pretrained for the suite's 5,000 steps and for ``--converged-steps`` (ten times as many by default), then
fine-tuned for ``--online-steps`` env steps by ``learn_online`` twice from the same saved model: with its defaults
(half of every batch online, once the ramp is done) and with ``online_fraction=0`` (the critic and the actor go on
training on the dataset alone, so what V does there is the unconverged critic's own move, not the online data's).

For each run it records V along the offline model's evaluation path (its first 20 states, fixed, so that the
values before and after are of the same states), the prompt's move there (the values' change), the share of
acting prompts outside the range the actor trained on (``online/prompt_outside_share``, averaged over the dumps),
and the score on the same 10 evaluation episodes before and after.

    OMP_NUM_THREADS=1 python studies/online_prompt_drift.py --seed 0 --out benchmark_results/online/prompt-drift
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import KVWriter, Logger
from stable_baselines3.common.noise import NormalActionNoise

from sb3_adt import VADT
from sb3_adt.benchmark.suites import SUITES, load_offline_data
from sb3_adt.benchmark.training import build_kwargs, source_commit

sys.path.insert(0, str(Path(__file__).parent))
from online_finetune import score  # noqa: E402
from online_stitch_drift import ENV, episode  # noqa: E402


class Recorder(KVWriter):
    """Keeps every dumped value of the keys asked for (SB3's logger forgets them at each dump)."""

    def __init__(self, keys: tuple[str, ...]) -> None:
        self.keys, self.values = keys, {key: [] for key in keys}

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        for key in self.keys:
            if key in key_values:
                self.values[key].append(float(key_values[key]))

    def close(self) -> None:
        pass


def path_values(model: VADT, states: np.ndarray) -> list[float]:
    """V of the critic at fixed states (raw observations)."""
    with th.no_grad():
        obs = th.as_tensor(states, dtype=th.float32, device=model.device)
        return [round(float(v), 3) for v in model.policy.critic.value(model.policy.normalize(obs)).flatten()]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--converged-steps", type=int, default=50_000)
    parser.add_argument("--online-steps", type=int, default=2_000)
    parser.add_argument("--out", type=Path, default=Path("benchmark_results/online/prompt-drift"))
    parser.add_argument("--suite", default="quick", choices=("quick", "smoke"), help="smoke: a check that it runs")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    suite = SUITES[args.suite]
    spec = suite.datasets["stitch"]
    data, _, _ = load_offline_data(spec)
    folder = args.out / f"seed_{args.seed}"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "results.json"
    results: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    results["commit"] = source_commit()
    for critic, critic_steps in (("suite", suite.critic_steps), ("converged", args.converged_steps)):
        zip_path = folder / f"offline_{critic}.zip"
        if critic not in results:
            kwargs = {**build_kwargs(suite, "vadt", spec, args.seed), "critic_steps": critic_steps}
            model = VADT(dataset=data, env=make_vec_env(ENV, n_envs=1, seed=args.seed), **kwargs)
            start = time.process_time()
            model.learn(suite.steps)
            model.save(zip_path)
            rows = episode(model, args.seed)
            results[critic] = {"critic_steps": critic_steps, "score": score(model, ENV, 10, args.seed),
                               "states": [r["state"] for r in rows], "values": [r["value"] for r in rows],
                               "cpu_s": time.process_time() - start}  # fmt: skip
            path.write_text(json.dumps(results, indent=1))
        states = np.asarray(results[critic]["states"], dtype=np.float32)
        for fraction in (0.5, 0.0):
            name = f"{critic}/online_fraction={fraction}"
            if name in results:
                continue
            model = VADT.load(zip_path, dataset=data, env=make_vec_env(ENV, n_envs=1, seed=args.seed))
            recorder = Recorder(("online/prompt_outside_share", "online/prompt_largest_excess"))
            model.set_logger(Logger(folder=None, output_formats=[recorder]))
            model.learn_online(args.online_steps, online_fraction=fraction, buffer_size=args.online_steps,
                               action_noise=NormalActionNoise(np.zeros(2), 0.1 * np.ones(2)))  # fmt: skip
            before, after = results[critic]["values"], path_values(model, states)
            shares = recorder.values["online/prompt_outside_share"]
            results[name] = {
                "score": score(model, ENV, 10, args.seed), "values": after,
                "value_change_mean": float(np.mean(np.subtract(after, before))),
                "value_change_last": float(after[-1] - before[-1]),
                "prompt_outside_share": float(np.mean(shares)) if shares else None, "dumps": len(shares),
                "prompt_largest_excess": max(recorder.values["online/prompt_largest_excess"], default=0.0),
            }  # fmt: skip
            print(name, json.dumps({k: v for k, v in results[name].items() if k != "values"}), flush=True)
            path.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
