"""
Argument checks for the constructors. Each error names the argument, the value it got and the valid range, so
that a bad hyperparameter fails at construction rather than as a NaN loss (or an index error) hours later. The
space checks refuse a dataset or an env that sb3_adt cannot learn from, and say how to make one it can.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable
from typing import Any

import minari
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.utils import check_for_correct_spaces

from sb3_adt.common.datasets import GOAL_KEYS, OfflineData, is_goal_space, load_minari

ENV_HINT = (
    "Pass an env of the task the dataset was collected on (for a Minari dataset: "
    "dataset.recover_environment(eval_env=True))."
)


def _is_real(value: Any) -> bool:
    # bool is an int subclass; True as a learning rate is a typo, not 1.0.
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def check_int(name: str, value: Any, minimum: int = 1) -> None:
    """
    Raise unless ``value`` is an integer ``>= minimum``.

    :param name: the argument's name, as the user passed it
    :param value: its value
    :param minimum: the smallest valid value
    """
    if not isinstance(value, numbers.Integral) or isinstance(value, bool):
        raise TypeError(f"{name} must be an integer >= {minimum}, got {value!r} ({type(value).__name__})")
    if value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value}")


def check_range(
    name: str,
    value: Any,
    low: float = -math.inf,
    high: float = math.inf,
    low_open: bool = False,
    high_open: bool = False,
) -> None:
    """
    Raise unless ``value`` is a real number in the interval from ``low`` to ``high`` (NaN never is).

    :param name: the argument's name, as the user passed it
    :param value: its value
    :param low: lower bound
    :param high: upper bound
    :param low_open: whether ``low`` itself is excluded
    :param high_open: whether ``high`` itself is excluded
    """
    if high == math.inf:
        valid = f"{'>' if low_open else '>='} {low:g}"
    elif low == -math.inf:
        valid = f"{'<' if high_open else '<='} {high:g}"
    else:
        valid = f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    if not _is_real(value):
        raise TypeError(f"{name} must be a number {valid}, got {value!r} ({type(value).__name__})")
    above = value > low if low_open else value >= low
    below = value < high if high_open else value <= high
    # Written so that NaN, for which every comparison is False, fails too.
    if not (above and below):
        raise ValueError(f"{name} must be {valid}, got {value}")


def check_positive(name: str, value: Any) -> None:
    """Raise unless ``value`` is a real number > 0 (``inf`` allowed, e.g. no gradient clipping)."""
    check_range(name, value, 0.0, low_open=True)


def check_finite(name: str, value: Any) -> None:
    """Raise unless ``value`` is a finite real number."""
    if not _is_real(value):
        raise TypeError(f"{name} must be a finite number, got {value!r} ({type(value).__name__})")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value}")


def check_learning_rate(name: str, value: Any) -> None:
    """Raise unless ``value`` is a number > 0 or a schedule (a callable of the progress remaining)."""
    if callable(value):
        return
    if not _is_real(value):
        # YAML 1.1 reads "1e-4" (no dot) as a string, a common way to get here through rl-zoo3.
        raise TypeError(f"{name} must be a number > 0 or a schedule, got {value!r} ({type(value).__name__})")
    check_range(name, value, 0.0, low_open=True)


def check_choice(name: str, value: Any, choices: Iterable[Any]) -> None:
    """Raise unless ``value`` is one of ``choices``."""
    choices = tuple(choices)
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")


def check_net_arch(name: str, value: Any) -> None:
    """Raise unless ``value`` is None (the default) or a list of layer sizes, each an integer >= 1."""
    if value is None:
        return
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        raise TypeError(f"{name} must be a list of layer sizes (integers >= 1), got {value!r}")
    for size in value:
        check_int(f"every layer size of {name}", size, 1)


def accepted_arguments(cls: type) -> set[str]:
    """
    The keyword arguments that ``cls(...)`` accepts: the parameters of its ``__init__`` and, as long as each passes
    ``**kwargs`` on, of its bases'.
    """
    import inspect

    names: set[str] = set()
    for klass in cls.__mro__:
        if "__init__" not in klass.__dict__:
            continue
        parameters = inspect.signature(klass.__dict__["__init__"]).parameters.values()
        names |= {p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
        if not any(p.kind is p.VAR_KEYWORD for p in parameters):
            break
    return names - {"self"}


def check_keywords(name: str, given: Iterable[str], cls: type, fixed: Iterable[str] = ()) -> None:
    """
    Raise for the keys of ``given`` that ``cls`` does not accept (or that are ``fixed`` by the caller), naming the
    closest valid one.

    :param name: what the keys are (``"policy_kwargs"``)
    :param given: the keys
    :param cls: the class they are for
    :param fixed: keys that ``cls`` accepts but the caller sets itself
    """
    import difflib

    valid = sorted(accepted_arguments(cls) - set(fixed) - {"observation_space", "action_space", "lr_schedule"})
    for key in given:
        if key not in valid:
            close = difflib.get_close_matches(key, valid, n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"{name} has an unknown key {key!r} for {cls.__name__}.{hint} Valid keys: {valid}.")


def check_constructor_keywords(cls: type, given: dict[str, Any], refused: dict[str, str]) -> None:
    """
    Raise for a keyword that ``cls(...)`` does not take, naming the algorithm and the closest valid keyword (where
    Python's own error names only ``__init__``), or, for the arguments of a related algorithm that do not apply to
    ``cls``, saying why.

    :param cls: the algorithm class being built
    :param given: the keyword arguments of the call
    :param refused: keyword -> why ``cls`` does not take it
    """
    import difflib

    valid = sorted(accepted_arguments(cls) - {"_init_setup_model"})
    for key, value in given.items():
        if key in valid or key == "_init_setup_model":
            continue
        if key in refused:
            raise ValueError(f"{cls.__name__} does not take {key}={value!r}: {refused[key]}")
        close = difflib.get_close_matches(key, valid, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise TypeError(
            f"{cls.__name__}() got an unexpected keyword argument {key!r}.{hint} "
            f"See help({cls.__name__}) for its arguments."
        )


def check_not_vec_normalize(env: Any) -> None:
    """
    Refuse an env wrapped in SB3's ``VecNormalize``: the model normalizes observations with its dataset's statistics
    itself, so normalized observations would be normalized twice (and DT's return-to-go would be decremented by
    normalized rewards), with wrong actions and no error.
    """
    from stable_baselines3.common.vec_env import VecEnv, VecNormalize, unwrap_vec_normalize

    wrapper = unwrap_vec_normalize(env) if isinstance(env, VecEnv) else None
    if not isinstance(wrapper, VecNormalize) or not (wrapper.norm_obs or wrapper.norm_reward):
        return
    raise ValueError(
        "The env is wrapped in VecNormalize, but sb3_adt models normalize observations themselves with the "
        "statistics of their dataset (saved with the model): VecNormalize would normalize them a second time, "
        "with other statistics, and the model would act on wrong inputs. Pass the VecEnv without VecNormalize "
        "(its .venv); with rl-zoo3, remove `normalize: true` from the config."
    )


def check_finite_observations(parts: dict[str, np.ndarray], n_envs: int) -> None:
    """
    Refuse an observation with NaN or inf, naming the envs and parts that hold one: in the context it would make
    every later action of its env NaN (the next observations attend to it), silently.

    :param parts: the observation's arrays (one per goal dict key; the key ``""`` for a Box observation)
    :param n_envs: the number of envs of the batch
    """
    bad, where = np.zeros(n_envs, dtype=bool), []
    for key, array in parts.items():
        rows = ~np.isfinite(array.reshape(n_envs, -1)).all(axis=1)
        if rows.any():
            bad |= rows
            where.append(f"observation[{key!r}]" if key else "the observation")
    if bad.any():
        envs = np.flatnonzero(bad).tolist()
        raise ValueError(
            f"predict() got a non-finite value (NaN or inf) in {' and '.join(where)} of env "
            f"{', '.join(map(str, envs))}. It would enter that env's context and make every later action NaN, so "
            "it is refused: find what makes the env return it (or replace it before predict), and start that env's "
            "next episode with episode_start=True."
        )


def check_action_space(action_space: spaces.Space, source: str) -> None:
    """Refuse actions that the transformer, which regresses bounded continuous actions, cannot take."""
    if not isinstance(action_space, spaces.Box):
        raise ValueError(
            f"{source} has action space {action_space}; sb3_adt supports only continuous Box action spaces "
            "(the transformer regresses actions through tanh). Use a dataset/env with Box actions."
        )
    if not np.all(np.isfinite(action_space.low)) or not np.all(np.isfinite(action_space.high)):
        raise ValueError(f"{source} has an unbounded action space {action_space}; its bounds must be finite.")


def check_observation_space(observation_space: spaces.Space, source: str) -> None:
    """Refuse observations that the MLP critics and the transformer, which take flat vector states, cannot take."""
    parts = (
        {k: observation_space[k] for k in GOAL_KEYS} if is_goal_space(observation_space) else {"": observation_space}
    )
    for key, space in list(parts.items()):
        if key and isinstance(space, spaces.Dict):
            # A dict part (Kitchen's goals) is flattened into a Box, which its leaves must allow.
            parts.pop(key)
            parts.update({f"{key}/{sub}": leaf for sub, leaf in space.spaces.items()})
    for key, space in parts.items():
        under = f" under '{key}'" if key else ""
        if isinstance(space, spaces.Box) and len(space.shape) == 3 and space.dtype == np.uint8:
            raise ValueError(
                f"{source} has image observations {space}{under}; sb3_adt's critic and transformer take flat vector "
                "states. Encode the images into feature vectors first (e.g. with a pretrained encoder) and record "
                "the dataset and the env with those, or flatten them (gymnasium.wrappers.FlattenObservation)."
            )
        if not isinstance(space, spaces.Box):
            raise ValueError(
                f"{source} has observation space {space}{under}; sb3_adt takes Box (vector) observations or goal "
                f"dicts with keys {GOAL_KEYS}. "
                "One-hot encode discrete observations into a Box first (e.g. with a gymnasium ObservationWrapper), "
                "for the dataset and the env alike."
            )


def check_spaces(observation_space: spaces.Space, action_space: spaces.Space, source: str) -> None:
    """Refuse the spaces of a dataset or an env (``source`` names it in the error) that sb3_adt cannot take."""
    check_observation_space(observation_space, source)
    check_action_space(action_space, source)


def check_env_spaces(env: GymEnv, observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Raise unless the env's spaces are those of the model or dataset (SB3's check, with a hint)."""
    try:
        check_for_correct_spaces(env, observation_space, action_space)
    except ValueError as error:
        raise ValueError(f"The env does not match the model/dataset: {error}. {ENV_HINT}") from None


def check_dataset_spaces(data: OfflineData, observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Raise unless the spaces of ``data`` are those of the model (a dataset attached to a built model)."""
    if data.observation_space != observation_space or data.action_space != action_space:
        raise ValueError(
            f"Dataset '{data.dataset_id}' spaces ({data.observation_space}, {data.action_space}) do not match "
            f"the model's ({observation_space}, {action_space})."
        )


def check_episode_lengths(data: OfflineData, context_len: int) -> None:
    """Refuse a dataset of only one-step episodes for a transformer that is meant to see histories."""
    # One-step episodes are valid data, but when every episode has one step a transformer never sees a history:
    # most often the episodes were split per transition when the dataset was made.
    if context_len > 1 and int(data.episode_lengths.max()) == 1:
        raise ValueError(
            f"Dataset '{data.dataset_id}' has only episodes of 1 step, so a transformer with context_len="
            f"{context_len} never sees a history. Record whole episodes in the dataset (one Minari episode per "
            "env episode, not per transition), or train a Markov policy (IQL, or context_len=1)."
        )


def check_switch(name: str, value: Any) -> None:
    """
    Raise unless ``value`` is True, False (numpy's too) or ``"auto"``: 1, 0.0 or ``"yes"`` are refused, not read as
    a switch.

    :param name: the argument's name, for the message
    :param value: its value
    """
    if isinstance(value, (bool, np.bool_)) or (isinstance(value, str) and value == "auto"):
        return
    raise ValueError(f"{name} must be True, False or 'auto', got {value!r}")


def check_training_arguments(
    *,
    bf16: Any,
    compile: Any,
    learning_rate: Any,
    batch_size: Any,
    context_len: Any,
    warmup_steps: Any,
    max_grad_norm: Any,
    critic_steps: Any,
    critic_batch_size: Any,
    reward_scale: Any,
    reward_shift: Any,
) -> None:
    """Raise for the first invalid argument of ``OfflineAlgorithm`` (those that every algorithm shares)."""
    check_switch("bf16", bf16)
    check_switch("compile", compile)
    check_learning_rate("learning_rate", learning_rate)
    check_int("batch_size", batch_size, 1)
    check_int("context_len", context_len, 1)
    check_int("warmup_steps", warmup_steps, 0)
    check_positive("max_grad_norm", max_grad_norm)
    check_int("critic_steps", critic_steps, 0)
    check_int("critic_batch_size", critic_batch_size, 1)
    check_finite("reward_scale", reward_scale)
    check_finite("reward_shift", reward_shift)


def load_checked_data(
    dataset: str | minari.MinariDataset | OfflineData | None, download: bool, context_len: int
) -> OfflineData | None:
    """
    The data of ``dataset``, once its spaces (before it is read: an image dataset is refused without being read)
    and its episode lengths are checked.

    :param dataset: a Minari dataset id, a ``MinariDataset``, an :class:`OfflineData` or None (then None)
    :param download: download a dataset id that is not present locally
    :param context_len: the transformer's context length
    """
    source: minari.MinariDataset | OfflineData | None = (
        load_minari(dataset, download) if dataset is not None and not isinstance(dataset, OfflineData) else dataset
    )
    if source is not None:
        name = source.id if isinstance(source, minari.MinariDataset) else source.dataset_id
        # Before flattening: an image dataset is refused without being read.
        check_spaces(source.observation_space, source.action_space, f"Dataset '{name}'")
    data = OfflineData.from_minari(source) if isinstance(source, minari.MinariDataset) else source
    if data is not None:
        check_episode_lengths(data, context_len)
    return data
