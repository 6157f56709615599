"""
The goal-env guide measures success on an env whose episode ends at the goal, not on the continuing task that the
maze datasets record (where ``is_success`` is read only at the time limit).
"""

import ast
import pathlib

import pytest

from sb3_adt.common.wrappers import recover_env
from sb3_adt.datasets import make_pointmaze_dataset
from sb3_adt.datasets.pointmaze import WaypointController

GUIDE = pathlib.Path(__file__).resolve().parent.parent / "docs" / "guide" / "goal_envs.rst"
DATASET_ID = "sb3_adt/pointmaze-umaze-diverse-v0"


@pytest.fixture(scope="module")
def umaze(minari_root):
    return make_pointmaze_dataset("umaze", n_steps=300, n_ref_episodes=1)


def success_snippet_env_factory():
    """The ``make_vec_env(lambda: ...)`` env of the guide's success-rate snippet, as a callable."""
    from test_docs import code_blocks

    snippets = [body for language, body in code_blocks(GUIDE.read_text()) if "success rate" in body]
    assert len(snippets) == 1, "the goal-env guide should have one success-rate snippet"
    lambdas = [node for node in ast.walk(ast.parse(snippets[0])) if isinstance(node, ast.Lambda)]
    assert len(lambdas) == 1, "the success-rate snippet should make its env with make_vec_env(lambda: ...)"
    body = ast.Expression(lambdas[0].body)
    return lambda: eval(compile(body, str(GUIDE), "eval"), {"recover_env": recover_env})


def expert_episode(env, seed):
    """One episode of the noise-free planner: (terminated, truncated, is_success at its end, steps)."""
    controller = WaypointController(env.unwrapped.maze)
    obs, _ = env.reset(seed=seed)
    steps = 0
    while True:
        obs, _, terminated, truncated, info = env.step(controller(obs))
        steps += 1
        if terminated or truncated:
            return terminated, truncated, info.get("is_success", False), steps


def test_guide_success_rate_ends_each_episode_at_its_goal(umaze):
    assert DATASET_ID in GUIDE.read_text()
    env = success_snippet_env_factory()()
    limit = env.spec.max_episode_steps
    for seed in range(3):
        terminated, truncated, success, steps = expert_episode(env, seed)
        # The expert reaches the goal well before the time limit: that step ends the episode, as a success.
        assert terminated and not truncated and success, (seed, steps, limit)
        assert steps < limit
    env.close()


def test_the_recorded_env_is_continuing_so_success_needs_the_override(umaze):
    # Why the guide overrides continuing_task: on the recorded env the expert's episode runs on to the time limit.
    env = recover_env(umaze)
    terminated, truncated, _, steps = expert_episode(env, seed=0)
    assert truncated and not terminated and steps == env.spec.max_episode_steps
    env.close()
    # The override recover_env's docstring gives: its keywords reach the env, whose episode then ends at the goal.
    env = recover_env(umaze, continuing_task=False)
    terminated, truncated, success, steps = expert_episode(env, seed=0)
    assert terminated and not truncated and success and steps < env.spec.max_episode_steps
    env.close()
