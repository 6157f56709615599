"""
How well does a saved DT fit an episode's first steps, against its middle? Read from saved runs.

``SegmentSampler`` draws a segment's start uniformly in an episode, so step j < K of an episode is in only j + 1 of
the K segments that cover a middle step: an episode's first steps get the least loss. ``segment_ends.py`` trains
the same DT with segment ends drawn uniformly instead. For each saved DT model this prints, on the dataset and
teacher-forced (the data's own return-to-go, states and past actions, the model in eval mode):

- the action error (mean squared, actions in [-1, 1]) at the episode's steps t = 0, 1-4, 5-19, each with the history
  that evaluation gives there (the segment starts at t = 0), and at steps 100-119 and 500-519 for comparison;
- the same per half of a medium-expert dataset (its medium episodes come first, its expert episodes after);
- the model's first action from the evaluation env's reset (target return as in the suite), on the line from the
  medium half's mean first action (0) to the expert half's (1).

    python studies/dt_episode_start.py --dataset walker2d-medium-expert \\
        benchmark_results/cpu/runs/dt benchmark_results/probes/runs/dt-ends

Each argument is an algorithm's run folder (``<out>/runs/<algo>``); its ``<dataset>/seed_*/model.zip`` are read.
"""

from __future__ import annotations

import argparse
import os
import pathlib

import gymnasium as gym
import numpy as np
import torch as th

# The sibling script (this folder is on sys.path when a script in it runs): the same projection as there.
from medium_expert_blend import on_line

#: Step ranges of an episode whose action error is printed, each read from a segment that starts at its first step.
RANGES = {"t=0": (0, 1), "t=1-4": (1, 5), "t=5-19": (5, 20), "t=100-119": (100, 120), "t=500-519": (500, 520)}


def segment_errors(model, sampler, episodes: np.ndarray) -> dict[str, float]:  # type: ignore[no-untyped-def]
    """Teacher-forced squared action error over ``episodes``, per range of ``RANGES`` (episodes too short skipped)."""
    k = sampler.context_len
    errors: dict[str, float] = {}
    for name, (lo, hi) in RANGES.items():
        seg_start = (lo // k) * k
        keep = episodes[sampler.episode_lengths[episodes] >= hi]
        if len(keep) == 0:
            errors[name] = float("nan")
            continue
        rows = th.as_tensor(sampler.episode_starts[keep][:, None] + seg_start + np.arange(k)[None, :])
        with th.no_grad():
            pred = model.policy.transformer(
                sampler.prompts[rows], sampler.states[rows], sampler.actions[rows], sampler.timesteps[rows]
            )
        per_step = (pred - sampler.actions[rows]).pow(2).mean(-1)
        errors[name] = float(per_step[:, lo - seg_start : hi - seg_start].mean())
    return errors


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="algorithm run folders, e.g. benchmark_results/cpu/runs/dt")
    parser.add_argument("--dataset", default="walker2d-medium-expert", help="a dataset of the cpu suite")
    parser.add_argument("--minari-root", default="benchmark_results/minari", help="the suite's Minari storage")
    args = parser.parse_args()
    os.environ["MINARI_DATASETS_PATH"] = str(pathlib.Path(args.minari_root).resolve())
    th.set_num_threads(1)

    from stable_baselines3.common.logger import configure

    from sb3_adt.benchmark.suites import SUITES, load_offline_data
    from sb3_adt.dt import DT

    data, eval_spec, _ = load_offline_data(SUITES["cpu"].datasets[args.dataset])
    half = data.n_episodes // 2
    halves = {"all": np.arange(data.n_episodes), "medium": np.arange(half), "expert": np.arange(half, data.n_episodes)}
    env = gym.make(eval_spec)
    print("run, seed, half: " + ", ".join(RANGES) + " (mean squared action error); first action on the line")
    for run in args.runs:
        for path in sorted(pathlib.Path(run, args.dataset).glob("seed_*/model.zip")):
            model = DT.load(path, dataset=data, device="cpu")
            model.set_logger(configure(None, [""]))
            sampler = model._make_segment_sampler()
            model.policy.set_training_mode(False)
            first_actions = sampler.actions[th.as_tensor(data.episode_starts)].numpy()
            medium_mean, expert_mean = first_actions[:half].mean(0), first_actions[half:].mean(0)
            seed = int(path.parent.name.split("_")[1])
            obs, _ = env.reset(seed=10_000 + seed)
            action, _ = model.predict(obs[None], None, episode_start=np.array([True]), deterministic=True)
            first = on_line(np.clip(model.policy.scale_action(action[0]), -1.0, 1.0), medium_mean, expert_mean)
            for name, episodes in halves.items():
                errors = segment_errors(model, sampler, episodes)
                cells = ", ".join(f"{value:.4f}" for value in errors.values())
                tail = f"; first action {first:+.2f}" if name == "all" else ""
                print(f"{pathlib.Path(run).name}, {seed}, {name}: {cells}{tail}", flush=True)


if __name__ == "__main__":
    main()
