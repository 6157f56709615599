"""
What decides the branch at the stitch task's middle point b: V-ADT's prompt or its state? (issue 43)

A V-ADT run of the ``cpu-time`` suite (its ``model.zip``) is rolled out from ``a``, ``--episodes`` episodes with
resets seeded ``10_000 + episode`` (other starts than the benchmark's evaluations, from the same distribution). At
the step where the episode reaches b (the first state within ``--radius`` of it) the prompt of that one step is
shifted by each of ``--shifts`` (in the prompt's units, V(s) times the prompt scale), the rest of the episode is
rolled out with the model's own prompts, and the return is recorded. A prompt that decides the branch shows as a
return that flips between ``c`` (about 1.3) and ``e`` (13.0) with the shift, where the unshifted episodes split
between the two.

    python studies/stitch_branch_prompt.py RUN/model.zip --out benchmark_results/cpu-time/stitch_branch/NAME.json

where RUN is a run's folder, ``benchmark_results/cpu-time/runs/<algorithm>/stitch/seed_<k>`` (the zip is not kept in
the repository; the JSON is).
"""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from sb3_adt import VADT
from sb3_adt.benchmark.training import source_commit
from sb3_adt.datasets.stitch import POINT_B, STITCH_ENV_ID


@contextlib.contextmanager
def shifted_prompt(model: VADT, shift: float) -> Iterator[None]:
    """Inside the block the high level's prompt is its own plus ``shift``; its own again after, whatever happens."""
    high_level = model.policy.high_level
    own = high_level.forward
    high_level.forward = lambda states: own(states) + shift  # type: ignore[method-assign]
    try:
        yield
    finally:
        high_level.forward = own  # type: ignore[method-assign]


def rollout(model: VADT, seed: int, radius: float, shift: float) -> dict[str, Any]:
    """One evaluation episode, the prompt shifted by ``shift`` at the first step within ``radius`` of b."""
    env = gym.make(STITCH_ENV_ID)
    obs, _ = env.reset(seed=10_000 + seed)
    state, start, total, branch = None, np.array([True]), 0.0, None
    for t in range(20):
        at_branch = branch is None and float(np.linalg.norm(obs[:2] - POINT_B)) < radius
        if at_branch:
            with th.no_grad():
                states = model.policy.normalize(th.as_tensor(obs[None], dtype=th.float32))
                prompt = model.policy.high_level(states)
                prompt = float(prompt.item()) if prompt.numel() else None  # a model without a prompt has none
                # The critic's view of the two ways on: towards e (the d -> b -> e rows' action) and towards c.
                q_e, q_c = (float(model.policy.critic.q_value(states, th.tensor([way])).item())
                            for way in ([1.0, -1.0], [1.0, 1.0]))  # fmt: skip
                value = float(model.policy.critic.value(states).item())
            branch = {"step": t, "state": np.round(obs, 3).tolist(), "prompt": prompt and round(prompt, 3),
                      "v": round(value, 2), "q_towards_e": round(q_e, 2), "q_towards_c": round(q_c, 2)}  # fmt: skip
        with shifted_prompt(model, shift if at_branch else 0.0):
            action, state = model.predict(obs[None], state=state, episode_start=start, deterministic=True)
        if at_branch:
            branch["action"] = np.round(action[0], 3).tolist()
        start = np.array([False])
        obs, reward, *_ = env.step(action[0])
        total += float(reward)
    return {"return": round(total, 2), "branch": branch}


def searched_rollout(model: VADT, seed: int, shifts: list[float]) -> dict[str, Any]:
    """
    One evaluation episode in which every step's prompt is V(s) plus the shift whose action the critic values most,
    ``argmax_shift Q(s, pi(s, V(s) + shift))``: the high level choosing its prompt by the critic that already prefers
    ``e``, in place of the in-sample V(s) alone.
    """
    env = gym.make(STITCH_ENV_ID)
    obs, _ = env.reset(seed=10_000 + seed)
    state, start, total, chosen = None, np.array([True]), 0.0, []
    for _ in range(20):
        states = model.policy.normalize(th.as_tensor(obs[None], dtype=th.float32))
        options = []
        for shift in shifts:
            with shifted_prompt(model, shift):
                action, next_state = model.predict(obs[None], state=state, episode_start=start, deterministic=True)
            with th.no_grad():
                scaled = th.as_tensor(model.policy.scale_action(action), dtype=th.float32)
                q = float(model.policy.critic.q_value(states, scaled).item())
            options.append((q, shift, action, next_state))
        q, shift, action, state = max(options, key=lambda option: option[0])
        chosen.append(shift)
        start = np.array([False])
        obs, reward, *_ = env.step(action[0])
        total += float(reward)
    return {"return": round(total, 2), "shifts": chosen}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", type=Path, help="a V-ADT zip trained on the stitch task")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--radius", type=float, default=0.15, help="distance to b at which the branch step is")
    parser.add_argument("--shifts", type=float, nargs="+", default=[-2.0, -1.0, 0.0, 1.0, 2.0])
    parser.add_argument(
        "--search",
        type=float,
        nargs="*",
        default=None,
        metavar="SHIFT",
        help="also roll out with every step's prompt chosen among V(s) + SHIFT by the critic's Q",
    )
    parser.add_argument("--out", type=Path, default=None, help="where to write the results (JSON)")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    model = VADT.load(args.model)
    # The traced step of predict() holds the prompt it was traced with: the eager step reads the shifted one.
    model.policy.traced_predict = False
    results: dict[str, Any] = {"model": str(args.model), "scale": float(getattr(model.policy.high_level, "scale", 1.0)),
                               "episodes": {}, **source_commit()}  # fmt: skip
    for episode in range(args.episodes):
        runs = {str(shift): rollout(model, episode, args.radius, shift) for shift in args.shifts}
        results["episodes"][str(episode)] = runs
        own = runs.get("0.0") or next(iter(runs.values()))
        print(episode, "prompt at b", own["branch"] and own["branch"]["prompt"],
              {shift: run["return"] for shift, run in runs.items()}, flush=True)  # fmt: skip
    if args.search:
        searched = {str(episode): searched_rollout(model, episode, args.search) for episode in range(args.episodes)}
        results["searched"] = {"shifts": args.search, "episodes": searched}
        print("searched prompts:", {episode: run["return"] for episode, run in searched.items()}, flush=True)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
