# Study config (issue 12, the generalist; not yet run): csaot-gt (NOT the paper's method), one policy
# trained on the four paper maps and 200 generated maps (runtime.procedural_train: seeds 100000-100199,
# difficulty 0.3-0.9, half the episodes on a generated map; each env draws its next episode's map),
# with the CornerFollower teacher (it tracks the paper maps' randomised test episodes 20/20), the
# start-state curriculum, and the recommended configs' frozen pre-trained encoder, supervised first
# layer and privileged critic; 40 minutes. Test on unseen generated maps that FollowTarget solves:
#   python scripts/study.py configs/studies/csaot-gt_all_maps.yaml --seeds 0 1 2 \
#     --maps SingleTurn SimpleLoop SharpLoop Complex --procedural 5:7000:0.5 --procedural 5:7100:0.8 --out ...
# (test seeds 7000+ are never training maps; csaot generalize's unseen maps start at its procedural.seed).
env:
  map: SingleTurn
  frame_size: [64, 64]
  randomize: {target_speed: 0.2, start_along: 2.0, start_across: 0.5, obstacle_phase: true}
  route_start: {probability: 0.5, max_fraction: 0.9, gap: 6.0}
agents:
  method: csaot-gt
  first_layer: supervised
  critic: {separate: true, privileged: true}
  encoder: {kind: pretrained, weights_path: ../weights/encoder64.safetensors, freeze: true, feature_dim: 128}
  teacher: {enabled: true, kind: corner, distance: 6.0, coef: 5.0, decay_steps: null}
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
  train_maps: [SingleTurn, SimpleLoop, SharpLoop, Complex]
  procedural_train: {count: 200, seed: 100000, difficulty: [0.3, 0.9], share: 0.5}
  budget: {env_steps: 400000, wall_time_s: 2400}
tracking:
  experiment: study-csaot-gt-all-maps
