"""
PointMaze "diverse" datasets made the way D4RL's maze2d and Minari's pointmaze datasets were made.

A planner over the maze cells (breadth-first shortest paths on the maze map of gymnasium-robotics) gives
waypoints towards a random goal, a PD controller with Gaussian action noise follows them, and the task is
continuing: when the goal is reached the environment draws a new random goal and the point goes on without
a reset. The stream is cut into episodes of a fixed length, all ended by truncation (PointMaze's task is
continuing, so it never terminates).
"""

from __future__ import annotations

from collections import deque
from typing import Any, cast

import gymnasium as gym
import minari
import numpy as np

from sb3_adt.datasets._writer import check_can_write, evaluate_returns, recipe, truncated_episode, write_dataset

#: maze name -> (gymnasium-robotics id of the data env, id of the evaluation env, default episode length)
MAZES: dict[str, tuple[str, str, int]] = {
    # There is no UMaze "Diverse" variant in gymnasium-robotics; PointMaze_UMaze-v3 already has one goal cell
    # and resets anywhere else.
    "umaze": ("PointMaze_UMaze-v3", "PointMaze_UMaze-v3", 300),
    "medium": ("PointMaze_Medium-v3", "PointMaze_Medium_Diverse_GR-v3", 600),
    "large": ("PointMaze_Large-v3", "PointMaze_Large_Diverse_GR-v3", 800),
}
DEFAULT_N_STEPS = 500_000
#: Radius within which PointMaze counts a goal as reached (reward and success use it; AntMaze uses the same).
GOAL_RADIUS = 0.45


def _register_maze_envs() -> None:
    # Importing gymnasium_robotics registers its environments; done lazily so that importing sb3_adt stays
    # cheap and does not print gymnasium-robotics' import-time warnings.
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)


class MazePlanner:
    """
    Shortest paths between the free cells of a maze map, by breadth-first search from each goal cell.

    :param maze_map: the maze map of gymnasium-robotics (1 is a wall, anything else is free)
    """

    def __init__(self, maze_map: list[list[Any]]) -> None:
        self.free = np.array([[cell != 1 for cell in row] for row in maze_map], dtype=bool)
        self._distances: dict[tuple[int, int], np.ndarray] = {}

    def distances_to(self, goal_cell: tuple[int, int]) -> np.ndarray:
        """
        Number of cell moves from every cell to ``goal_cell`` (-1 for walls and unreachable cells), cached.

        :param goal_cell: (row, column) of the goal
        :return: integer array of the map's shape
        """
        goal_cell = (int(goal_cell[0]), int(goal_cell[1]))
        if goal_cell not in self._distances:
            distances = np.full(self.free.shape, -1, dtype=np.int64)
            distances[goal_cell] = 0
            queue = deque([goal_cell])
            while queue:
                row, col = queue.popleft()
                for d_row, d_col in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                    nxt = (row + d_row, col + d_col)
                    if (
                        0 <= nxt[0] < self.free.shape[0]
                        and 0 <= nxt[1] < self.free.shape[1]
                        and self.free[nxt]
                        and distances[nxt] < 0
                    ):
                        distances[nxt] = distances[row, col] + 1
                        queue.append(nxt)
            self._distances[goal_cell] = distances
        return self._distances[goal_cell]

    def next_cell(self, cell: tuple[int, int], goal_cell: tuple[int, int]) -> tuple[int, int]:
        """
        The neighbor of ``cell`` one move closer to ``goal_cell`` (``cell`` itself once there).

        :param cell: current (row, column)
        :param goal_cell: goal (row, column)
        :return: next (row, column) on a shortest path
        """
        distances = self.distances_to(goal_cell)
        row, col = int(cell[0]), int(cell[1])
        if distances[row, col] <= 0:
            # At the goal, or in a cell the planner cannot use (noise pushed the point into a wall's
            # footprint): head for the goal directly and let the walls' collisions sort it out.
            return goal_cell
        for d_row, d_col in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            nxt = (row + d_row, col + d_col)
            inside = 0 <= nxt[0] < distances.shape[0] and 0 <= nxt[1] < distances.shape[1]
            if inside and distances[nxt] == distances[row, col] - 1:
                return nxt
        return goal_cell  # unreachable: every free cell of a connected maze has a closer neighbor


class WaypointController:
    """
    PD controller that follows the planner's waypoints (the next cell's center) and then the goal itself.

    :param maze: the ``Maze`` of a gymnasium-robotics maze env (``env.unwrapped.maze``)
    :param p_gain: proportional gain on the position error (D4RL's controller uses 10)
    :param d_gain: damping gain on the velocity (D4RL's controller uses 1)
    """

    def __init__(self, maze: Any, p_gain: float = 10.0, d_gain: float = 1.0) -> None:
        self.maze = maze
        self.planner = MazePlanner(maze.maze_map)
        self.p_gain = p_gain
        self.d_gain = d_gain

    def waypoint(self, position: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """
        Where the point should head next.

        :param position: (x, y) of the point
        :param goal: (x, y) of the goal
        :return: (x, y) of the waypoint
        """
        cell = tuple(self.maze.cell_xy_to_rowcol(position))
        goal_cell = tuple(self.maze.cell_xy_to_rowcol(goal))
        nxt = self.planner.next_cell(cell, goal_cell)
        if nxt == goal_cell:
            return np.asarray(goal, dtype=np.float64)
        return self.maze.cell_rowcol_to_xy(np.array(nxt))

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """
        Noise-free action for a PointMaze observation dict.

        :param obs: dict with ``observation`` (x, y, vx, vy) and ``desired_goal``
        :return: action in [-1, 1]^2, float32
        """
        state = obs["observation"]
        target = self.waypoint(state[:2], obs["desired_goal"])
        action = self.p_gain * (target - state[:2]) - self.d_gain * state[2:4]
        return np.clip(action, -1.0, 1.0).astype(np.float32)


def _collect_stream(
    env: gym.Env,
    controller: WaypointController,
    n_steps: int,
    episode_length: int,
    action_noise: float,
    truncate_on_success: bool,
    seed: int,
    progress: bool,
) -> list:
    """Step one continuing stream of the data env and cut it into episode buffers."""
    from tqdm.auto import tqdm

    rng = np.random.default_rng(seed)
    unwrapped: Any = env.unwrapped  # a gymnasium-robotics maze env (the package has no type hints)
    obs, _ = env.reset(seed=seed)
    keys = ("observation", "achieved_goal", "desired_goal")
    episodes: list = []
    ep_obs: dict[str, list[np.ndarray]] = {key: [obs[key]] for key in keys}
    ep_actions: list[np.ndarray] = []
    ep_rewards: list[float] = []

    def close_episode(next_obs: dict[str, np.ndarray]) -> dict[str, list[np.ndarray]]:
        observations = {key: np.stack(value) for key, value in ep_obs.items()}
        episodes.append(
            truncated_episode(
                len(episodes),
                observations,
                np.stack(ep_actions),
                np.array(ep_rewards),
                seed=seed if not episodes else None,
            )  # fmt: skip
        )
        ep_actions.clear()
        ep_rewards.clear()
        # The stream goes on without a reset: the next episode starts where this one stopped.
        return {key: [next_obs[key]] for key in keys}

    with tqdm(total=n_steps, desc="pointmaze", disable=not progress, unit="step", mininterval=1.0) as bar:
        for step in range(n_steps):
            action = controller(obs) + action_noise * rng.standard_normal(2)
            action = np.clip(action, -1.0, 1.0).astype(np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            # gymnasium-robotics builds the observation before drawing the next goal, so on the step that
            # reaches a goal the observation still shows the old one (Minari issue #265). Record the goal the
            # controller pursues from this state on, so that every observation shows the current goal.
            obs = dict(obs)
            obs["desired_goal"] = np.array(unwrapped.goal, dtype=np.float64)
            ep_obs["observation"].append(obs["observation"])
            ep_obs["achieved_goal"].append(obs["achieved_goal"])
            ep_obs["desired_goal"].append(obs["desired_goal"])
            ep_actions.append(action)
            ep_rewards.append(float(reward))
            if terminated:  # pragma: no cover - a continuing PointMaze never terminates
                raise RuntimeError("PointMaze terminated although continuing_task=True")
            last_step = step == n_steps - 1
            if len(ep_rewards) >= episode_length or truncated or last_step or (truncate_on_success and info["success"]):
                ep_obs = close_episode(obs)
            bar.update(1)
    return episodes


@recipe
def make_pointmaze_dataset(
    maze: str = "umaze",
    n_steps: int = DEFAULT_N_STEPS,
    seed: int = 0,
    dataset_id: str | None = None,
    overwrite: bool = False,
    episode_length: int | None = None,
    action_noise: float = 0.5,
    truncate_on_success: bool = False,
    reward_type: str = "sparse",
    n_ref_episodes: int = 20,
    progress: bool = False,
) -> minari.MinariDataset:
    """
    Make a PointMaze "diverse" dataset (D4RL maze2d / Minari D4RL/pointmaze style) in Minari's storage.

    The data env is ``PointMaze_<Maze>-v3`` with ``continuing_task=True, reset_target=True`` (goals and starts
    anywhere), its spec is recorded, and the evaluation env is the gymnasium-robotics ``..._Diverse_GR-v3``
    variant (``PointMaze_UMaze-v3`` for umaze). Reference scores are measured on the evaluation env:
    min = uniform random actions, max = the noise-free planner + PD controller.

    :param maze: ``"umaze"``, ``"medium"`` or ``"large"``
    :param n_steps: total number of transitions
    :param seed: seed of the env (goals, starts) and of the action noise; the same seed gives the same data
    :param dataset_id: Minari id; default ``sb3_adt/pointmaze-<maze>-diverse-v0`` (``-dense-`` when dense)
    :param overwrite: replace an existing dataset with this id
    :param episode_length: steps per episode; default the evaluation env's time limit (300 / 600 / 800)
    :param action_noise: std of the Gaussian noise added to the controller's actions (0.5 as in D4RL/Minari)
    :param truncate_on_success: also cut an episode when its goal is reached, as Minari's pointmaze sets do
    :param reward_type: ``"sparse"`` (1 within 0.45 of the goal) or ``"dense"`` (exp(-distance))
    :param n_ref_episodes: episodes averaged by each reference score
    :param progress: show progress bars
    :return: the dataset
    """
    if maze not in MAZES:
        raise ValueError(f"Unknown maze {maze!r}, choose one of {sorted(MAZES)}")
    if reward_type not in ("sparse", "dense"):
        raise ValueError(f"reward_type must be 'sparse' or 'dense', got {reward_type!r}")
    if n_steps < 1:
        raise ValueError("n_steps must be positive")
    data_id, eval_id, default_length = MAZES[maze]
    episode_length = default_length if episode_length is None else int(episode_length)
    suffix = "-dense" if reward_type == "dense" else ""
    dataset_id = dataset_id or f"sb3_adt/pointmaze-{maze}{suffix}-diverse-v0"
    existing = check_can_write(dataset_id, overwrite)
    if existing is not None:
        return existing
    _register_maze_envs()

    env = gym.make(
        data_id,
        continuing_task=True,
        reset_target=True,
        reward_type=reward_type,
        max_episode_steps=episode_length,
    )
    # The recorded spec carries the episode length as its time limit, but the data is one continuing stream
    # that is never reset (as in D4RL), so it is stepped below the TimeLimit wrapper and cut by our own count.
    stream_env = cast(gym.Wrapper, env).env
    controller = WaypointController(cast(Any, env.unwrapped).maze)  # gymnasium-robotics has no type hints
    episodes = _collect_stream(
        stream_env,
        controller,
        n_steps=n_steps,
        episode_length=episode_length,
        action_noise=action_noise,
        truncate_on_success=truncate_on_success,
        seed=seed,
        progress=progress,
    )

    eval_env = gym.make(eval_id, continuing_task=True, reset_target=False, reward_type=reward_type)
    ref_min = evaluate_returns(eval_env, None, n_ref_episodes, seed=seed + 1, progress=progress, desc="random ref")
    expert = WaypointController(cast(Any, eval_env.unwrapped).maze)
    ref_max = evaluate_returns(eval_env, expert, n_ref_episodes, seed=seed + 2, progress=progress, desc="expert ref")

    description = (
        f"PointMaze {maze} 'diverse' data: BFS planner over maze cells + PD controller (p=10, d=1) with Gaussian "
        f"action noise std {action_noise}, continuing task with random goals, {n_steps} steps cut into episodes of "
        f"{episode_length} steps (truncations only{', and at each reached goal' if truncate_on_success else ''}). "
        f"Observation desired_goal is the goal pursued from that state. Reference scores over {n_ref_episodes} "
        f"episodes of {eval_id}: random actions (min), noise-free controller (max). Seed {seed}."
    )
    dataset = write_dataset(
        dataset_id,
        episodes,
        env=env,
        eval_env=eval_env,
        ref_min_score=float(ref_min.mean()),
        ref_max_score=float(ref_max.mean()),
        algorithm_name="BFS waypoint planner + noisy PD controller",
        description=description,
        num_episodes_average_score=n_ref_episodes,
        overwrite=overwrite,
    )
    env.close()
    eval_env.close()
    return dataset
