# IQL at CPU-sized budgets (see ../iql.yml for the paper's settings).

Pendulum-v1:
  dataset: sb3_adt/pendulum-mixed-v0
  policy: MlpPolicy
  n_timesteps: 3000
  critic_steps: 5000
  batch_size: 256
  beta: 3.0
  reward_scale: 0.1
  expectile: 0.7
  policy_kwargs:
    net_arch: [256, 256]

sb3_adt/Stitch-v0:
  dataset: sb3_adt/stitch-v0
  policy: MlpPolicy
  n_timesteps: 3000
  critic_steps: 5000
  beta: 3.0
  expectile: 0.9

Hopper-v5:
  dataset: sb3_adt/hopper-medium-v0
  policy: MlpPolicy
  n_timesteps: 20000
  critic_steps: 20000
  beta: 3.0
  expectile: 0.7
