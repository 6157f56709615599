"""Optimizer construction shared by the transformer and the critics."""

from __future__ import annotations

import inspect
from collections.abc import Iterable
from typing import Any

import torch as th


def make_optimizer(
    optimizer_class: type[th.optim.Optimizer], params: Iterable[th.nn.Parameter], **kwargs: Any
) -> th.optim.Optimizer:
    """
    ``optimizer_class(params, **kwargs)``, with torch's multi-tensor implementation chosen where it has one.

    Adam and AdamW get ``fused=True`` (one kernel over all parameters, on CPU as on CUDA; the default on CPU is a
    Python loop over the parameters, several times slower at the critics' and the transformer's sizes), other torch
    optimizers that take ``foreach`` get ``foreach=True``. The math is the same; ``kwargs`` that set either win.

    :param optimizer_class: the optimizer class
    :param params: the parameters to optimize
    :param kwargs: the optimizer's arguments (``lr``, ``weight_decay``, ...)
    """
    if "fused" not in kwargs and "foreach" not in kwargs:
        accepted = inspect.signature(optimizer_class.__init__).parameters
        if issubclass(optimizer_class, th.optim.Adam | th.optim.AdamW) and "fused" in accepted:
            kwargs["fused"] = True
        elif "foreach" in accepted:
            kwargs["foreach"] = True
    return optimizer_class(params, **kwargs)
