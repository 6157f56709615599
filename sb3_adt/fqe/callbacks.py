"""
Checkpoint selection from data: FQE on each checkpoint a training run writes (:class:`FQECheckpointCallback`) or on
a list of zips (:func:`rank_checkpoints`, ``python -m sb3_adt.fqe rank``), ranked by the estimated value.
"""

from __future__ import annotations

import contextlib
import pathlib
import time
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass
from typing import Any, cast

import minari
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.utils import get_device

from sb3_adt.common import save_util
from sb3_adt.common.datasets import OfflineData
from sb3_adt.common.offline_algorithm import OfflineAlgorithm
from sb3_adt.common.validation import check_int, load_checked_data
from sb3_adt.fqe.fqe import EVALUATED, FQE

#: FQE gradient steps per checkpoint when none are given.
DEFAULT_FQE_STEPS = 20_000


def algorithm_classes() -> dict[str, type[OfflineAlgorithm]]:
    """The model classes FQE evaluates, by the name a zip's metadata gives."""
    from sb3_adt import DT, GADT, HIQL, IQL, VADT

    return {cls.__name__: cls for cls in (VADT, GADT, DT, IQL, HIQL)}


def load_model(path: str | pathlib.Path, device: th.device | str = "auto") -> OfflineAlgorithm:
    """
    Load a saved model with the class its zip names (``sb3_adt.json``), without knowing the algorithm.

    :param path: a model zip written by ``model.save`` (``.zip`` is tried when missing)
    :param device: device to load on
    """
    metadata = save_util.check_model_file(path)
    name = (metadata or {}).get("algorithm")
    classes = algorithm_classes()
    if name not in classes:
        found = "no sb3_adt.json (a zip of sb3_adt 0.1.0)" if metadata is None else f"a {name} model"
        raise ValueError(
            f"'{path}' holds {found}: FQE evaluates the models of {EVALUATED}. Load it with its class and pass the "
            "model to FQE(model, dataset=...)."
        )
    return classes[name].load(path, device=device)


@dataclass
class CheckpointScore:
    """
    FQE's estimate of one checkpoint.

    :param path: the checkpoint's zip
    :param num_timesteps: the model's training steps when it was saved
    :param estimate: FQE's estimate of its policy's discounted value, in the env's reward units
    :param fqe_seconds: run time of the fit (the policy's actions and the Q iteration)
    """

    path: str
    num_timesteps: int
    estimate: float
    fqe_seconds: float


@contextlib.contextmanager
def random_state_kept(device: th.device) -> Iterator[None]:
    """
    Leave torch's and numpy's global random state as it was before the block: loading a model (its networks are
    initialized before the saved weights replace them) and fitting FQE draw from them.
    """
    numpy_state = np.random.get_state()
    try:
        with th.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            yield
    finally:
        np.random.set_state(numpy_state)


def score_zip(
    path: str | pathlib.Path,
    data: OfflineData,
    fqe_steps: int,
    fqe_kwargs: dict[str, Any],
    device: th.device | str = "auto",
    algorithm: type[OfflineAlgorithm] | None = None,
) -> CheckpointScore:
    """
    Load a saved model, fit FQE to it on ``data`` and return its estimate. The caller's random state (torch's,
    numpy's) is left as it was, so that a training run that evaluates its checkpoints draws what it would have drawn
    without.

    :param path: the model zip
    :param data: the dataset
    :param fqe_steps: FQE gradient steps
    :param fqe_kwargs: the arguments of :class:`~sb3_adt.fqe.FQE`
    :param device: device to load the model on
    :param algorithm: the model's class (None: the one its zip names)
    """
    started = time.perf_counter()
    with random_state_kept(get_device(device)):
        model = load_model(path, device) if algorithm is None else algorithm.load(path, device=device)
        fqe = FQE(model, dataset=data, **fqe_kwargs).learn(fqe_steps)
    return CheckpointScore(str(path), int(model.num_timesteps), fqe.estimate(), time.perf_counter() - started)


def rank(scores: Iterable[CheckpointScore]) -> list[CheckpointScore]:
    """The scores, highest estimate first."""
    return sorted(scores, key=lambda score: score.estimate, reverse=True)


def format_ranking(scores: Iterable[CheckpointScore]) -> str:
    """The ranking as a table: rank, estimate, steps, FQE seconds, path."""
    ranked = rank(scores)
    lines = [f"{'rank':>4}  {'estimate':>12}  {'steps':>9}  {'fqe s':>6}  path"]
    for i, score in enumerate(ranked, 1):
        lines.append(
            f"{i:>4}  {score.estimate:>12.4g}  {score.num_timesteps:>9}  {score.fqe_seconds:>6.0f}  {score.path}"
        )
    return "\n".join(lines)


def rank_checkpoints(
    paths: Iterable[str | pathlib.Path],
    dataset: str | minari.MinariDataset | OfflineData,
    fqe_steps: int = DEFAULT_FQE_STEPS,
    fqe_kwargs: dict[str, Any] | None = None,
    download: bool = False,
    device: th.device | str = "auto",
    verbose: int = 0,
) -> list[CheckpointScore]:
    """
    Fit FQE to each saved model and rank them by the estimate, best first (the dataset is read once).

    :param paths: model zips (any of VADT, GADT, DT, IQL, HIQL; mixed algorithms are fine)
    :param dataset: the dataset to evaluate on (a Minari id, a ``MinariDataset`` or an ``OfflineData``)
    :param fqe_steps: FQE gradient steps per model
    :param fqe_kwargs: arguments of :class:`~sb3_adt.fqe.FQE` (``gamma``, ``seed``, ...)
    :param download: download a dataset id that is not present locally
    :param device: device to load the models on
    :param verbose: 1: print each score as it comes
    :return: the scores, highest estimate first
    """
    check_int("fqe_steps", fqe_steps)
    data = load_checked_data(dataset, download, context_len=1)
    assert data is not None
    scores = []
    for path in paths:
        score = score_zip(path, data, fqe_steps, dict(fqe_kwargs or {}), device)
        if verbose:
            print(f"{score.path}: {score.estimate:.4g} ({score.fqe_seconds:.0f} s)", flush=True)
        scores.append(score)
    return rank(scores)


class FQECheckpointCallback(CheckpointCallback):
    """
    SB3's ``CheckpointCallback`` that also fits FQE to every checkpoint it writes, and ranks them.

    Each zip is saved, loaded again and evaluated on the dataset (read once, at the start of training) while
    training waits; the training run's random state is left as it was, so the run goes on as it would have without
    the evaluation. ``fqe/estimate`` is recorded in the run's logger at the checkpoint's step, :attr:`scores` holds
    every checkpoint's score, :meth:`ranking` ranks them, and with ``verbose >= 1`` the ranking is printed when
    training ends.

    :param save_freq: save (and evaluate) a checkpoint every ``save_freq`` calls of the callback
    :param save_path: the folder of the checkpoints
    :param dataset: the dataset FQE evaluates on (a Minari id, a ``MinariDataset`` or an ``OfflineData``)
    :param fqe_steps: FQE gradient steps per checkpoint
    :param fqe_kwargs: arguments of :class:`~sb3_adt.fqe.FQE` (``gamma``, ``seed``, ...)
    :param name_prefix: common prefix of the saved models
    :param download: download a dataset id that is not present locally
    :param verbose: 0 no output, 1 the checkpoints and their estimates, 2 debug
    """

    def __init__(
        self,
        save_freq: int,
        save_path: str,
        dataset: str | minari.MinariDataset | OfflineData,
        fqe_steps: int = DEFAULT_FQE_STEPS,
        fqe_kwargs: dict[str, Any] | None = None,
        name_prefix: str = "rl_model",
        download: bool = False,
        verbose: int = 0,
    ) -> None:
        super().__init__(save_freq, save_path, name_prefix=name_prefix, verbose=verbose)
        check_int("fqe_steps", fqe_steps)
        self.dataset = dataset
        self.fqe_steps = fqe_steps
        self.fqe_kwargs = dict(fqe_kwargs or {})
        self.download = download
        self.scores: list[CheckpointScore] = []
        self._data: OfflineData | None = None

    def _init_callback(self) -> None:
        super()._init_callback()
        if self._data is None:
            self._data = load_checked_data(self.dataset, self.download, context_len=1)

    def _on_step(self) -> bool:
        due = self.n_calls % self.save_freq == 0
        result = super()._on_step()
        if due:
            assert self._data is not None
            path = self._checkpoint_path(extension="zip")
            algorithm = cast(type[OfflineAlgorithm], type(self.model))
            score = score_zip(path, self._data, self.fqe_steps, self.fqe_kwargs, self.model.device, algorithm)
            self.scores.append(score)
            self.logger.record("fqe/estimate", score.estimate)
            if self.verbose >= 1:
                print(f"FQE estimate of {path}: {score.estimate:.4g} ({score.fqe_seconds:.0f} s)", flush=True)
        return result

    def ranking(self) -> list[CheckpointScore]:
        """The checkpoints' scores, highest estimate first."""
        return rank(self.scores)

    def _on_training_end(self) -> None:
        if self.verbose >= 1 and self.scores:
            print(format_ranking(self.scores), flush=True)


def scores_to_json(scores: Iterable[CheckpointScore]) -> list[dict[str, Any]]:
    """The scores as JSON-ready dicts, in the order given."""
    return [asdict(score) for score in scores]
