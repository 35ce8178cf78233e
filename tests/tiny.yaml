# Tiny settings for the test suite (seconds, not minutes).
data:
  trajectories: 9
  terminal_trajectories: 3
  expert:
    nodes: 30
imitation:
  max_epochs: 30
  batch_size: 50
refinement:
  steps: 10
  batch_size: 16
  imitation_batch_size: 100
  validation_every: 5
  validation_rollouts: 64
nnlf:
  layers: [20, 30, 40]
  expert_steps: 40
  policy_steps: 20
  batch_size: 500
constrained:
  max_episodes: 3
  samples_per_episode: 1000
  batch_size: 500
  validation_samples: 1000
  rollout_weight: 1.0
  rollout_batch_size: 8
certificates:
  xmc_test_samples: 5000
  adversarial_steps: 10
monte_carlo:
  landings: 6
sos:
  check_samples: 2000
verification:
  budget_minutes: 0.3
  boxes_per_minute: 120000
  # The budget counts boxes; wall time only guards. A CI machine running other jobs can be
  # many times slower than its rate, and the guard would then cut the proof (and change
  # the levels these tests compare), so it sits far out.
  wall_guard_factor: 1000
  check_samples: 20000
  sample_states: 5000
  jacobian_boxes: 600
local_decay:
  steps: 20
  batch_size: 500
  rollouts: 16
  rollout_horizon: 5.0
  validation_every: 10
polish:
  steps: 10
  rollouts: 8
  rollout_horizon: 5.0
  mining_every: 5
  redraw_every: 5
  hard_batch: 50
  xmc_batch: 100
  rollout_batch: 50
reach:
  layers: [8, 8]
  starts: 96
  epochs: 30
  max_boxes: 500
  ic_boxes: 100
  rounds: 2
  sampled_states: 2000
  horizon: 10.0
