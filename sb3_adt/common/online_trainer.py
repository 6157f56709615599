"""
The gradient step of :meth:`~sb3_adt.common.online.OnlineFineTuning.learn_online`: its samplers of offline and
online rows, the actor's batches labeled when drawn by the critic that acts, and one critic and one actor update.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from sb3_adt.common.online_buffer import MixedSampler
from sb3_adt.common.online_labels import LabeledSegments, PromptRange
from sb3_adt.common.samplers import SegmentSampler

if TYPE_CHECKING:
    from sb3_adt.common.online import OnlineFineTuning

#: Offsets of the online samplers' seeds from the model's (the offline samplers use seed and seed + 1).
SEED_OFFSETS = {"offline_critic": 2, "online_critic": 3, "online_segments": 4}


def offset_seed(seed: int | None, name: str) -> int | None:
    return None if seed is None else seed + SEED_OFFSETS[name]


def uniform_draws(sampler: SegmentSampler) -> SegmentSampler:
    """
    ``sampler``'s segments drawn uniformly, from its generator. Online, V-ADT and IQL draw their dataset segments
    so whatever their ``segment_sampling``: a weighted draw needs every segment's weight mass under the critic that
    acts, a pass over the dataset at every critic update, which the labels of the batch alone do without.
    """
    uniform = SegmentSampler(
        sampler.states, sampler.actions, sampler.prompts, sampler.weights, sampler.timesteps.cpu().numpy(),
        sampler.episode_starts, sampler.episode_lengths, sampler.context_len, device=sampler.device,
        anchor=sampler.anchor,
    )  # fmt: skip
    uniform.rng = sampler.rng  # the model's saved random state goes on being the one drawn from
    return uniform


class OnlineTrainer:
    """
    The samplers of one ``learn_online`` and its gradient step. The online samplers are rebuilt before any step
    that follows a new episode (a copy of the buffer's rows, no forward pass). The actor's batches are labeled when
    drawn by the critic that acts (:class:`~sb3_adt.common.online_labels.LabeledSegments`); DT's, which have no
    critic, keep their returns-to-go.

    :param model: the model that fine-tunes
    :param online_fraction: the online share of a batch once the buffer holds ``ramp`` steps
    :param ramp: the buffer's steps at which the online share reaches ``online_fraction``
    """

    def __init__(self, model: OnlineFineTuning, online_fraction: float, ramp: int) -> None:
        self.model = model
        self.has_critic = model.policy.critic is not None
        self.critic_samples: MixedSampler | None = None
        if self.has_critic:
            offline = model._make_transition_sampler()
            # Not the pretraining's stream again: the same seed would redraw its first batches.
            offline.rng = np.random.default_rng(offset_seed(model.seed, "offline_critic"))
            self.critic_samples = MixedSampler(offline, None, online_fraction, ramp)
        assert model._segment_sampler is not None
        offline_segments = model._segment_sampler
        if self.has_critic and offline_segments.draw == "weighted":
            offline_segments = uniform_draws(offline_segments)
        self.segments = MixedSampler(offline_segments, None, online_fraction, ramp)
        # The actor was trained on the dataset's labels (those of the critic it starts with).
        self.prompt_range = PromptRange(model.policy.high_level.prompt_dim)
        self.prompt_range.widen(offline_segments.prompts)
        label = model._relabel if self.has_critic else None
        self.actor_samples = LabeledSegments(self.segments, label, model.device, self.prompt_range,
                                             version=lambda: model._online_critic_updates)  # fmt: skip
        self._seen = -1

    def take_new_episodes(self) -> None:
        model, buffer = self.model, self.model.replay_buffer
        if buffer is None or not buffer.n_episodes or buffer.n_added == self._seen:
            return
        data = buffer.as_data()
        if self.critic_samples is not None:
            self.critic_samples.online = model._online_transition_sampler(data, self.critic_samples.online)
        self.segments.online = model._online_segment_sampler(data, self.segments.online)
        self._seen = buffer.n_added

    def update(self) -> dict[str, Any]:
        """One critic step (when there is a critic) and one actor step on the mixed batches; their logs."""
        model = self.model
        self.take_new_episodes()
        logs: dict[str, Any] = {}
        if self.critic_samples is not None:
            logs.update({f"critic_{k}": v for k, v in model._critic_update(self.critic_samples).items()})
            model._online_critic_updates += 1
        logs.update(model.train_step(self.actor_samples))
        return logs
