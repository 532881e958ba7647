# Recommended for SingleTurn: csaot-gt (CSAOT with ground-truth training signals; NOT the paper's method).
# Every role reads the frozen features of a frame encoder pre-trained on simulator labels (shipped:
# configs/weights/encoder64.safetensors, made by `csaot pretrain --config configs/pretrain.yaml`,
# 40k frames from data seeds 10,000,000+, never an evaluation seed; 3 min on this 2-core machine).
# The first layer (detection, movement, obstacle) learns by supervised regression on the simulator's
# ground truth of the frame it sees; navigation learns by PPO from the frame and the first layer's
# estimates, with a privileged critic (the critic reads the target's true relative pose; the actor
# never does). Training episodes are randomised like the test episodes (other seeds).
# Figures and the command that produced them: docs/results.md ("Trackers that track").
env:
  map: SingleTurn
  frame_size: [64, 64]
  randomize: {target_speed: 0.2, start_along: 2.0, start_across: 0.5, obstacle_phase: true}
agents:
  method: csaot-gt
  first_layer: supervised
  critic: {separate: true, privileged: true}
  encoder: {kind: pretrained, weights_path: ../weights/encoder64.safetensors, freeze: true, feature_dim: 128}
  mlp_hidden: 64
  lstm_hidden: 64
ppo:
  learning_rate: 0.0003
  # 0.01 let 1 of 5 seeds collapse onto a memorised route (entropy -1.6, EL 10, the same blind);
  # 0.03 kept every seed exploring (docs/results.md).
  entropy_coef: 0.03
  epochs: 4
  minibatches: 4
  batch_fragments: 8
runtime:
  envs_per_worker: 4
  fragment_length: 32
  budget: {env_steps: 50000, wall_time_s: 1200}
tracking:
  experiment: recommended-SingleTurn
