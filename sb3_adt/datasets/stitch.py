"""
A tiny task whose best behavior is reachable only by stitching trajectories (the ADT paper's a->b->c / d->b->e),
with a trap for return-conditioned policies.

A point moves in the plane. Starting points ``a`` = (-1, 1) and ``d`` = (-1, -1), a shared middle point
``b`` = (0, 0), and three ends: ``c`` = (1, 1), which pays a little (0.1 per step), ``e`` = (1, -1), which
pays a lot (1 per step), and a dead end ``f`` = (0, 1.3) next to ``a``, which pays a medium reward (0.25 per
step). The dataset holds three kinds of trajectory: a->b->c (return about 1.3) and a->f (about 4.5), which start
at ``a``, and d->b->e (about 14), which starts at ``d``. The evaluation env starts at ``a``: no trajectory of the
data that starts there reaches ``e``, yet the straight line a->b->e, the first half of an a->b->c trajectory and
the second half of a d->b->e one, earns the high return.

The trap: a->b and d->b earn nothing, so without the ``f`` branch a return-conditioned policy (DT) prompted
with the dataset's best return (about 14) would go a->b (the only way out of ``a`` in the data), arrive at ``b``
still holding the high return-to-go, and follow d->b->e: it would stitch by accident. With the branch, the
highest return from ``a`` in the data is the a->f one, so a return-to-go above every return seen at ``a`` pulls
DT towards ``f`` (first action up-right, where a->b goes down-right) and away from ``b``. A learned value
(V-ADT's prompt and AWR weights) instead sees ``b``'s continuation to ``e``: V along a->b inherits V(b), which
the expectile takes from the d->b->e actions, so the in-sample optimum from ``a`` goes through ``b`` to ``e``.
"""

from __future__ import annotations

from typing import Any, cast

import gymnasium as gym
import minari
import numpy as np
from gymnasium import spaces

from sb3_adt.datasets._writer import check_can_write, evaluate_returns, make_episode_buffer, recipe, write_dataset

STITCH_ENV_ID = "sb3_adt/Stitch-v0"
STITCH_EPISODE_STEPS = 20

POINT_A = np.array([-1.0, 1.0])
POINT_B = np.array([0.0, 0.0])
POINT_C = np.array([1.0, 1.0])
POINT_D = np.array([-1.0, -1.0])
POINT_E = np.array([1.0, -1.0])
POINT_F = np.array([0.0, 1.3])


class StitchEnv(gym.Env):
    """
    Point in the plane with a branching point ``b``; reward per step 1 near ``e``, 0.1 near ``c``, 0.25 near ``f``.

    No terminations: episodes end by the time limit of the registration (20 steps).

    :param start: where episodes start: ``"a"`` (the evaluation start), ``"d"``, or ``"both"`` (each with
        probability 1/2, the data's start distribution). ``reset(options={"start": ...})`` overrides it.
    :param step_size: largest move per step along each axis (an action of 1 moves this far)
    :param start_noise: half-width of the uniform noise on the start position
    :param goal_radius: distance within which the point is at ``c``, ``e`` or ``f``
    :param c_reward: reward per step at ``c`` (``e`` pays 1)
    :param f_reward: reward per step at the dead end ``f``
    :param render_mode: ``"rgb_array"`` (what SB3's ``make_vec_env`` asks for) draws the plane, the three ends
        and the point as an image; None renders nothing
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}
    #: Side of the square image of ``render()``, in pixels.
    render_size = 96

    def __init__(
        self,
        start: str = "a",
        step_size: float = 0.25,
        start_noise: float = 0.05,
        goal_radius: float = 0.3,
        c_reward: float = 0.1,
        f_reward: float = 0.25,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if start not in ("a", "d", "both"):
            raise ValueError(f"start must be 'a', 'd' or 'both', got {start!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self.start = start
        self.step_size = step_size
        self.start_noise = start_noise
        self.goal_radius = goal_radius
        self.c_reward = c_reward
        self.f_reward = f_reward
        self.observation_space = spaces.Box(-1.5, 1.5, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._position = POINT_A.copy()

    def _obs(self) -> np.ndarray:
        return self._position.astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        start = (options or {}).get("start", self.start)
        if start == "both":
            start = "a" if self.np_random.random() < 0.5 else "d"
        if start not in ("a", "d"):
            raise ValueError(f"start must be 'a', 'd' or 'both', got {start!r}")
        origin = POINT_A if start == "a" else POINT_D
        self._position = origin + self.np_random.uniform(-self.start_noise, self.start_noise, size=2)
        return self._obs(), {"start": start}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._position = np.clip(self._position + self.step_size * action, -1.5, 1.5)
        at_e = bool(np.linalg.norm(self._position - POINT_E) <= self.goal_radius)
        at_c = bool(np.linalg.norm(self._position - POINT_C) <= self.goal_radius)
        at_f = bool(np.linalg.norm(self._position - POINT_F) <= self.goal_radius)
        reward = 1.0 if at_e else (self.c_reward if at_c else (self.f_reward if at_f else 0.0))
        return self._obs(), reward, False, False, {"success": at_e, "at_c": at_c, "at_f": at_f}

    def render(self) -> np.ndarray | None:
        """
        With ``render_mode="rgb_array"``, an RGB image (``render_size`` square, uint8) of the plane [-1.5, 1.5]^2:
        the ends ``c`` (yellow), ``e`` (green) and ``f`` (orange) as discs of the goal radius, the point in blue.
        None otherwise.
        """
        if self.render_mode != "rgb_array":
            return None
        size = self.render_size
        # Pixel centers in plane coordinates, y up (row 0 is the top of the image).
        coords = (np.arange(size) + 0.5) / size * 3.0 - 1.5
        x, y = np.meshgrid(coords, coords[::-1])
        image = np.full((size, size, 3), 255, dtype=np.uint8)
        for center, color in ((POINT_C, (230, 200, 0)), (POINT_E, (0, 170, 0)), (POINT_F, (240, 130, 0))):
            image[np.hypot(x - center[0], y - center[1]) <= self.goal_radius] = color
        image[np.hypot(x - self._position[0], y - self._position[1]) <= 0.08] = (0, 60, 220)
        return image


def register_stitch_env() -> None:
    """Register ``sb3_adt/Stitch-v0`` with Gymnasium (idempotent)."""
    if STITCH_ENV_ID not in gym.registry:
        gym.register(
            id=STITCH_ENV_ID,
            entry_point="sb3_adt.datasets.stitch:StitchEnv",
            max_episode_steps=STITCH_EPISODE_STEPS,
        )


def _towards(position: np.ndarray, target: np.ndarray, step_size: float) -> np.ndarray:
    # Proportional action that lands on the target instead of oscillating around it.
    return np.clip((target - position) / step_size, -1.0, 1.0)


def stitched_policy(obs: np.ndarray, step_size: float = 0.25) -> np.ndarray:
    """
    The optimal behavior from ``a``: first half of an a->b->c trajectory, second half of a d->b->e one.

    Heads for ``b`` until it is reached (x close to 0), then for ``e``. Not in the data.

    :param obs: position (x, y)
    :param step_size: the env's step size
    :return: action in [-1, 1]^2
    """
    position = np.asarray(obs, dtype=np.float64)
    target = POINT_B if position[0] < POINT_B[0] - 0.1 else POINT_E
    return _towards(position, target, step_size).astype(np.float32)


@recipe
def make_stitch_dataset(
    n_episodes: int = 200,
    seed: int = 0,
    dataset_id: str | None = None,
    overwrite: bool = False,
    action_noise: float = 0.1,
    n_ref_episodes: int = 20,
) -> minari.MinariDataset:
    """
    Make the stitching dataset: a->b->c, a->f and d->b->e trajectories only.

    Starts ``a`` and ``d`` have probability 1/2 each; from ``a`` the trajectory goes a->b->c or a->f with
    probability 1/2 each (so 1/4, 1/4 and 1/2 of the episodes).

    The data env spec is ``sb3_adt/Stitch-v0`` with ``start="both"``; the evaluation env is
    ``sb3_adt/Stitch-v0`` (start ``a``). Reference scores on the evaluation env: min = random actions,
    max = :func:`stitched_policy`.

    :param n_episodes: number of episodes (20 steps each)
    :param seed: seed of the starts and of the action noise; the same seed gives the same data
    :param dataset_id: Minari id; default ``sb3_adt/stitch-v0``
    :param overwrite: replace an existing dataset with this id
    :param action_noise: std of the Gaussian noise on the scripted actions, so that the two kinds of
        trajectory overlap around ``b``
    :param n_ref_episodes: episodes averaged by each reference score
    :return: the dataset
    """
    dataset_id = dataset_id or "sb3_adt/stitch-v0"
    existing = check_can_write(dataset_id, overwrite)
    if existing is not None:
        return existing
    register_stitch_env()
    env = gym.make(STITCH_ENV_ID, start="both")
    step_size = cast(StitchEnv, env.unwrapped).step_size
    rng = np.random.default_rng(seed)
    episodes = []
    for episode in range(n_episodes):
        obs, info = env.reset(seed=seed if episode == 0 else None)
        if info["start"] == "d":
            waypoint, end = POINT_B, POINT_E
        elif rng.random() < 0.5:
            waypoint, end = POINT_B, POINT_C
        else:
            waypoint, end = None, POINT_F
        passed_b: bool | np.bool_ = waypoint is None
        observations, actions, rewards = [obs], [], []
        done, truncated = False, False
        while not done:
            position = obs.astype(np.float64)
            passed_b = passed_b or np.linalg.norm(position - POINT_B) <= 0.15 or position[0] >= POINT_B[0]
            # The waypoint is None only when passed_b starts True.
            action = _towards(position, end if passed_b else cast(np.ndarray, waypoint), step_size)
            action = np.clip(action + action_noise * rng.standard_normal(2), -1.0, 1.0).astype(np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            done = terminated or truncated
        n = len(rewards)
        truncations = np.zeros(n, dtype=bool)
        truncations[-1] = truncated
        episodes.append(
            make_episode_buffer(
                episode_id=episode,
                observations=np.stack(observations),
                actions=np.stack(actions),
                rewards=np.array(rewards),
                terminations=np.zeros(n, dtype=bool),
                truncations=truncations,
                seed=seed if episode == 0 else None,
            )
        )

    eval_env = gym.make(STITCH_ENV_ID)
    ref_min = evaluate_returns(eval_env, None, n_ref_episodes, seed=seed + 1)
    ref_max = evaluate_returns(eval_env, stitched_policy, n_ref_episodes, seed=seed + 2)
    description = (
        "Stitching task (ADT paper's a->b->c / d->b->e): a->b->c trajectories (0.1 per step at c), a->f "
        "trajectories to a dead end (0.25 per step at f, the best return from a in the data) and d->b->e "
        "trajectories (1 per step at e), scripted with Gaussian action noise std "
        f"{action_noise}; evaluation starts at a, where only stitching reaches e. {n_episodes} episodes of "
        f"{STITCH_EPISODE_STEPS} steps, truncations only. Reference scores over {n_ref_episodes} episodes: "
        f"random actions (min), the stitched scripted policy (max). Seed {seed}."
    )
    dataset = write_dataset(
        dataset_id,
        episodes,
        env=env,
        eval_env=eval_env,
        ref_min_score=float(ref_min.mean()),
        ref_max_score=float(ref_max.mean()),
        algorithm_name="scripted a->b->c, a->f and d->b->e with action noise",
        description=description,
        num_episodes_average_score=n_ref_episodes,
        overwrite=overwrite,
    )
    env.close()
    eval_env.close()
    return dataset
