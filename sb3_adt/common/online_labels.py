"""
The labels of the actor's batches in offline-to-online fine-tuning (:mod:`sb3_adt.common.online`): the prompts and
AWR weights of a drawn batch computed from the critic that acts, and the range of prompts the actor was trained on,
against which the prompts it acts on are checked.

Why per batch: V-ADT acts on the prompt V(s) of its current critic. Labels stored with the segments are those of
the critic at their last relabeling, so while the critic trains on online data the prompts the policy acts on drift
beyond those its actor trains on (on the stitch task a relabeling every 1,000 env steps broke the policy this way).
Labels computed when a batch is drawn come from the critic that acts, so that lag is zero by construction, and they
cost a critic pass over the batch's B x K rows, whatever the size of the dataset and the buffer (CORL's IQL
fine-tuning computes its advantages per batch in the same way).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch as th

from sb3_adt.common.samplers import SegmentBatch, SegmentSource

#: ``_relabel(rows, states, actions)``: prompts (n, prompt_dim) and loss weights (n,) of n rows.
Labeler = Callable[[np.ndarray, th.Tensor, th.Tensor], tuple[th.Tensor, th.Tensor]]


class PromptRange:
    """
    The per-dimension range of the prompts an actor was trained on, and the share of acting prompts outside it.

    :param prompt_dim: dimension of the prompt (0: nothing to check)
    """

    def __init__(self, prompt_dim: int) -> None:
        self.low = np.full(prompt_dim, np.inf)
        self.high = np.full(prompt_dim, -np.inf)
        #: Acting prompts checked, and those outside the range, since the last :meth:`reset_counts`.
        self.checked, self.outside = 0, 0
        #: The largest distance of an acting prompt beyond the range since the last :meth:`reset_counts`.
        self.largest_excess = 0.0

    def widen(self, prompts: th.Tensor, masks: th.Tensor | None = None) -> None:
        """
        Take the prompts of trained steps into the range.

        :param prompts: (..., prompt_dim)
        :param masks: (...) 1 on the real steps (padding is left out), or None for all
        """
        if len(self.low) == 0:
            return
        flat = prompts.detach().reshape(-1, len(self.low))
        if masks is not None:
            flat = flat[masks.reshape(-1) > 0]
        if len(flat) == 0:
            return
        values = flat.float().cpu().numpy()
        self.low = np.minimum(self.low, values.min(0))
        self.high = np.maximum(self.high, values.max(0))

    def check(self, prompts: np.ndarray) -> int:
        """
        Count the acting prompts (n, prompt_dim) outside the range; return how many are.

        :param prompts: the prompts the policy acts on at one env step, one row per env
        """
        if len(self.low) == 0 or not np.isfinite(self.low).all():
            return 0
        excess = np.maximum(self.low - prompts, prompts - self.high).max(-1)
        outside = int((excess > 0).sum())
        self.checked += len(prompts)
        self.outside += outside
        self.largest_excess = max(self.largest_excess, float(excess.max(initial=0.0)))
        return outside

    def reset_counts(self) -> None:
        self.checked, self.outside, self.largest_excess = 0, 0, 0.0


class LabeledSegments:
    """
    Segments drawn from ``sampler`` (the offline and online mix) with their prompts and loss weights replaced by
    those of ``label`` computed at the draw, under ``no_grad`` and in fp32 (as a relabeling computes them); the
    labels stored in the samplers are never read.

    :param sampler: the segments (a :class:`~sb3_adt.common.online_buffer.MixedSampler` of SegmentSamplers)
    :param label: the model's ``_relabel``, which reads the current critic; None keeps the stored labels (DT's
        returns-to-go, which no critic gives)
    :param device: the device of the batches
    :param prompt_range: the range the drawn prompts are taken into (the actor trains on them)
    :param version: called at every draw; its value is kept in :attr:`labeled_at` (the critic updates so far)
    """

    def __init__(
        self,
        sampler: SegmentSource,
        label: Labeler | None,
        device: th.device,
        prompt_range: PromptRange,
        version: Callable[[], int],
    ) -> None:
        self.sampler, self.label, self.device = sampler, label, device
        self.prompt_range, self.version = prompt_range, version
        #: The last batch drawn, and the critic version that labeled it (for diagnostics and tests).
        self.last_batch: SegmentBatch | None = None
        self.labeled_at = -1

    def sample(self, batch_size: int) -> SegmentBatch:
        batch = self.sampler.sample(batch_size)
        if self.label is None:
            self.prompt_range.widen(batch.prompts, batch.masks)
            self.last_batch, self.labeled_at = batch, self.version()
            return batch
        n, k = batch.masks.shape
        rows = np.asarray(batch.indices).reshape(-1)
        with th.no_grad(), th.autocast(device_type=self.device.type, enabled=False):
            prompts, weights = self.label(rows, batch.states.reshape(n * k, -1), batch.actions.reshape(n * k, -1))
        batch = batch._replace(
            prompts=prompts.reshape(n, k, -1) * batch.masks[..., None], weights=weights.reshape(n, k) * batch.masks
        )
        self.prompt_range.widen(batch.prompts, batch.masks)
        self.last_batch, self.labeled_at = batch, self.version()
        return batch
