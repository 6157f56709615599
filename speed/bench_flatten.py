"""
Time of ``OfflineData.from_minari`` on a 1M-step Minari dataset (1000 episodes x 1000 steps, Hopper's 11/3 dims),
written once with Minari's own ``create_dataset_from_buffers`` (hdf5) under a temporary ``MINARI_DATASETS_PATH``.

    python speed/bench_flatten.py [--episodes 1000] [--steps 1000] [--root DIR] [--format hdf5]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np


def make_buffers(n_episodes: int, n_steps: int, obs_dim: int = 11, act_dim: int = 3, seed: int = 0) -> list:
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(seed)
    return [
        EpisodeBuffer(
            id=i,
            observations=rng.standard_normal((n_steps + 1, obs_dim), dtype=np.float32),
            actions=rng.uniform(-1, 1, (n_steps, act_dim)).astype(np.float32),
            rewards=rng.standard_normal(n_steps),
            terminations=np.zeros(n_steps, dtype=bool),
            truncations=np.r_[np.zeros(n_steps - 1, dtype=bool), True],
            infos={},
        )
        for i in range(n_episodes)
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=1000, help="steps per episode")
    parser.add_argument("--root", default=None, help="Minari storage to (re)use; a temporary one by default")
    parser.add_argument("--format", default="hdf5", choices=("hdf5", "arrow"))
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    os.environ["MINARI_DATASETS_PATH"] = args.root or tempfile.mkdtemp(prefix="sb3_adt-bench-")

    import gymnasium as gym
    import minari

    from sb3_adt.common.datasets import OfflineData

    dataset_id = f"bench/flat-{args.format}-{args.episodes}x{args.steps}-v0"
    if dataset_id not in minari.list_local_datasets():
        start = time.perf_counter()
        minari.create_dataset_from_buffers(
            dataset_id=dataset_id, buffer=make_buffers(args.episodes, args.steps),
            observation_space=gym.spaces.Box(-np.inf, np.inf, (11,), np.float32),
            action_space=gym.spaces.Box(-1.0, 1.0, (3,), np.float32),
            author="bench", author_email="bench@example.org", code_permalink="https://example.org",
            algorithm_name="random", data_format=args.format,
        )  # fmt: skip
        print(f"wrote {dataset_id} in {time.perf_counter() - start:.1f} s")
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        data = OfflineData.from_minari(dataset_id)
        times.append(time.perf_counter() - start)
    print(f"from_minari: {data.n_steps} steps, {data.n_episodes} episodes: "
          f"{min(times):.2f} s (best of {args.repeats}; all {', '.join(f'{t:.2f}' for t in times)})")  # fmt: skip


if __name__ == "__main__":
    main()
