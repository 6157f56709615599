"""
The sb3_adt part of a saved model's zip: its metadata file, the atomic write, the random state that training
resumes from, the checks ``load`` makes before building anything, and :func:`model_info`
(``python -m sb3_adt info model.zip``) to show a zip's metadata without loading it.

A model zip is Stable-Baselines3's (``data``, one ``.pth`` per state dict, ``system_info.txt``) plus
``sb3_adt.json``: the algorithm, the seed, the dataset id, the training counters and the package versions
(:func:`model_info` shows them). SB3's part holds the policy with its critic, the optimizers of the transformer and
of the critic, the counters ``num_timesteps``, ``_n_updates``, ``_critic_num_timesteps`` and ``critic_pretrained``,
and the random state that training continues from (torch's generator, which drives dropout, and the segment
sampler's: :func:`training_rng_state`; and the critic sampler's, in a save made by ``pretrain_critic``'s
``checkpoint`` while the critic pretrains, so that its pretraining goes on from that step).

Exact resume: a model saved after N steps (by ``save``, or by a ``CheckpointCallback``), loaded with
``load(path, dataset=...)`` and trained on with ``learn(M, reset_num_timesteps=False)`` ends with the same weights,
optimizer states and counters, bit for bit on CPU, as one ``learn(N + M)`` with the same seed and dataset. Nothing
is redrawn: the critic is restored, not pretrained again, the relabeled segments are recomputed from it, and the
samplers and torch's generator continue from their saved states. This needs the same learning rate at every step
in both runs: always true of a constant learning rate (the default) whose warm-up ends within the first call
(``warmup_steps <= N / 10``, see ``OfflineAlgorithm.warmup_length``), and with a schedule or a longer warm-up only
when the checkpoint comes from that ``learn(N + M)`` call (a separate ``learn(N)`` computes its progress and its
warm-up over N steps). On CUDA, bitwise equality also needs deterministic kernels
(``torch.use_deterministic_algorithms``).
"""

from __future__ import annotations

import base64
import io
import json
import os
import pathlib
import platform
import secrets
import zipfile
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple, cast

import numpy as np
import torch as th

from sb3_adt.common.validation import ENV_HINT

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm

METADATA_FILE = "sb3_adt.json"
METADATA_FORMAT = 1
# Where a zip's first local file header starts: a file with it that zipfile cannot open was cut short.
_ZIP_MAGIC = b"PK\x03\x04"


def package_versions() -> dict[str, str]:
    """Versions of the packages a model's training depends on, and of Python."""
    import gymnasium
    import minari
    import numpy
    import stable_baselines3
    import torch

    from sb3_adt.version import __version__

    return {
        "sb3_adt": __version__,
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "gymnasium": gymnasium.__version__,
        "minari": minari.__version__,
        "numpy": numpy.__version__,
        "python": platform.python_version(),
    }


def model_metadata(model: Any) -> dict[str, Any]:
    """The contents of the zip's ``sb3_adt.json`` for ``model`` (an ``OfflineAlgorithm``) as it is now."""
    return {
        "format": METADATA_FORMAT,
        "algorithm": type(model).__name__,
        "algorithm_class": f"{type(model).__module__}.{type(model).__qualname__}",
        "seed": None if model.seed is None else int(model.seed),
        "dataset_id": getattr(model, "dataset_id", None),
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(model._n_updates),
        "critic_pretrained": bool(model.critic_pretrained),
        "critic_num_timesteps": int(model._critic_num_timesteps),
        "versions": package_versions(),
    }


def add_metadata(archive_file: io.BufferedIOBase, metadata: dict[str, Any]) -> None:
    """Append ``sb3_adt.json`` to a model zip written by SB3 (``archive_file`` open for reading and writing)."""
    archive_file.seek(0)
    with zipfile.ZipFile(archive_file, mode="a") as archive:
        archive.writestr(METADATA_FILE, json.dumps(metadata, indent=2))


def write_atomically(path: pathlib.Path, write: Callable[[io.BufferedIOBase], None]) -> None:
    """
    Write a file with ``write(file)`` so that an interrupted or failed write leaves a previous file at ``path``
    whole: into ``<path>.tmp-<random>`` in the same folder, renamed onto ``path`` once complete.

    :param path: the file (``.zip`` is appended when it has no suffix, as in SB3)
    :param write: writes the contents to the open binary file it is given (open for reading and writing)
    """
    if path.suffix == "":
        path = pathlib.Path(f"{path}.zip")
    if path.is_dir():
        raise IsADirectoryError(
            f"Cannot save to '{path}': it is a folder. Pass a file path such as {path / 'model.zip'}."
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{secrets.token_hex(4)}")
    # Mode 0o666 lets the umask set the permissions, as for a file made by open(path, "wb").
    fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "w+b") as file:
            write(file)
            file.flush()
            # On disk before the rename, so that a crash cannot leave an empty file under the final name.
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_model_file(path: str | pathlib.Path | io.BufferedIOBase, write: Callable[[io.BufferedIOBase], None]) -> None:
    """
    Write a model zip with ``write(file)``: to a path atomically (:func:`write_atomically`), to a stream only once
    the zip is complete.

    :param path: a file path or a binary stream
    :param write: writes the zip to the open binary file it is given (open for reading and writing)
    """
    if isinstance(path, (str, pathlib.Path)):
        write_atomically(pathlib.Path(path), write)
    else:
        buffer = io.BytesIO()
        write(buffer)
        path.write(buffer.getvalue())


def _encode_rng(state: th.Tensor) -> str:
    return base64.b64encode(state.cpu().numpy().tobytes()).decode()


def _decode_rng(text: str) -> th.Tensor:
    return th.frombuffer(bytearray(base64.b64decode(text)), dtype=th.uint8)


def torch_rng_state(device: th.device) -> dict[str, str]:
    """Torch's generators (of the CPU, and of ``device`` when it is a CUDA device), JSON-serializable."""
    state = {"torch": _encode_rng(th.get_rng_state())}
    if device.type == "cuda":
        state["torch_cuda"] = _encode_rng(th.cuda.get_rng_state(device))
    return state


def training_rng_state(device: th.device, segment_sampler: Any | None) -> dict[str, Any]:
    """
    The random state training continues from, JSON-serializable: torch's generators (:func:`torch_rng_state`),
    the segment sampler's (None before it is made) and numpy's global one (:func:`numpy_rng_state`).
    """
    state: dict[str, Any] = torch_rng_state(device)
    state["segment_sampler"] = None if segment_sampler is None else segment_sampler.get_rng_state()
    state["numpy"] = numpy_rng_state()
    return state


def numpy_rng_state() -> dict[str, Any]:
    """
    Numpy's global generator, JSON-serializable. Offline training never draws from it, but SB3's action noise
    (``NormalActionNoise``, ``OrnsteinUhlenbeckActionNoise``) does, so ``learn_online`` resumes it.
    """
    state = np.random.get_state(legacy=False)
    return {**state, "state": {"key": state["state"]["key"].tolist(), "pos": int(state["state"]["pos"])}}


def restore_numpy_rng_state(state: dict[str, Any]) -> None:
    """Set numpy's global generator to a :func:`numpy_rng_state`."""
    inner = {"key": np.asarray(state["state"]["key"], dtype=np.uint32), "pos": state["state"]["pos"]}
    np.random.set_state({**state, "state": inner})


def restore_torch_rng_state(state: dict[str, Any], device: th.device) -> None:
    """Set torch's generators to a :func:`torch_rng_state` (the CUDA one only on a CUDA device)."""
    # Global, as the reseeding in SB3's load is: dropout draws from torch's default generator.
    th.set_rng_state(_decode_rng(state["torch"]))
    if "torch_cuda" in state and device.type == "cuda":
        th.cuda.set_rng_state(_decode_rng(state["torch_cuda"]), device)


def resolve_load_path(path: str | pathlib.Path) -> pathlib.Path:
    """The file ``load`` reads: ``path``, else ``path.zip`` (Stable-Baselines3's rule)."""
    path = pathlib.Path(path)
    with_suffix = pathlib.Path(f"{path}.zip")
    if path.is_file():
        return path
    if with_suffix.is_file():
        return with_suffix
    if path.is_dir():
        raise IsADirectoryError(f"'{path}' is a folder, not a model file: pass the path of a zip saved by model.save.")
    raise FileNotFoundError(f"No model file '{path}' (nor '{with_suffix}').")


def _read_json(archive: zipfile.ZipFile, member: str, name: str) -> dict[str, Any]:
    try:
        return json.loads(archive.read(member))
    except (zipfile.BadZipFile, ValueError) as error:
        raise ValueError(f"'{name}' is corrupted: its '{member}' cannot be read ({error}).") from None


def _check_archive(archive: zipfile.ZipFile, name: str, algorithm: type | None) -> ModelZip:
    """What an open model zip holds (its metadata and its saved attributes); raises if it is not a model."""
    names = set(archive.namelist())
    if "data" not in names:
        raise ValueError(
            f"'{name}' is a zip file but not a saved model: it has no 'data' entry (an sb3_adt or "
            f"Stable-Baselines3 model zip has 'data', 'policy.pth' and '{METADATA_FILE}')."
        )
    data = _read_json(archive, "data", name)
    if METADATA_FILE in names:
        metadata = _read_json(archive, METADATA_FILE, name)
        saved = metadata.get("algorithm")
        if algorithm is not None and saved != algorithm.__name__:
            raise ValueError(f"'{name}' holds a {saved} model, not a {algorithm.__name__}: load it with {saved}.load.")
        return ModelZip(metadata, frozenset(data))
    # Without our metadata the policy's module tells an older sb3_adt zip from another library's.
    policy = data.get("policy_class", {})
    module = policy.get("__module__", "?") if isinstance(policy, dict) else "?"
    if not module.startswith("sb3_adt."):
        raise ValueError(
            f"'{name}' is not an sb3_adt model: it has no '{METADATA_FILE}' and its policy comes from '{module}' "
            "(a Stable-Baselines3 zip? load it with the class that saved it)."
        )
    aliases = {} if algorithm is None else cast("type[BaseAlgorithm]", algorithm).policy_aliases
    if algorithm is not None and module not in {cls.__module__ for cls in aliases.values()}:
        raise ValueError(
            f"'{name}' holds a model of another sb3_adt algorithm (its policy comes from '{module}'), not a "
            f"{algorithm.__name__}: load it with the class that saved it."
        )
    return ModelZip(None, frozenset(data))


class ModelZip(NamedTuple):
    """What :func:`read_model_file` found in a model zip, read without building anything."""

    #: its ``sb3_adt.json`` (None for a zip of an sb3_adt that did not write it)
    metadata: dict[str, Any] | None
    #: the names of the attributes it saved (the keys of its ``data``)
    attributes: frozenset[str]


def read_model_file(path: str | pathlib.Path | io.BufferedIOBase, algorithm: type | None = None) -> ModelZip | None:
    """
    Check that ``path`` is a whole sb3_adt model zip (of ``algorithm`` when given) before anything is built, and
    read its metadata and saved attribute names; the file is only read. Each error names the file and what is
    wrong with it.

    :param path: a path (``.zip`` is tried when missing, as in SB3) or a binary stream
    :param algorithm: the class that will load it, e.g. ``VADT``
    :return: what it holds; None for a stream that cannot seek (read once: SB3's own checks are all there is)
    """
    if not isinstance(path, (str, pathlib.Path)):
        if not (hasattr(path, "seekable") and path.seekable()):
            return None
        start = path.tell()
        try:
            with zipfile.ZipFile(path) as archive:
                return _check_archive(archive, getattr(path, "name", repr(path)), algorithm)
        except zipfile.BadZipFile as error:
            raise ValueError(f"The stream {path!r} is not a whole zip file ({error}).") from None
        finally:
            path.seek(start)
    file = resolve_load_path(path)
    size = file.stat().st_size
    if size == 0:
        raise ValueError(f"'{file}' is empty (0 bytes): not a saved model (a copy or a save that failed?).")
    with file.open("rb") as stream:
        head = stream.read(len(_ZIP_MAGIC))
        try:
            with zipfile.ZipFile(stream) as archive:
                return _check_archive(archive, str(file), algorithm)
        except zipfile.BadZipFile as error:
            if head == _ZIP_MAGIC:
                raise ValueError(
                    f"'{file}' is truncated or corrupted ({size} bytes; {error}): it starts as a zip but its end "
                    "is missing or damaged. Copy it again, or load an earlier checkpoint."
                ) from None
            raise ValueError(
                f"'{file}' is not a zip file (it starts with {head!r}): sb3_adt models are the zip files that "
                "model.save writes."
            ) from None


def check_model_file(path: str | pathlib.Path | io.BufferedIOBase, algorithm: type | None = None) -> dict | None:
    """
    Check that ``path`` is a whole sb3_adt model zip (of ``algorithm`` when given), as :func:`read_model_file`.

    :param path: a path (``.zip`` is tried when missing, as in SB3) or a seekable binary stream
    :param algorithm: the class that will load it, e.g. ``VADT``
    :return: the zip's ``sb3_adt.json`` (None for a zip of an sb3_adt that did not write it)
    """
    found = read_model_file(path, algorithm)
    return None if found is None else found.metadata


def prepare_model_load(
    path: str | pathlib.Path | io.BufferedIOBase, algorithm: type
) -> tuple[pathlib.Path | io.BufferedIOBase, ModelZip]:
    """
    The file or stream that ``algorithm.load`` gives SB3, checked and read by :func:`read_model_file`.

    :param path: a path (``.zip`` is tried when missing) or a binary stream (read once when it cannot seek)
    :param algorithm: the class that will load it
    """
    if isinstance(path, (str, pathlib.Path)):
        path = resolve_load_path(path)  # the file checked is the file SB3 reads
    elif not (hasattr(path, "seekable") and path.seekable()):
        path = io.BytesIO(path.read())  # read once: its version must be known before SB3 reads it
    return path, cast(ModelZip, read_model_file(path, algorithm))  # a path or a seekable stream by now


def prepare_load(
    path: str | pathlib.Path | io.BufferedIOBase, algorithm: type
) -> tuple[pathlib.Path | io.BufferedIOBase, dict | None]:
    """
    The file or stream that ``algorithm.load`` gives SB3, checked by :func:`read_model_file`, and its metadata.

    :param path: a path (``.zip`` is tried when missing) or a binary stream (read once when it cannot seek)
    :param algorithm: the class that will load it
    """
    path, found = prepare_model_load(path, algorithm)
    return path, found.metadata


def explain_load_error(error: ValueError, path: Any) -> ValueError | None:
    """
    The error that ``load`` raises instead of SB3's ``error`` while reading ``path``, or None to raise SB3's as it is.
    """
    if isinstance(error.__cause__, zipfile.BadZipFile):
        # The zip's directory was whole (check_model_file): a member's bytes are damaged.
        return ValueError(f"'{path}' is corrupted: {error.__cause__}. Copy it again, or load an earlier checkpoint.")
    # SB3 checks the spaces before it builds anything; only the wording is ours.
    if "spaces do not match" not in str(error):
        return None
    return ValueError(f"The env does not match the model/dataset: {error}. {ENV_HINT}")


def saved_version(metadata: dict[str, Any] | None) -> tuple[int, ...]:
    """
    The sb3_adt version that wrote a zip, from its ``sb3_adt.json`` (``check_model_file``'s result), as a tuple of
    ints; ``(0, 1, 0)`` for a zip without one (only sb3_adt 0.1.0 wrote none).
    """
    text = ((metadata or {}).get("versions") or {}).get("sb3_adt", "0.1.0")
    numbers = []
    for part in str(text).split("."):
        digits = "".join(c for c in part if c.isdigit()) if part[:1].isdigit() else ""
        if not digits:
            break
        numbers.append(int(digits))
    return tuple(numbers) or (0, 1, 0)


def model_info(path: str | pathlib.Path) -> dict[str, Any]:
    """
    The metadata of a saved model, read from its zip without building the model: the algorithm, the seed, the
    dataset id, the training counters and the versions of the packages it was saved with.

    :param path: the model zip (``.zip`` is tried when missing)
    :return: the contents of the zip's ``sb3_adt.json``
    """
    metadata = check_model_file(path)
    if metadata is None:
        raise ValueError(
            f"'{path}' has no '{METADATA_FILE}': it was saved by an sb3_adt that did not write one. Load it and "
            "save it again to add it."
        )
    return metadata


def format_model_info(info: dict[str, Any]) -> str:
    """:func:`model_info` as aligned ``key: value`` lines."""
    rows = [(key, value) for key, value in info.items() if key != "versions"]
    rows += [(f"version {key}", value) for key, value in info.get("versions", {}).items()]
    width = max(len(key) for key, _ in rows)
    return "\n".join(f"{key:<{width}}  {value}" for key, value in rows)
