# Study config: the paper-faithful csaot (no ground truth, no pre-trained encoder, every role on its
# own PPO and task reward) with the learning-core fixes, at the budget and sizes of
# configs/recommended/SingleTurn.yaml (on SimpleLoop), for the comparison in docs/results.md.
env:
  map: SimpleLoop
  frame_size: [64, 64]
  randomize: {target_speed: 0.2, start_along: 2.0, start_across: 0.5, obstacle_phase: true}
agents:
  method: csaot
  encoder: {kind: cnn, feature_dim: 128}
  mlp_hidden: 64
  lstm_hidden: 64
ppo: {learning_rate: 0.0003, epochs: 4, minibatches: 4, batch_fragments: 8}
runtime:
  envs_per_worker: 4
  fragment_length: 32
  budget: {env_steps: 50000, wall_time_s: 1200}
tracking:
  experiment: study-csaot-SimpleLoop
