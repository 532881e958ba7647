# Smoke run: the whole distributed system on SingleTurn in about a minute on 2 cores.
# Used by the README quick start, the end-to-end tests and the benchmarks (configs/smoke.yaml links here:
# the package ships this file, so an installed `csaot bench` has it too).
env:
  map: SingleTurn
  frame_size: [64, 64]
agents:
  method: csaot
  encoder: {kind: cnn, feature_dim: 128}
  mlp_hidden: 64
  lstm_hidden: 64
ppo:
  learning_rate: 0.0003
  batch_fragments: 4
  minibatches: 2
runtime:
  num_workers: 2
  fragment_length: 32
  checkpoint_every: 5
  log_interval_s: 1.0
  budget: {env_steps: 1500, wall_time_s: 240}
tracking:
  experiment: smoke
