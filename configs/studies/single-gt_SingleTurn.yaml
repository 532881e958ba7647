# Study config: single-gt, SingleAgent with the switches of configs/recommended/SingleTurn.yaml that a
# single agent can use (pre-trained frozen encoder, privileged critic; it has no first layer to
# supervise), for the CSAOT-vs-SingleAgent comparison (area under the learning curve) in docs/results.md.
env:
  map: SingleTurn
  frame_size: [64, 64]
  randomize: {target_speed: 0.2, start_along: 2.0, start_across: 0.5, obstacle_phase: true}
agents:
  method: single-gt
  use_mop: false
  task_rewards: false
  critic: {separate: true, privileged: true}
  encoder: {kind: pretrained, weights_path: ../weights/encoder64.safetensors, freeze: true, feature_dim: 128}
  mlp_hidden: 64
  lstm_hidden: 64
ppo: {learning_rate: 0.0003, epochs: 4, minibatches: 4, batch_fragments: 8}
runtime:
  envs_per_worker: 4
  fragment_length: 32
  budget: {env_steps: 50000, wall_time_s: 1200}
tracking:
  experiment: study-single-gt-SingleTurn
