# Recommended for SharpLoop: csaot-gt (CSAOT with ground-truth training signals; NOT the paper's method).
# As configs/recommended/SimpleLoop.yaml (the shipped frozen pre-trained encoder, supervised first layer,
# privileged critic, randomised training episodes, start-state curriculum, a constant imitation term)
# with the CornerFollower teacher (agents.teacher.kind: corner, a privileged receding-horizon driver that
# tracks 20/20 randomised SharpLoop test episodes; the student reads only the paper's observations) and
# DAgger's beta (agents.teacher.drive): half the training episodes are driven by the teacher at first
# (imitated, never PPO's samples), none from 120k env steps on. Trained for the target's 30 minutes.
# navigation_margin 0.1: navigation's Beta spans +-0.6 (the env clips to +-0.5), so its mean can reach the
# teacher's full lock and full braking at the 120-degree corners (35.3 -> 38.2 of 45 on seed 0).
# The encoder pre-trained with the moving obstacles and the road ahead labelled too (configs/pretrain_scene.yaml;
# beyond the paper): the student must brake a step before the corner, reading the bend from its frame
# (38.2 -> 45.0 of 45, 20/20 full length, on seed 0; 41.2 over seeds 0-2).
# Figures and the command that produced them: docs/results.md ("The turns").
env:
  map: SharpLoop
  frame_size: [64, 64]
  randomize: {target_speed: 0.2, start_along: 2.0, start_across: 0.5, obstacle_phase: true}
  route_start: {probability: 0.5, max_fraction: 0.9, gap: 6.0}
agents:
  method: csaot-gt
  first_layer: supervised
  critic: {separate: true, privileged: true}
  encoder: {kind: pretrained, weights_path: ../weights/encoder64_scene.safetensors, freeze: true, feature_dim: 128}
  # A constant weight: with it falling to 0 over 40k steps (plain PPO after) the same run reached EL 10.6.
  teacher: {enabled: true, kind: corner, distance: 6.0, coef: 5.0, decay_steps: null, drive: 0.5,
            drive_decay_steps: 120000}
  navigation_margin: 0.1
  mlp_hidden: 64
  lstm_hidden: 64
ppo:
  learning_rate: 0.0003
  entropy_coef: 0.03
  epochs: 4
  # One pass lowered detection IoU to 0.72 (0.90 at 4); two cost little now that features travel.
  supervised_epochs: 2
  minibatches: 4
  batch_fragments: 8
runtime:
  envs_per_worker: 4
  fragment_length: 32
  budget: {env_steps: 400000, wall_time_s: 1800}  # the 30-minute target: the clock decides
tracking:
  experiment: recommended-SharpLoop
