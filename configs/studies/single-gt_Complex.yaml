# Study config: single-gt, SingleAgent with every switch of configs/recommended/Complex.yaml that a single agent
# can use (the same frozen pre-trained encoder, privileged critic, training randomisation, start-state
# curriculum with encounter starts, LIDAR input, teacher, margin, sizes and budget; it has no first layer to
# supervise and no MoP), for the CSAOT-vs-SingleAgent comparison (area under the learning curve) in docs/results.md.
env:
  map: Complex
  frame_size: [64, 64]
  randomize: {target_speed: 0.2, start_along: 2.0, start_across: 0.5, obstacle_phase: true}
  route_start: {probability: 0.5, max_fraction: 0.9, gap: 6.0, encounter: 0.5}
  lidar_observation: true
agents:
  method: single-gt
  use_mop: false
  task_rewards: false
  critic: {separate: true, privileged: true}
  encoder: {kind: pretrained, weights_path: ../weights/encoder64_movers.safetensors, freeze: true, feature_dim: 128}
  teacher: {enabled: true, kind: corner, distance: 6.0, coef: 5.0, decay_steps: null, drive: 0.5,
            drive_decay_steps: 120000, clearance: 1.2}
  navigation_margin: 0.1
  lidar_input: true
  mlp_hidden: 64
  lstm_hidden: 64
ppo:
  learning_rate: 0.0003
  entropy_coef: 0.03
  epochs: 4
  minibatches: 4
  batch_fragments: 8
runtime:
  envs_per_worker: 4
  fragment_length: 32
  budget: {env_steps: 400000, wall_time_s: 1800}  # the 30-minute target: the clock decides
tracking:
  experiment: study-single-gt-Complex
