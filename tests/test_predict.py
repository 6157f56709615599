"""predict(): the context window against the training forward, the immutable state, and the input checks."""

import copy

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_adt.common.policies import TransformerContext
from sb3_adt.common.transformer import CausalTransformer
from sb3_adt.vadt.policies import VADTPolicy

BOX = spaces.Box(-np.inf, np.inf, (3,), np.float32)
GOALS = spaces.Dict(
    {
        "observation": spaces.Box(-np.inf, np.inf, (4,), np.float64),
        "achieved_goal": spaces.Box(-np.inf, np.inf, (2,), np.float64),
        "desired_goal": spaces.Box(-np.inf, np.inf, (2,), np.float64),
    }
)
ACTIONS = spaces.Box(-2.0, 2.0, (2,), np.float32)


def make_policy(observation_space=BOX, context_len=4, tokens_per_step=2, seed=0, **kwargs):
    th.manual_seed(seed)
    policy = VADTPolicy(observation_space, ACTIONS, lambda _: 1e-3, d_model=32, n_layers=2, context_len=context_len,
                        max_timestep=50, tokens_per_step=tokens_per_step, **kwargs)  # fmt: skip
    with th.no_grad():  # far from the small initialization, so that every token of the window moves the action
        for param in policy.transformer.parameters():
            param.normal_(0.0, 0.3)
    return policy.eval()


def context_arrays(ctx):
    return ctx.prompts, ctx.states, ctx.actions, ctx.timesteps, ctx.lengths.copy(), ctx.steps.copy()


def goal_obs(n, rng):
    return {key: rng.normal(size=(n, *space.shape)) for key, space in GOALS.items()}


@pytest.mark.parametrize("tokens_per_step", [2, 3])
def test_predict_equals_the_training_forward_on_each_window(tokens_per_step):
    """Windows that wrap past K, and envs at different lengths after episode_start resets, one env at a time."""
    policy, k, n = make_policy(tokens_per_step=tokens_per_step), 4, 3
    rng = np.random.default_rng(1)
    restarts = {0: [0, 1, 2], 3: [2], 5: [1], 9: [2]}
    history = [[] for _ in range(n)]  # per env: (prompt, state, scaled action, timestep) of the episode
    state, kinds = None, set()
    for t in range(15):
        obs = rng.normal(size=(n, 3)).astype(np.float32)
        starts = np.isin(np.arange(n), restarts.get(t, []))
        kinds.add(tuple(not starts[i] and len(history[i]) >= k for i in range(n)))
        actions, state = policy.predict(obs, state, episode_start=starts)
        for i in range(n):
            if starts[i]:
                history[i] = []
            with th.no_grad():
                s = policy.obs_to_state(th.as_tensor(obs[i : i + 1]))
                p = policy.observation_prompt(th.as_tensor(obs[i : i + 1]), s)
            history[i].append([p[0], s[0], th.zeros(2), len(history[i])])
            window = history[i][-k:]
            prompts, states, acts = (th.stack([step[j] for step in window])[None] for j in range(3))
            timesteps = th.tensor([[step[3] for step in window]])
            with th.no_grad():
                expected = policy.transformer(prompts, states, acts, timesteps)[0, -1]
            history[i][-1][2] = expected
            np.testing.assert_allclose(actions[i], policy.unscale_action(expected.numpy()), rtol=1e-5, atol=1e-5)
            # The returned context holds that window, left-aligned, with zeros after it.
            length = len(window)
            assert state.lengths[i] == length and state.steps[i] == len(history[i])
            np.testing.assert_allclose(state.states[i, :length], states[0], rtol=1e-6)
            stored = th.stack([step[2] for step in window]).numpy()
            np.testing.assert_allclose(state.actions[i, :length], stored, rtol=1e-5, atol=1e-6)
            np.testing.assert_array_equal(state.timesteps[i, :length], timesteps[0].numpy())
            assert not state.states[i, length:].any() and not state.actions[i, length:].any()
    # Both update paths ran: every window full, and full windows beside shorter ones.
    assert (True,) * n in kinds and any(True in kind and False in kind for kind in kinds)
    assert len({tuple(h[-1][2].tolist()) for h in history}) == n, "the envs' actions differ"


@pytest.mark.parametrize("tokens_per_step", [2, 3])
def test_fast_path_equals_forward_at_any_positions(tokens_per_step):
    th.manual_seed(0)
    model = CausalTransformer(state_dim=5, prompt_dim=1, action_dim=2, d_model=32, n_layers=3, context_len=6,
                              max_timestep=50, tokens_per_step=tokens_per_step).eval()  # fmt: skip
    prompts, states, actions = th.randn(5, 6, 1), th.randn(5, 6, 5), th.rand(5, 6, 2) * 2 - 1
    timesteps = th.randint(0, 50, (5, 6))
    with th.inference_mode():
        full = model(prompts, states, actions, timesteps)
        for positions in (np.full(5, 5), np.full(5, 2), np.array([0, 5, 3, 1, 5])):
            fast = model.predict_last(prompts, states, actions, timesteps, positions)
            th.testing.assert_close(fast, full[th.arange(5), th.as_tensor(positions)])
    with pytest.raises(RuntimeError, match="eval"):
        model.train().predict_last(prompts, states, actions, timesteps, np.zeros(5, dtype=int))


def test_the_callers_state_is_never_changed():
    policy, rng = make_policy(), np.random.default_rng(0)
    obs = rng.normal(size=(7, 2, 3)).astype(np.float32)
    state = None
    for t in range(6):  # past K = 4: the all-full path; then a reset beside a full window: the general path
        starts = np.array([t == 0, t in (0, 5)])
        for branch in range(2):
            snapshot = None if state is None else context_arrays(state)
            action, new = policy.predict(obs[t], state, episode_start=starts)
            if snapshot is not None:
                for before, now in zip(snapshot, context_arrays(state), strict=True):
                    np.testing.assert_array_equal(now, before)
            if branch == 0:
                first_action, first = action, new
        # Predicting twice from the same state gives the same action and the same next state.
        np.testing.assert_array_equal(action, first_action)
        np.testing.assert_array_equal(new.states, first.states)
        state = new
    with pytest.raises(ValueError, match="read-only"):
        state.lengths[0] = 0
    state.states[:] = 9.0  # a numpy copy: the context is untouched
    assert not np.any(state.states == 9.0)
    assert copy.deepcopy(state) is state and copy.copy(state) is state
    policy.predict(obs[6], copy.deepcopy(state))


def test_goal_dict_observations():
    policy, rng = make_policy(GOALS), np.random.default_rng(0)
    batch = goal_obs(3, rng)
    actions, state = policy.predict(batch)
    assert actions.shape == (3, 2) and state.lengths.tolist() == [1, 1, 1]
    single = {key: value[1] for key, value in batch.items()}
    action, _ = policy.predict(single)
    np.testing.assert_allclose(action, actions[1], rtol=1e-5, atol=1e-6)
    actions, state = policy.predict(batch, state)
    assert state.lengths.tolist() == [2, 2, 2]


def test_observations_of_the_wrong_shape_are_refused():
    policy = make_policy()
    with pytest.raises(ValueError, match=r"shape \(4,\), but the observation space is Box.*\(3,\).*\(n_envs, 3\)"):
        policy.predict(np.zeros(4, np.float32))
    with pytest.raises(ValueError, match=r"shape \(2, 4\)"):
        policy.predict(np.zeros((2, 4), np.float32))
    with pytest.raises(ValueError, match=r"shape \(2, 1, 3\)"):
        policy.predict(np.zeros((2, 1, 3), np.float32))
    with pytest.raises(ValueError, match="got a dict observation"):
        policy.predict({"observation": np.zeros(3)})

    goal_policy, rng = make_policy(GOALS), np.random.default_rng(0)
    obs = goal_obs(2, rng)
    with pytest.raises(ValueError, match=r"observation\['desired_goal'\] of shape \(2, 3\).*\(n_envs, 2\)"):
        goal_policy.predict({**obs, "desired_goal": np.zeros((2, 3))})
    with pytest.raises(ValueError, match="different numbers of envs"):
        goal_policy.predict({**obs, "desired_goal": np.zeros((3, 2))})
    with pytest.raises(ValueError, match=r"keys \['achieved_goal', 'observation'\].*'desired_goal'"):
        goal_policy.predict({key: obs[key] for key in ("observation", "achieved_goal")})
    with pytest.raises(ValueError, match="pass a dict of arrays"):
        goal_policy.predict(np.zeros((2, 8)))


def test_a_state_that_is_not_a_context_of_this_model_is_refused():
    policy = make_policy()
    obs = np.zeros((2, 3), np.float32)
    _, state = policy.predict(obs)
    fix = "pass state=None at the start of an episode"
    arrays = (state.states, state.prompts, state.actions, state.timesteps, state.lengths, state.steps)
    with pytest.raises(ValueError, match=f"type tuple, not a TransformerContext: {fix}"):
        policy.predict(obs, arrays)
    with pytest.raises(ValueError, match="another model with the same shapes"):
        make_policy().predict(obs, state)
    for other in (make_policy(context_len=5), make_policy(GOALS), make_policy(prompt="none")):
        _, foreign = other.predict(goal_obs(2, np.random.default_rng(0)) if other.observation_space is GOALS else obs)
        with pytest.raises(ValueError, match=rf"another model \(state_dim \d, prompt_dim \d.*context_len \d\).*{fix}"):
            policy.predict(obs, foreign)
    with pytest.raises(ValueError, match="context of 2 envs but 3 observations"):
        policy.predict(np.zeros((3, 3), np.float32), state)
    with pytest.raises(ValueError, match="episode_start has 3 values but 2"):
        policy.predict(obs, state, episode_start=np.zeros(3, bool))
    assert isinstance(policy.predict(obs, state)[1], TransformerContext)


@pytest.mark.parametrize("space", [BOX, GOALS], ids=["box", "goal-dict"])
def test_a_non_finite_observation_is_refused_naming_its_env(space):
    """A NaN in the context made every later action of that env NaN; it is refused, and the context kept clean."""
    from sb3_adt.iql.policies import IQLPolicy

    rng = np.random.default_rng(0)
    for policy in (make_policy(space), IQLPolicy(space, ACTIONS, lambda _: 1e-3).eval()):
        state = None
        for t in range(6):  # past the first K steps: the traced full-window path too
            obs = goal_obs(3, rng) if space is GOALS else rng.normal(size=(3, 3))
            _, state = policy.predict(obs, state, episode_start=np.array([t == 0] * 3))
        part = "desired_goal" if space is GOALS else None
        bad = goal_obs(3, rng) if space is GOALS else rng.normal(size=(3, 3))
        (bad[part] if part else bad)[1, 0] = np.nan
        where = r"observation\['desired_goal'\]" if part else "the observation"
        with pytest.raises(ValueError, match=rf"non-finite value \(NaN or inf\) in {where} of env 1\b"):
            policy.predict(bad, state)
        (bad[part] if part else bad)[1, 0] = np.inf
        with pytest.raises(ValueError, match="of env 1"):
            policy.predict(bad, state)
        good, _ = policy.predict(obs, state)
        assert np.isfinite(good).all()
