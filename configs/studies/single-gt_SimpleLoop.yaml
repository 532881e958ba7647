# Study config: single-gt, SingleAgent with every switch of configs/recommended/SimpleLoop.yaml that a single agent
# can use (the same frozen pre-trained encoder, privileged critic, training randomisation, start-state
# curriculum, teacher, margin, sizes and budget; it has no first layer to supervise and no MoP), for the
# CSAOT-vs-SingleAgent comparison (area under the learning curve) in docs/results.md.
env:
  map: SimpleLoop
  frame_size: [64, 64]
  randomize: {target_speed: 0.2, start_along: 2.0, start_across: 0.5, obstacle_phase: true}
  route_start: {probability: 0.5, max_fraction: 0.9, gap: 6.0}
agents:
  method: single-gt
  use_mop: false
  task_rewards: false
  critic: {separate: true, privileged: true}
  encoder: {kind: pretrained, weights_path: ../weights/encoder64.safetensors, freeze: true, feature_dim: 128}
  teacher: {enabled: true, kind: route, distance: 6.0, coef: 5.0, decay_steps: null}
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
  budget: {env_steps: 150000, wall_time_s: 1200}
tracking:
  experiment: study-single-gt-SimpleLoop
