"""Gymnasium wrappers that make goal-conditioned environments speak SB3's conventions."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym


class SuccessInfoWrapper(gym.Wrapper):
    """
    Copy ``info["success"]`` (PointMaze, AntMaze) into ``info["is_success"]``, the key SB3 reads.

    ``EvalCallback`` logs ``eval/success_rate`` from ``info["is_success"]`` at the end of each evaluation
    episode. Steps without ``"success"`` in their info are left unchanged.

    :param env: the environment to wrap
    """

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if "success" in info:
            info = {**info, "is_success": bool(info["success"])}
        return obs, reward, terminated, truncated, info
