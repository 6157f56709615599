"""DT's policy: the return-to-go prompt and the causal transformer, without a critic."""

from __future__ import annotations

from typing import Any

from sb3_adt.common.policies import HierarchicalTransformerPolicy
from sb3_adt.common.prompts import HighLevelPolicy, ReturnToGoPrompt


class DTPolicy(HierarchicalTransformerPolicy):
    """
    Decision Transformer as a hierarchical policy whose high level is the return-to-go: ``target_return`` at the
    first step, less every reward received (pass ``rewards`` to :meth:`predict`).

    :param target_return: desired episode return, in reward units
    :param return_scale: the prompt is ``return_to_go * return_scale`` (0.001 for MuJoCo)
    :param tokens_per_step: 3 (DT's own tokenization: return-to-go, state, action) or 2 (``[R ; s]``, action)
    :param kwargs: see :class:`~sb3_adt.common.policies.HierarchicalTransformerPolicy`
    """

    high_level: ReturnToGoPrompt

    def __init__(
        self, *args: Any, target_return: float = 0.0, return_scale: float = 1.0, tokens_per_step: int = 3, **kwargs: Any
    ) -> None:
        self.target_return, self.return_scale = target_return, return_scale
        kwargs["tokens_per_step"] = tokens_per_step
        super().__init__(*args, **kwargs)
        self._arch.update(target_return=target_return, return_scale=return_scale)

    def make_high_level(self) -> HighLevelPolicy:
        return ReturnToGoPrompt(self.target_return, scale=self.return_scale)

    def set_target_return(self, target_return: float) -> None:
        """Change the desired return of the next episodes (saved with the model)."""
        self.high_level.target_return.fill_(float(target_return))
        self.target_return = float(target_return)
        self._arch["target_return"] = float(target_return)


TransformerPolicy = DTPolicy
