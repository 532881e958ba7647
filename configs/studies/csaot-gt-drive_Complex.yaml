# Study config (measured in docs/results.md, "The turns"): csaot-gt (NOT the paper's method) on
# Complex. As configs/recommended/SimpleLoop.yaml (the shipped frozen pre-trained encoder, supervised first
# layer, privileged critic, randomised training episodes, start-state curriculum, a constant imitation
# term) with the CornerFollower teacher (agents.teacher.kind: corner: a privileged receding-horizon
# driver that tracks 20/20 randomised Complex test episodes; the student reads only the paper's
# observations) and the 30-minute budget of the Complex target (docs/results.md). This file adds DAgger's β
# (agents.teacher.drive): half the training episodes are driven by the teacher at first (imitated, never
# PPO's samples), falling to none at 120k env steps; the student drives the rest and is labelled as before.
# And one pass per batch for the supervised first layer (ppo.supervised_epochs: 1): its three learners were
# half the CPU of the run without it, so the same 30 minutes sample more.
env:
  map: Complex
  frame_size: [64, 64]
  randomize: {target_speed: 0.2, start_along: 2.0, start_across: 0.5, obstacle_phase: true}
  route_start: {probability: 0.5, max_fraction: 0.9, gap: 6.0}
agents:
  method: csaot-gt
  first_layer: supervised
  critic: {separate: true, privileged: true}
  encoder: {kind: pretrained, weights_path: ../weights/encoder64.safetensors, freeze: true, feature_dim: 128}
  # A constant weight: with it falling to 0 over 40k steps (plain PPO after) the same run reached EL 10.6.
  teacher: {enabled: true, kind: corner, distance: 6.0, coef: 5.0, decay_steps: null, drive: 0.5,
            drive_decay_steps: 120000}
  mlp_hidden: 64
  lstm_hidden: 64
ppo:
  learning_rate: 0.0003
  entropy_coef: 0.03
  epochs: 4
  supervised_epochs: 1
  minibatches: 4
  batch_fragments: 8
runtime:
  envs_per_worker: 4
  fragment_length: 32
  budget: {env_steps: 200000, wall_time_s: 1800}
tracking:
  experiment: study-csaot-gt-corner-drive-Complex
