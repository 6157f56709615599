# DT in the ADT framework (return-to-go prompt, regression loss, no critic), the settings of DT/CORL that the
# paper's DT numbers come from: context 20, lr 1e-4, warm-up 10k, return scale 0.001 for MuJoCo, DT's
# tokenization (3 tokens per step). target_return is in reward units (CORL's MuJoCo targets).
# rl-zoo3's periodic evaluation feeds DT the rewards (sb3_adt.zoo swaps in RewardFeedingEvalCallback);
# rl-zoo3's enjoy loop does not, so there the return-to-go stays at target_return (DT warns once).

Hopper-v5: &mujoco
  dataset: sb3_adt/hopper-medium-v0
  policy: TransformerPolicy
  n_timesteps: 1000000
  learning_rate: 0.0001
  batch_size: 256
  context_len: 20
  warmup_steps: 10000
  max_grad_norm: 0.25
  target_return: 3600.0
  return_scale: 0.001
  policy_kwargs: &transformer
    d_model: 128
    n_layers: 3
    n_heads: 1
    dropout: 0.1
    weight_decay: 0.0001
    tokens_per_step: 3

HalfCheetah-v5:
  <<: *mujoco
  dataset: sb3_adt/halfcheetah-medium-v0
  target_return: 12000.0

Walker2d-v5:
  <<: *mujoco
  dataset: sb3_adt/walker2d-medium-v0
  target_return: 5000.0

AntMaze_UMaze-v5: &antmaze
  <<: *mujoco
  dataset: D4RL/antmaze/umaze-v1
  target_return: 1.0
  return_scale: 1.0

AntMaze_Medium_Diverse_GR-v5:
  <<: *antmaze
  dataset: D4RL/antmaze/medium-diverse-v1

AntMaze_Large_Diverse_GR-v5:
  <<: *antmaze
  dataset: D4RL/antmaze/large-diverse-v1
