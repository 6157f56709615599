"""
Why V-ADT's fine-tuning broke its stitch policy at a relabeling every 1,000 env steps: one offline V-ADT (the
``quick`` suite's stitch settings), fine-tuned for 2,000 env steps under one change at a time, each from the same
saved model, and scored on the same 10 evaluation episodes.

Variants: ``relabel1000`` (the old default: Gaussian noise of std 0.1, half of every batch online),
``noise0`` (no action noise), ``never`` (never relabeled: the actor trains on the offline rows only, with their
offline labels, while the critic trains on the mix), ``critic_offline`` (``online_fraction=0``: no online row
reaches the critic or the actor), ``offline_more`` (2,000 more offline actor steps, no env step), ``relabel100``
(the new default). For the fine-tuned variants it also writes where every fifth online episode ended and its
return, and for each model the first 20 states of an evaluation episode with the critic's V.

    OMP_NUM_THREADS=1 python studies/online_stitch_drift.py --seed 0 --out benchmark_results/online/stitch-drift

Its kept results ran on the sb3_adt of before issue 44 (commit 0b8fce2), whose ``learn_online`` relabeled at an
interval. Since then the actor's batches are labeled when drawn by the critic that acts, so the variants that set
the interval (``relabel1000``, ``never``, ``relabel100``) are refused; ``studies/online_label_lag.py`` measures
the design that replaced them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import NormalActionNoise

from sb3_adt import VADT
from sb3_adt.benchmark.suites import SUITES, load_offline_data
from sb3_adt.benchmark.training import build_kwargs

sys.path.insert(0, str(Path(__file__).parent))
from online_finetune import score  # noqa: E402

ENV = "sb3_adt/Stitch-v0"
VARIANTS = ("relabel1000", "noise0", "never", "critic_offline", "offline_more", "relabel100")


def fine_tune(model: VADT, variant: str, steps: int) -> None:
    if variant == "offline_more":
        model.learn(steps, reset_num_timesteps=False)
        return
    if variant in ("relabel1000", "never", "relabel100"):
        raise SystemExit(f"{variant!r} sets the relabeling interval, which learn_online no longer has (see above)")
    noise = None if variant == "noise0" else NormalActionNoise(np.zeros(2), 0.1 * np.ones(2))
    model.learn_online(steps, online_fraction=0.0 if variant == "critic_offline" else 0.5, action_noise=noise,
                       buffer_size=steps)  # fmt: skip


def episode(model: VADT, seed: int) -> list[dict[str, Any]]:
    """One evaluation episode's states, actions and V(s) (the prompt before its scale)."""
    env = gym.make(ENV)
    obs, _ = env.reset(seed=10_000 + seed)
    state, start, rows = None, np.array([True]), []
    for _ in range(20):
        action, state = model.predict(obs[None], state=state, episode_start=start, deterministic=True)
        start = np.array([False])
        with th.no_grad():
            value = model.policy.critic.value(model.policy.normalize(th.as_tensor(obs[None], dtype=th.float32)))
        rows.append({"state": np.round(obs, 3).tolist(), "action": np.round(action[0], 3).tolist(),
                     "value": round(float(value.item()), 3)})  # fmt: skip
        obs, *_ = env.step(action[0])
    return rows


def offline_stitch_model(folder: Path, seed: int) -> tuple[Any, VADT | None]:
    """
    The quick suite's stitch data, and V-ADT trained on it at the quick suite's settings and saved as
    ``folder/offline.zip``; None in its place when that zip is already there (a rerun goes on from it).
    """
    suite, spec = SUITES["quick"], SUITES["quick"].datasets["stitch"]
    data, _, _ = load_offline_data(spec)
    folder.mkdir(parents=True, exist_ok=True)
    if (folder / "offline.zip").exists():
        return data, None
    model = VADT(dataset=data, env=make_vec_env(ENV, n_envs=1, seed=seed), **build_kwargs(suite, "vadt", spec, seed))
    model.learn(suite.steps)
    model.save(folder / "offline.zip")
    return data, model


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--online-steps", type=int, default=2_000)
    parser.add_argument("--out", type=Path, default=Path("benchmark_results/online/stitch-drift"))
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    folder = args.out / f"seed_{args.seed}"
    path, zip_path = folder / "results.json", folder / "offline.zip"
    results: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}
    data, model = offline_stitch_model(folder, args.seed)
    if model is not None:
        results["offline"] = {"score": score(model, ENV, 10, args.seed), "episode": episode(model, args.seed)}
    for variant in args.variants:
        if variant in results:
            continue
        model = VADT.load(zip_path, dataset=data, env=make_vec_env(ENV, n_envs=1, seed=args.seed))
        fine_tune(model, variant, args.online_steps)
        result: dict[str, Any] = {"score": score(model, ENV, 10, args.seed), "episode": episode(model, args.seed)}
        buffer = model.replay_buffer
        if buffer is not None:
            ends = np.cumsum(buffer.episode_lengths) - 1
            returns = np.add.reduceat(buffer.rewards[: buffer.size], ends - np.asarray(buffer.episode_lengths) + 1)
            result["online_episodes"] = [{"episode": i, "end": np.round(buffer.next_states[e], 2).tolist(),
                                          "return": round(float(returns[i]), 2)}
                                         for i, e in enumerate(ends) if i % 5 == 0]  # fmt: skip
        results[variant] = result
        print(variant, result["score"], flush=True)
        path.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
