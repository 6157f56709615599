"""
Where bfloat16 and ``torch.compile`` pay: ``bf16="auto"`` and ``compile="auto"`` of the algorithms.

With ``bf16`` on, the forward passes of every training step run under bfloat16 autocast, those of the critic
pretraining (``_critic_update``) and of the transformer (or MLP actor). The weights, the optimizers, the output
layers of the critics and MLP actors, the targets and every loss stay fp32; relabeling the dataset (prompts,
advantages, weights) runs in fp32 (even inside a caller's autocast region) and ``predict`` ignores ``bf16``. It
pays on CPUs with native bf16 units (AMX on Sapphire Rapids, AVX-512 BF16 on Zen 4) and costs on those without
(Zen 3, AVX2 only), which is what ``"auto"`` checks; ``tests/test_speed.py`` checks that V-ADT learns as well
with it as without. The figures, per kind of CPU, are in BENCHMARKS.md.

With ``compile`` on, the forward pass and loss of each training step (the transformer's, and the critics' losses)
run as graphs compiled by ``torch.compile`` (inductor); backward, clipping and the optimizers stay as they are.
The compile costs tens of seconds per graph on a CPU, once per process, and gains little per step at the ``cpu``
suite's shapes (BENCHMARKS.md), so ``"auto"`` compiles only runs of at least :data:`COMPILE_AUTO_MIN_STEPS` steps.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal, TypeVar

import torch as th

#: ``compile="auto"`` compiles a run (the critic pretraining, or one ``learn``) of at least this many steps: at the
#: gain measured in BENCHMARKS.md, a compile of tens of seconds pays back only after tens of thousands of steps.
COMPILE_AUTO_MIN_STEPS = 100_000

F = TypeVar("F", bound=Callable[..., Any])


#: The CPU units that run bf16 matrix products natively, by the helper of ``torch.cpu`` that detects each (private
#: helpers of torch >= 2.3: without them bf16 is taken as emulated).
_CPU_BF16_UNITS = {"_is_amx_tile_supported": "AMX", "_is_avx512_bf16_supported": "AVX-512 BF16"}


def cpu_bf16_units() -> list[str]:
    """This CPU's units that run bf16 natively, as torch detects them: ``"AMX"``, ``"AVX-512 BF16"``, both or none."""
    return [label for name, label in _CPU_BF16_UNITS.items() if getattr(th.cpu, name, lambda: False)()]


def cpu_model() -> str:
    """
    This machine's CPU: its model name with its family and model numbers, which tell apart the generations that share
    a name (``"AMD EPYC (family 26 model 2)"``, as ``lscpu`` gives them), since speed figures differ between them.
    Read from ``/proc/cpuinfo``; elsewhere the platform's processor name.
    """
    import platform
    from pathlib import Path

    fields: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, sep, value = (part.strip() for part in line.partition(":"))
            if sep and key in ("model name", "cpu family", "model"):
                fields.setdefault(key, value)  # the first processor's
    except OSError:
        pass
    name = fields.get("model name") or platform.processor() or platform.machine() or "unknown"
    if "cpu family" in fields and "model" in fields:
        return f"{name} (family {fields['cpu family']} model {fields['model']})"
    return name


def bf16_is_fast(device: th.device | str) -> bool:
    """
    Whether bfloat16 matmuls run natively on ``device``: a CUDA device that supports bf16, or a CPU with AMX or
    AVX-512 BF16 (elsewhere autocast emulates bf16 and is slower than fp32).
    """
    device = th.device(device)
    if device.type == "cuda":
        return th.cuda.is_available() and th.cuda.is_bf16_supported()
    return device.type == "cpu" and bool(cpu_bf16_units())


def bf16_choice(device: th.device | str) -> tuple[bool, str]:
    """
    What ``bf16="auto"`` picks on ``device``, and why (a sentence for the log).

    :param device: the model's device
    """
    device = th.device(device)
    fast = bf16_is_fast(device)
    if device.type == "cpu":
        units = cpu_bf16_units()
        why = f"this CPU has {' and '.join(units)}" if units else "this CPU has neither AMX nor AVX-512 BF16"
    else:
        why = f"{device.type} device {'with' if fast else 'without'} native bf16"
    return fast, f"bf16='auto' chose {'bf16' if fast else 'fp32'}: {why}"


def compile_enabled(compile: bool | Literal["auto"], steps: int) -> bool:
    """
    Whether a run of ``steps`` gradient steps runs compiled: ``compile`` itself, or with ``"auto"`` whether the run
    is long enough for the compile to pay (:data:`COMPILE_AUTO_MIN_STEPS`).
    """
    return steps >= COMPILE_AUTO_MIN_STEPS if compile == "auto" else bool(compile)


def compiled(fn: F) -> F:
    """
    ``torch.compile(fn)`` as the training steps use it. ``fallback_random`` keeps dropout's masks on torch's
    generator, drawn as in eager mode: the compiled step gives the eager losses and exact resume holds
    (inductor's own random kernels were also slower on CPU). ``dynamic=False``: a run's batch shapes never change,
    and a static graph is the faster one.
    """
    return th.compile(fn, dynamic=False, options={"fallback_random": True})  # type: ignore[return-value]
