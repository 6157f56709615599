"""
Rank saved models by FQE's estimate of their value on a dataset, without an environment:

    python -m sb3_adt.fqe rank CHECKPOINT.zip [CHECKPOINT.zip ...] --dataset MINARI_ID [--steps N] [--gamma G]
"""

from __future__ import annotations

import argparse
import json
import sys

import torch as th


def rank_command(argv: list[str]) -> None:
    """``python -m sb3_adt.fqe rank``: fit FQE to each zip and print the ranking, best first."""
    from sb3_adt.fqe.callbacks import DEFAULT_FQE_STEPS, format_ranking, rank_checkpoints, scores_to_json

    parser = argparse.ArgumentParser(prog="python -m sb3_adt.fqe rank", description=rank_command.__doc__)
    parser.add_argument("paths", nargs="+", help="model zips written by model.save or a CheckpointCallback")
    parser.add_argument("--dataset", required=True, help="the Minari dataset id to evaluate on")
    parser.add_argument("--steps", type=int, default=DEFAULT_FQE_STEPS, help="FQE gradient steps per model")
    parser.add_argument("--gamma", type=float, default=0.99, help="discount factor of the estimated value")
    parser.add_argument("--learning-rate", type=float, default=1e-4, help="Adam learning rate of the Q network")
    parser.add_argument("--seed", type=int, default=0, help="seed of each FQE fit")
    parser.add_argument("--download", action="store_true", help="download the dataset if it is not local")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--json", default=None, help="also write the ranking to this JSON file")
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    fqe_kwargs = dict(gamma=args.gamma, learning_rate=args.learning_rate, seed=args.seed)
    try:
        scores = rank_checkpoints(args.paths, args.dataset, fqe_steps=args.steps, fqe_kwargs=fqe_kwargs,
                                  download=args.download, verbose=1)  # fmt: skip
    except (OSError, ValueError, TypeError) as error:
        parser.exit(1, f"error: {error}\n")
    print(format_ranking(scores))
    if args.json:
        with open(args.json, "w") as file:
            json.dump(scores_to_json(scores), file, indent=2)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] != ["rank"]:
        print(__doc__.strip(), file=sys.stderr)
        raise SystemExit(2)
    rank_command(argv[1:])


if __name__ == "__main__":
    main()
