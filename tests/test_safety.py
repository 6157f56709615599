"""
Safety: no network at import or in training, weights loaded with ``weights_only=True``, YAML read with
``safe_load``, and no ``eval``/``exec`` in the package.
"""

import ast
import inspect
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import stable_baselines3.common.save_util as save_util
import torch as th
import yaml

import sb3_adt
from sb3_adt import VADT
from sb3_adt.zoo.launcher import main as zoo_main

PACKAGE = Path(sb3_adt.__file__).parent
SOURCES = sorted(PACKAGE.rglob("*.py"))

# Run in a fresh interpreter, so that every import happens with the network blocked.
NO_NETWORK = r"""
import socket, sys

attempts = []

def refuse(*args, **kwargs):
    attempts.append(repr(args)[:120])
    raise OSError("network access blocked by tests/test_safety.py")

socket.socket.connect = socket.socket.connect_ex = refuse
socket.create_connection = socket.getaddrinfo = refuse
try:
    socket.create_connection(("127.0.0.1", 9))
except OSError:
    pass
assert len(attempts) == 1, "the network guard is not in place"
attempts.clear()

import importlib, pkgutil
import sb3_adt
for module in pkgutil.walk_packages(sb3_adt.__path__, "sb3_adt."):
    importlib.import_module(module.name)

import numpy as np
from sb3_adt import VADT
model = VADT(dataset=sys.argv[1], critic_steps=3, batch_size=4, critic_batch_size=8, context_len=3, seed=0,
             critic_net_arch=[8], policy_kwargs=dict(d_model=8, n_layers=1))
model.learn(3)
model.save(sys.argv[2])
VADT.load(sys.argv[2]).predict(np.zeros(3, np.float32))
assert not attempts, f"network access attempted: {attempts}"
print("OK", len(list(pkgutil.walk_packages(sb3_adt.__path__, "sb3_adt."))))
"""


def test_no_network_at_import_or_in_training(pendulum_dataset, minari_root, tmp_path):
    env = {**os.environ, "MINARI_DATASETS_PATH": str(minari_root), "PYTHONPATH": str(PACKAGE.parent)}
    result = subprocess.run(
        [sys.executable, "-c", NO_NETWORK, pendulum_dataset.id, str(tmp_path / "model.zip")],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    n_modules = int(result.stdout.split("OK")[-1])
    assert n_modules >= 40, result.stdout  # every subpackage was imported, not just the top level


def test_saved_weights_load_with_weights_only(pendulum_dataset, tmp_path):
    model = VADT(dataset=pendulum_dataset.id, critic_steps=0, critic_net_arch=[8],
                 policy_kwargs=dict(d_model=8, n_layers=1))  # fmt: skip
    model.save(tmp_path / "model.zip")
    with zipfile.ZipFile(tmp_path / "model.zip") as archive, archive.open("policy.pth") as f:
        weights = th.load(f, weights_only=True)
    expected = model.policy.state_dict()
    assert weights.keys() == expected.keys()
    for name, tensor in expected.items():
        th.testing.assert_close(weights[name], tensor)
    # The state normalization is part of the weights, not of the pickled data.
    assert "state_mean" in weights and "critic.v_net.0.weight" in weights


def _calls(tree: ast.AST) -> list[ast.Call]:
    return [node for node in ast.walk(tree) if isinstance(node, ast.Call)]


def _dotted(func: ast.expr) -> str:
    parts = []
    while isinstance(func, ast.Attribute):
        parts.append(func.attr)
        func = func.value
    if isinstance(func, ast.Name):
        parts.append(func.id)
    return ".".join(reversed(parts))


def unsafe_calls(source: str, filename: str) -> list[str]:
    """The unsafe calls of one source file, as ``filename:line name`` and what is wrong."""
    problems = []
    for call in _calls(ast.parse(source, filename)):
        name = _dotted(call.func)
        where = f"{filename}:{call.lineno} {name}"
        keywords = {k.arg: k.value for k in call.keywords}
        if name in ("th.load", "torch.load"):
            flag = keywords.get("weights_only")
            if not (isinstance(flag, ast.Constant) and flag.value is True):
                problems.append(f"{where} without weights_only=True")
        elif name in ("yaml.load", "yaml.unsafe_load", "yaml.full_load", "yaml.load_all"):
            problems.append(f"{where}: use yaml.safe_load")
        elif name in ("eval", "exec", "compile", "__import__", "pickle.load", "pickle.loads", "cloudpickle.loads"):
            problems.append(where)
        elif name in ("np.load", "numpy.load") and "allow_pickle" in keywords:
            problems.append(f"{where} with allow_pickle")
    return problems


def test_package_source_has_no_unsafe_loads_or_eval():
    assert len(SOURCES) > 30
    problems = [p for path in SOURCES for p in unsafe_calls(path.read_text(), str(path.relative_to(PACKAGE.parent)))]
    assert not problems, problems


def test_the_checker_flags_every_bad_pattern_and_passes_safe_code():
    # The source check above must be able to fail: the checker itself runs on a bad sample, one pattern a line.
    bad = (
        "import torch as th\nth.load('x')\ntorch.load('x', weights_only=False)\nyaml.load(s)\neval(text)\n"
        "np.load('a.npy', allow_pickle=True)\npickle.loads(b)\n"
    )
    assert unsafe_calls(bad, "bad.py") == [
        "bad.py:2 th.load without weights_only=True",
        "bad.py:3 torch.load without weights_only=True",
        "bad.py:4 yaml.load: use yaml.safe_load",
        "bad.py:5 eval",
        "bad.py:6 np.load with allow_pickle",
        "bad.py:7 pickle.loads",
    ]
    safe = "th.load('y', weights_only=True)\nyaml.safe_load(s)\nnp.load('a.npy')\nmodel.eval()\n"
    assert unsafe_calls(safe, "safe.py") == []


def test_stable_baselines3_loads_weights_with_weights_only():
    source = inspect.getsource(save_util.load_from_zip_file)
    loads = [call for call in _calls(ast.parse(source.strip())) if _dotted(call.func) in ("th.load", "torch.load")]
    assert loads, "SB3's loader no longer calls th.load: recheck how it reads policy.pth"
    for call in loads:
        assert any(k.arg == "weights_only" and getattr(k.value, "value", None) is True for k in call.keywords)


def test_zoo_config_with_a_python_tag_is_refused(tmp_path):
    marker = tmp_path / "marker"
    config = tmp_path / "evil.yml"
    config.write_text(f'Pendulum-v1:\n  dataset: !!python/object/apply:builtins.open ["{marker}", "w"]\n')
    with pytest.raises(yaml.constructor.ConstructorError, match="python/object/apply"):
        zoo_main(["train", "--algo", "vadt", "--env", "Pendulum-v1", "-conf", str(config), "-f", str(tmp_path)])
    assert not marker.exists()
