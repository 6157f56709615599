# V-ADT at CPU-sized budgets (minutes on 2 cores): the paper's settings (../vadt.yml) with a smaller
# transformer, batch and step counts. Pendulum-v1 is the smoke config used by the tests.
#   python -m sb3_adt.datasets pendulum
#   python -m sb3_adt.zoo train --algo vadt --env Pendulum-v1 -conf zoo_configs/cpu/vadt.yml --eval-freq 1000

Pendulum-v1:
  dataset: sb3_adt/pendulum-mixed-v0
  policy: TransformerPolicy
  n_timesteps: 3000
  critic_steps: 5000
  learning_rate: 0.0001
  batch_size: 64
  context_len: 10
  warmup_steps: 500
  beta: 3.0
  value_prompt_scale: 0.1
  reward_scale: 0.1            # Pendulum rewards reach -16 per step: scaled for the critic
  expectile: 0.7
  critic_batch_size: 256
  policy_kwargs: &small
    d_model: 64
    n_layers: 2
    n_heads: 1
    dropout: 0.1

sb3_adt/Stitch-v0:
  dataset: sb3_adt/stitch-v0
  policy: TransformerPolicy
  n_timesteps: 3000
  critic_steps: 5000
  batch_size: 64
  context_len: 10
  warmup_steps: 500
  beta: 3.0
  value_prompt_scale: 0.1
  expectile: 0.9
  policy_kwargs: *small

Hopper-v5:
  dataset: sb3_adt/hopper-medium-v0
  policy: TransformerPolicy
  n_timesteps: 20000
  critic_steps: 20000
  batch_size: 64
  context_len: 20
  warmup_steps: 2000
  beta: 3.0
  value_prompt_scale: 0.001
  expectile: 0.7
  policy_kwargs: *small
