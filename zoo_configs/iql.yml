# IQL (Kostrikov et al., 2022) with its paper's settings: twin Q and V [256, 256], lr 3e-4, batch 256,
# expectile 0.7 / beta 3.0 on MuJoCo, expectile 0.9 / beta 10.0 and rewards - 1 on AntMaze, 1M steps.
# n_timesteps counts actor gradient steps; critic_steps the critic's (pretrained first).

Hopper-v5: &mujoco
  dataset: sb3_adt/hopper-medium-v0
  policy: MlpPolicy
  n_timesteps: 1000000
  critic_steps: 1000000
  learning_rate: 0.0003
  batch_size: 256
  beta: 3.0
  expectile: 0.7
  gamma: 0.99
  critic_polyak: 0.005
  critic_learning_rate: 0.0003
  critic_batch_size: 256
  policy_kwargs:
    net_arch: [256, 256]

HalfCheetah-v5:
  <<: *mujoco
  dataset: sb3_adt/halfcheetah-medium-v0

Walker2d-v5:
  <<: *mujoco
  dataset: sb3_adt/walker2d-medium-v0

AntMaze_UMaze-v5: &antmaze
  <<: *mujoco
  dataset: D4RL/antmaze/umaze-v1
  beta: 10.0
  expectile: 0.9
  reward_shift: -1.0

AntMaze_Medium_Diverse_GR-v5:
  <<: *antmaze
  dataset: D4RL/antmaze/medium-diverse-v1

AntMaze_Large_Diverse_GR-v5:
  <<: *antmaze
  dataset: D4RL/antmaze/large-diverse-v1
