# G-ADT with the ADT paper's values (Table 3, appendix A): sequence length 10, way steps 30 (20 for
# kitchen-partial and kitchen-mixed), inverse temperature 1.0 on every dataset, 100k gradient steps on AntMaze
# (1M elsewhere); the HIQL critic keeps HIQL's defaults (GADT's), with HIQL's critic batch of 1024. Goal datasets only (dict observations).

AntMaze_UMaze-v5: &antmaze
  dataset: D4RL/antmaze/umaze-v1
  policy: TransformerPolicy
  n_timesteps: 100000
  critic_steps: 1000000
  critic_batch_size: 1024
  learning_rate: 0.0001
  batch_size: 256
  context_len: 10
  way_steps: 30
  beta: 1.0
  warmup_steps: 10000
  max_grad_norm: 0.25
  segment_anchor: start  # the paper's sampling (GADT's default draws segment ends)
  context_actions: true  # the paper's tokens: past actions in the context (GADT's default leaves them out)
  gamma: 0.99
  critic_polyak: 0.005
  policy_kwargs:
    d_model: 128
    n_layers: 3
    n_heads: 1
    dropout: 0.1
    weight_decay: 0.0001

AntMaze_Medium_Diverse_GR-v5:
  <<: *antmaze
  dataset: D4RL/antmaze/medium-diverse-v1

AntMaze_Large_Diverse_GR-v5:
  <<: *antmaze
  dataset: D4RL/antmaze/large-diverse-v1

FrankaKitchen-v1:
  <<: *antmaze
  dataset: D4RL/kitchen/partial-v2
  n_timesteps: 1000000
  way_steps: 20

PointMaze_UMaze-v3:
  <<: *antmaze
  dataset: sb3_adt/pointmaze-umaze-diverse-v0

PointMaze_Medium_Diverse_GR-v3:
  <<: *antmaze
  dataset: sb3_adt/pointmaze-medium-diverse-v0

PointMaze_Large_Diverse_GR-v3:
  <<: *antmaze
  dataset: sb3_adt/pointmaze-large-diverse-v0
