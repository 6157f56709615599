"""A client of the public API: make a dataset, train V-ADT, evaluate in a 4-env VecEnv, save, reload, compare."""

import os
import tempfile

import numpy as np
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

os.environ.setdefault("MINARI_DATASETS_PATH", tempfile.mkdtemp(prefix="minari-"))

from sb3_adt import VADT  # noqa: E402
from sb3_adt.datasets import make_pendulum_dataset  # noqa: E402

dataset = make_pendulum_dataset("example/pendulum-mixed-v0", n_episodes=50, seed=0)
model = VADT(
    "TransformerPolicy",
    dataset=dataset,
    context_len=10,
    batch_size=64,
    warmup_steps=100,
    learning_rate=3e-4,
    critic_steps=3000,
    reward_scale=0.1,
    policy_kwargs=dict(d_model=64, n_layers=2),
)
model.learn(total_timesteps=1500, progress_bar=True)

env = make_vec_env("Pendulum-v1", n_envs=4, seed=7)
mean, std = evaluate_policy(model, env, n_eval_episodes=8)
print(f"V-ADT: {mean:.1f} +- {std:.1f}")

model.save("vadt_pendulum.zip")
loaded = VADT.load("vadt_pendulum.zip", env=env)
obs = env.reset()
state, loaded_state, starts = None, None, np.ones(4, dtype=bool)
for _ in range(50):
    action, state = model.predict(obs, state=state, episode_start=starts)
    loaded_action, loaded_state = loaded.predict(obs, state=loaded_state, episode_start=starts)
    assert np.array_equal(action, loaded_action)
    obs, _, starts, _ = env.step(action)
print("identical actions after reload")
