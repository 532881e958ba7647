# Recommended for SimpleLoop: csaot-gt (CSAOT with ground-truth training signals; NOT the paper's method).
# As configs/recommended/SingleTurn.yaml (the shipped frozen pre-trained encoder, supervised first layer,
# privileged critic, randomised training episodes), plus the two switches that get past the loop's
# bends: a teacher (agents.teacher, kind route: the privileged RouteFollower labels every
# state the student visits and navigation's loss keeps a constant imitation term beside PPO; the
# student reads only the paper's observations) and a start-state curriculum (env.route_start: half
# the training episodes begin at a seeded point along the route, so the lobes are met from step one;
# test episodes always start at the map's start). 150,000 env steps.
# Figures and the command that produced them: docs/results.md ("The turns").
env:
  map: SimpleLoop
  frame_size: [64, 64]
  randomize: {target_speed: 0.2, start_along: 2.0, start_across: 0.5, obstacle_phase: true}
  route_start: {probability: 0.5, max_fraction: 0.9, gap: 6.0}
agents:
  method: csaot-gt
  first_layer: supervised
  critic: {separate: true, privileged: true}
  encoder: {kind: pretrained, weights_path: ../weights/encoder64.safetensors, freeze: true, feature_dim: 128}
  # A constant weight: with it falling to 0 over 40k steps (plain PPO after) the same run reached EL 10.6.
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
  experiment: recommended-SimpleLoop
