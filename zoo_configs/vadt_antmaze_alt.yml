# V-ADT on the AntMaze datasets that share their env id with those of vadt.yml (paper values, appendix A).
# python -m sb3_adt.zoo train --algo vadt --env AntMaze_UMaze-v5 -conf zoo_configs/vadt_antmaze_alt.yml

AntMaze_UMaze-v5: &antmaze
  dataset: D4RL/antmaze/umaze-diverse-v1
  policy: TransformerPolicy
  n_timesteps: 1000000
  critic_steps: 1000000
  learning_rate: 0.0001
  batch_size: 256
  context_len: 20
  warmup_steps: 10000
  max_grad_norm: 0.25
  beta: 3.0
  value_prompt_scale: 1.0
  expectile: 0.9
  gamma: 0.99
  critic_polyak: 0.005
  critic_learning_rate: 0.0003
  critic_batch_size: 256
  reward_shift: -1.0
  segment_anchor: start        # the paper's segment sampling (sb3_adt's default: end)
  policy_kwargs:
    d_model: 128
    n_layers: 3
    n_heads: 1
    dropout: 0.1
    weight_decay: 0.0001

AntMaze_Medium_Diverse_GR-v5:
  <<: *antmaze
  dataset: D4RL/antmaze/medium-play-v1
  beta: 6.0

AntMaze_Large_Diverse_GR-v5:
  <<: *antmaze
  dataset: D4RL/antmaze/large-play-v1
  beta: 15.0
