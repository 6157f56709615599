"""
learn_online's actor batches: labeled by the critic that acts (no lag at any utd or number of envs), the online
share that ramps in, the acting prompts checked against the trained range, a terminating env, the learning rate,
the compiled loss.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv
from test_online import d_only_data, model_of, noise

from sb3_adt import DT, IQL, VADT
from sb3_adt.common.datasets import observation_to_state
from sb3_adt.common.losses import awr_weights
from sb3_adt.common.online_buffer import MixedSampler, online_count
from sb3_adt.common.samplers import SegmentSampler
from sb3_adt.datasets.stitch import STITCH_ENV_ID


@pytest.fixture(scope="module")
def d_only(minari_root):
    return d_only_data()


class CheckSegments(BaseCallback):
    """
    At every env step, the actor's last batch against the critic that acts now: its prompts are V(s) * scale of that
    critic, its weights exp(beta (Q - V)) of it (clipped), its timesteps and states those of its rows, its masks
    real steps then padding; and the prompt the policy just acted on is V of the same critic.
    """

    def __init__(self) -> None:
        super().__init__()
        self.checked, self.online_rows, self.largest_lag = 0, 0, 0

    def _on_step(self) -> bool:
        model = self.model
        labels = model._online_trainer.actor_samples
        batch = labels.last_batch
        if batch is None:
            return True
        critic, masks = model.policy.critic, batch.masks
        self.largest_lag = max(self.largest_lag, model._online_critic_updates - labels.labeled_at)
        with th.no_grad():
            weights = awr_weights(critic.advantage(batch.states, batch.actions), model.beta, model.weight_clip)
            th.testing.assert_close(batch.weights, weights * masks)
            if model.policy.high_level.prompt_dim:
                values = critic.value(batch.states) * model.value_prompt_scale
                th.testing.assert_close(batch.prompts[..., 0], values * masks)
                context = model._online_rollout.context
                last = context.lengths - 1
                rows = np.arange(context.n_envs)
                acting = context.prompts[rows, last, 0]
                values = critic.value(th.as_tensor(context.states[rows, last])) * model.value_prompt_scale
                np.testing.assert_allclose(acting, values.numpy(), rtol=1e-5, atol=1e-6)
        assert th.all(masks[:, 0] == 1) and th.all(masks[:, 1:] <= masks[:, :-1]), "real steps, then padding"
        assert th.all(batch.weights[masks == 0] == 0) and th.all(batch.prompts[masks == 0] == 0)
        # The batch is the offline rows, then the online ones: each part's timesteps and states are its rows'.
        # (The online sampler is the one that drew the batch: a new episode reaches it at the next update.)
        segments = model._online_trainer.segments
        n_online = online_count(model.batch_size, segments.online_fraction, segments.online_rows, segments.ramp)
        parts = [(segments.offline, slice(0, len(masks) - n_online))]
        if n_online:
            parts.append((segments.online, slice(len(masks) - n_online, len(masks))))
            self.online_rows += n_online
        for sampler, part in parts:
            idx = th.as_tensor(batch.indices[part])
            th.testing.assert_close(batch.timesteps[part], sampler.timesteps[idx] * masks[part].long())
            th.testing.assert_close(batch.states[part], sampler.states[idx] * masks[part][..., None])
        self.checked += 1
        return True


@pytest.mark.parametrize(
    "algorithm, utd_ratio, n_envs, steps",
    [(VADT, 1.0, 1, 60), (VADT, 10.0, 1, 25), (VADT, 1.0, 4, 100), (IQL, 1.0, 1, 60)],
    ids=["vadt-utd1", "vadt-utd10", "vadt-4envs", "iql"],
)
def test_an_online_batch_is_labeled_by_the_critic_that_acts(d_only, algorithm, utd_ratio, n_envs, steps):
    """
    The lag between the labels the actor trains on and the critic it acts on is zero at utd 10 and with 4 envs, as
    at utd 1 (before issue 44, the labels were those of the last relabeling, every 100 env steps: up to
    ``utd_ratio * 100`` critic updates old, and their prompts drifted from the acting ones).
    """
    model = model_of(algorithm, d_only, env=make_vec_env(STITCH_ENV_ID, n_envs=n_envs, seed=0))
    model.learn(10)
    check = CheckSegments()
    model.learn_online(steps, utd_ratio=utd_ratio, action_noise=noise(), online_ramp=0, callback=check)
    assert check.checked >= steps // n_envs - 1 and check.online_rows > 0
    assert check.largest_lag == 0
    assert model._online_critic_updates == int(utd_ratio * steps)
    # The run ends with the dataset's segments labeled by the final critic (a later offline learn trains on them).
    sampler = model._segment_sampler
    with th.no_grad():
        acting = model.policy.high_level(sampler.states).reshape(sampler.prompts.shape)
    th.testing.assert_close(acting, sampler.prompts)


def test_weighted_segment_sampling_draws_uniformly_online_from_the_models_generator(d_only):
    """The weighted draw's masses are those of the critic at the start: online, the dataset's segments are uniform."""
    model = model_of(VADT, d_only, segment_sampling="weighted")
    model.learn(5)
    before = model._segment_sampler.get_rng_state()
    check = CheckSegments()
    model.learn_online(30, action_noise=noise(), online_ramp=0, callback=check)
    assert check.checked > 0 and model._segment_sampler.draw == "weighted"
    assert model._segment_sampler.get_rng_state() != before, "the draws advanced the generator the zip saves"


def test_relabel_interval_is_refused_with_what_replaced_it(d_only):
    model = model_of(VADT, d_only)
    with pytest.warns(FutureWarning, match="labeled when they are drawn, by the critic that acts"):
        model.learn_online(10, relabel_interval=100)


# ---- the online share ----------------------------------------------------------------------------------------


def _tagged_segments(tag: float, n_rows: int, seed: int) -> SegmentSampler:
    states = np.full((n_rows, 2), tag, np.float32)
    return SegmentSampler(states, np.zeros((n_rows, 2)), np.zeros((n_rows, 1)), np.ones(n_rows),
                          np.arange(n_rows) % 20, np.arange(0, n_rows, 20), np.full(n_rows // 20, 20), 5,
                          seed=seed)  # fmt: skip


def test_the_online_share_grows_with_the_buffer_to_online_fraction():
    """One episode of 20 steps in the buffer gives 1 of 64 rows at a ramp of 500 steps, not half of every batch."""
    offline = _tagged_segments(0.0, 4000, seed=0)

    def online_share(buffer_rows, ramp):
        mixed = MixedSampler(offline, _tagged_segments(1.0, buffer_rows, seed=1), online_fraction=0.5, ramp=ramp)
        return float((mixed.sample(64).states[:, 0, 0] == 1.0).float().mean())

    assert online_share(20, ramp=500) == 1 / 64
    assert online_share(200, ramp=500) == 13 / 64
    assert online_share(600, ramp=500) == 0.5 and online_share(20, ramp=0) == 0.5
    assert MixedSampler(offline, None, 0.5, ramp=500).sample(64).states.sum() == 0, "all offline while empty"


def test_the_online_share_is_logged_and_ramps_in_inside_learn_online(d_only, tmp_path):
    model = model_of(VADT, d_only, batch_size=64)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn_online(120, action_noise=noise(), online_ramp=200, log_interval=1)
    import csv

    rows = list(csv.DictReader((tmp_path / "progress.csv").open()))
    shares = [float(r["online/online_share"]) for r in rows if r.get("online/online_share")]
    buffer = [int(float(r["online/buffer_steps"])) for r in rows if r.get("online/online_share")]
    expected = [round(0.5 * min(1, (b - 20) / 200) * 64) / 64 if b > 20 else 0.0 for b in buffer]
    # Logged after the episode's last step and before the updates that follow it: the share of the buffer before.
    assert shares == expected, (shares, expected)
    assert shares[0] < 0.05 and shares[-1] > 0.15


# ---- the prompts acted on ----------------------------------------------------------------------------------------


def test_acting_prompts_outside_the_trained_range_are_logged(d_only, tmp_path):
    """DT asked for 100 times the best return of its data acts on prompts it never trained on: logged."""
    import csv

    def logged(model):
        model.set_logger(configure(str(tmp_path / type(model).__name__), ["csv"]))
        model.learn_online(60, action_noise=noise(), log_interval=1)
        rows = list(csv.DictReader((tmp_path / type(model).__name__ / "progress.csv").open()))
        return [float(r["online/prompt_outside_share"]) for r in rows if r.get("online/prompt_outside_share")]

    best = float(d_only.episode_returns().max())
    far = logged(model_of(DT, d_only, target_return=100 * best + 100))
    assert far and min(far) > 0.9, far  # every step: the return-to-go stays far above the data's
    assert len(logged(model_of(VADT, d_only))) == 3


# ---- the env -----------------------------------------------------------------------------------------------------


class TerminateAt(gym.Wrapper):
    """Terminates every episode at its ``at``-th step (None: never) and keeps the observations episodes end on."""

    def __init__(self, env, at):
        super().__init__(env)
        self.at, self.t, self.ends = at, 0, []

    def reset(self, **kwargs):
        self.t = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, _, truncated, info = self.env.step(action)
        self.t += 1
        terminated = self.t == self.at
        if terminated or truncated:
            self.ends.append(obs.copy())
        return obs, reward, terminated, truncated, info


def test_a_terminating_env_stores_the_termination_and_the_terminal_observation(d_only):
    """
    One env terminates at its 7th step, the other is cut by the time limit at 20: each episode's last row holds its
    flag and the observation it ended on (not the next episode's first), and the critic's online transitions
    bootstrap from neither a terminated step nor the reset.
    """
    ending, cut = TerminateAt(gym.make(STITCH_ENV_ID), at=7), TerminateAt(gym.make(STITCH_ENV_ID), at=None)
    env = DummyVecEnv([lambda: ending, lambda: cut])
    model = model_of(VADT, d_only, env=env)
    model.learn_online(84, action_noise=noise())  # 42 steps of each env: 6 terminated episodes, 2 truncated
    buffer, data = model.replay_buffer, model.replay_buffer.as_data()
    lengths = np.asarray(buffer.episode_lengths)
    last = data.episode_starts + lengths - 1
    terminated = lengths == 7
    assert terminated.sum() == 6 and (lengths == 20).sum() == 2
    assert data.terminations[last].tolist() == terminated.tolist()
    assert data.truncations[last].tolist() == (~terminated).tolist()
    assert data.terminations.sum() == 6 and data.truncations.sum() == 2
    for wrapper, rows in ((ending, last[terminated]), (cut, last[~terminated])):
        ends = np.stack([observation_to_state(o, 0, model.policy.state_keys).reshape(-1) for o in wrapper.ends])
        np.testing.assert_array_equal(data.next_states[rows], ends)
    # Within an episode s_{t+1} is the next row's s_t.
    inner = np.setdiff1d(np.arange(len(data.states)), last)
    np.testing.assert_array_equal(data.next_states[inner], data.states[inner + 1])
    sampler = model._online_transition_sampler(data, None)
    assert sampler.terminals.numpy().tolist() == data.terminations.astype(np.float32).tolist()


# ---- the learning rate and the compiled loss ---------------------------------------------------------------------


def test_the_learning_rate_schedule_and_warm_up_inside_learn_online(d_only):
    """
    The schedule's progress counts env steps of the run, the warm-up counts actor updates (here 2 per env step) up
    to a tenth of the run's env steps: after the updates of env step t, lr = schedule(1 - t / T) * min(1, n / W).
    """

    class Rates(BaseCallback):
        seen: list

        def _on_training_start(self) -> None:
            self.seen = []

        def _on_step(self) -> bool:
            lr = self.model.policy.optimizer.param_groups[0]["lr"]
            self.seen.append((self.model.num_timesteps - 1, self.model._n_updates, lr))
            return True

    model = model_of(VADT, d_only, learning_rate=lambda progress: 1e-3 * progress, warmup_steps=30)
    rates = Rates()
    model.learn_online(60, utd_ratio=2.0, action_noise=noise(), callback=rates)
    total, warm_up = 60, 6  # the warm-up: min(warmup_steps, 0.1 * 60 env steps)
    for step, n_updates, lr in rates.seen[1:]:
        assert n_updates == 2 * step
        assert lr == pytest.approx(1e-3 * (1 - step / total) * min(1.0, n_updates / warm_up), rel=1e-6), step
    assert model.policy.critic.q_optimizer.param_groups[0]["lr"] == model.critic_learning_rate


def test_compile_auto_says_online_what_it_chose(d_only, capsys):
    model = model_of(VADT, d_only, verbose=1)
    model.compile = "auto"
    model.learn_online(10, action_noise=noise())
    printed = capsys.readouterr().out
    assert "compile='auto': the 10 online updates run eagerly (too few for the compile to pay)" in printed


@pytest.mark.slow
def test_the_compiled_loss_runs_online_and_gives_the_eager_run(d_only):
    """compile=True is no longer dropped by learn_online: the run is compiled, and ends where the eager one does."""

    class Compiled(BaseCallback):
        def _on_step(self) -> bool:
            assert self.model._compiled_actor_loss is not None and self.model.policy.critic._compiled is not None
            return True

    runs = []
    for compile in (True, False):
        model = model_of(VADT, d_only, compile=compile)
        model.learn(5)
        model.learn_online(40, action_noise=noise(), callback=Compiled() if compile else None)
        assert model._compiled_actor_loss is None and model.policy.critic._compiled is None
        runs.append(model)
    compiled, eager = (dict(m.policy.transformer.named_parameters()) for m in runs)
    for name, value in compiled.items():
        th.testing.assert_close(value, eager[name], rtol=1e-3, atol=1e-4, msg=name)


# ---- the stitch task -----------------------------------------------------------------------------------------


@pytest.mark.slow
def test_a_stitch_fine_tuning_at_utd_10_keeps_its_offline_score(minari_root):
    """
    The quick suite's stitch V-ADT, at the task's best offline (13.0), fine-tuned at 10 updates per env step for
    300 env steps: it keeps that score (with labels of a relabeling every 100 env steps, up to 1,000 critic updates
    old at utd 10, it ended at 2.9 and 11.1 in two runs before issue 44). Several minutes on one CPU thread.
    """
    from sb3_adt.benchmark.suites import SUITES, load_offline_data
    from sb3_adt.benchmark.training import build_kwargs
    from sb3_adt.common.evaluation import evaluate_policy

    suite = SUITES["quick"]
    spec = suite.datasets["stitch"]
    data, _, _ = load_offline_data(spec)
    env = make_vec_env(STITCH_ENV_ID, n_envs=1, seed=0)
    model = VADT(dataset=data, env=env, **build_kwargs(suite, "vadt", spec, 0))
    model.learn(suite.steps)

    def score():
        return evaluate_policy(model, make_vec_env(STITCH_ENV_ID, n_envs=1, seed=10_000), n_eval_episodes=10)[0]

    offline = score()
    model.learn_online(300, utd_ratio=10.0, action_noise=noise(mean=np.zeros(2)), buffer_size=300)
    online = score()
    print(f"stitch: offline {offline:.2f}, after fine-tuning at utd 10 {online:.2f}")
    assert offline >= 12.5 and online >= offline - 0.5, (offline, online)
