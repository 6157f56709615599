# DT at CPU-sized budgets (see ../dt.yml for the paper's settings). target_return in reward units.

Pendulum-v1:
  dataset: sb3_adt/pendulum-mixed-v0
  policy: TransformerPolicy
  n_timesteps: 3000
  learning_rate: 0.0001
  batch_size: 64
  context_len: 10
  warmup_steps: 500
  target_return: -150.0
  return_scale: 0.001
  policy_kwargs: &small
    d_model: 64
    n_layers: 2
    n_heads: 1
    dropout: 0.1
    tokens_per_step: 3

sb3_adt/Stitch-v0:
  dataset: sb3_adt/stitch-v0
  policy: TransformerPolicy
  n_timesteps: 3000
  batch_size: 64
  context_len: 10
  warmup_steps: 500
  return_scale: 0.1            # target_return: the best return in the dataset when left out
  policy_kwargs: *small

Hopper-v5:
  dataset: sb3_adt/hopper-medium-v0
  policy: TransformerPolicy
  n_timesteps: 20000
  batch_size: 64
  context_len: 20
  warmup_steps: 2000
  target_return: 3600.0
  return_scale: 0.001
  policy_kwargs: *small
