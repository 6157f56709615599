# V-ADT with the ADT paper's values (Table 3 and appendix A), rl-zoo3 format: one entry per --env id.
# Offline: `dataset` is the Minari id trained on; the --env is only the evaluation env (same spaces).
# n_timesteps counts transformer gradient steps; critic_steps the IQL critic's pretraining steps.
# Paper budgets (1M steps) take days on a CPU: see cpu/vadt.yml, or override with
#   -n 20000 -params critic_steps:20000
# Local datasets come from `python -m sb3_adt.datasets ...` (sb3_adt/...); D4RL/... ids are Minari's own
# (`minari download D4RL/antmaze/umaze-v1`, or add `download: true`).

Hopper-v5: &mujoco
  dataset: sb3_adt/hopper-medium-v0
  policy: TransformerPolicy
  n_timesteps: 1000000
  critic_steps: 1000000
  learning_rate: 0.0001
  batch_size: 256
  context_len: 20
  warmup_steps: 10000
  max_grad_norm: 0.25
  beta: 3.0                    # inverse temperature, 3.0 for MuJoCo and Kitchen
  value_prompt_scale: 0.001    # MuJoCo; 1.0 elsewhere
  expectile: 0.7               # IQL, MuJoCo
  gamma: 0.99
  critic_polyak: 0.005
  critic_learning_rate: 0.0003
  critic_batch_size: 256
  reward_scale: 1.0
  segment_anchor: start        # the paper's segment sampling (sb3_adt's default: end)
  policy_kwargs: &transformer
    d_model: 128
    n_layers: 3
    n_heads: 1
    dropout: 0.1
    weight_decay: 0.0001

HalfCheetah-v5:
  <<: *mujoco
  dataset: sb3_adt/halfcheetah-medium-v0

Walker2d-v5:
  <<: *mujoco
  dataset: sb3_adt/walker2d-medium-v0

# AntMaze: IQL's AntMaze critic (expectile 0.9, rewards - 1, pitfall 6), value prompt scale 1.0, beta per
# dataset: umaze 1.0, umaze-diverse 3.0, medium-diverse 6.0, medium-play 6.0, large-diverse 6.0, large-play 15.0.
# Two datasets share each env id; the other three are in vadt_antmaze_alt.yml.
AntMaze_UMaze-v5: &antmaze
  <<: *mujoco
  dataset: D4RL/antmaze/umaze-v1
  beta: 1.0
  value_prompt_scale: 1.0
  expectile: 0.9
  reward_shift: -1.0

AntMaze_Medium_Diverse_GR-v5:
  <<: *antmaze
  dataset: D4RL/antmaze/medium-diverse-v1
  beta: 6.0

AntMaze_Large_Diverse_GR-v5:
  <<: *antmaze
  dataset: D4RL/antmaze/large-diverse-v1
  beta: 6.0

# Kitchen: beta 3.0, value prompt scale 1.0 (FrankaKitchen-v1 needs mujoco 3.3.x, pitfall 15).
FrankaKitchen-v1:
  <<: *mujoco
  dataset: D4RL/kitchen/partial-v2
  value_prompt_scale: 1.0

# Local PointMaze datasets (goal-conditioned state [observation ; desired_goal]), with the AntMaze settings.
PointMaze_UMaze-v3:
  <<: *antmaze
  dataset: sb3_adt/pointmaze-umaze-diverse-v0
  beta: 3.0

PointMaze_Medium_Diverse_GR-v3:
  <<: *antmaze
  dataset: sb3_adt/pointmaze-medium-diverse-v0
  beta: 6.0

PointMaze_Large_Diverse_GR-v3:
  <<: *antmaze
  dataset: sb3_adt/pointmaze-large-diverse-v0
  beta: 6.0
