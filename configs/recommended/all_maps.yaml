# The generalist (candidate): csaot-gt (CSAOT with ground-truth training signals; NOT the paper's
# method). One policy trained on the four paper maps and 200 generated maps (runtime.procedural_train:
# seeds 100000-100199, difficulty 0.5-0.9, half the episodes on a generated map; each env draws its next
# episode's map), with everything configs/recommended/SharpLoop.yaml uses (a frozen pre-trained encoder,
# supervised first layer, privileged critic, start-state curriculum, the CornerFollower teacher with a
# constant imitation term, DAgger's beta 0.5 -> 0 over 120k env steps, navigation's Beta widened to reach
# full lock) and what Complex's best runs add (encounter starts where a map has crossing movers, the LIDAR
# scan read by navigation). 40 minutes. The teacher keeps its own clearance (0.6 m): at Complex's 1.2 it still
# tracks the four paper maps 20/20, but on the ten held-out generated test maps 44 of 50 episodes to full
# length against 49 (5 episodes each; the worst map 0.84 x its max EL against 0.88), and the target is each map.
# Test on unseen generated maps, each checked solvable by FollowTarget (seeds 7000+ are never training maps):
#   python scripts/study.py configs/recommended/all_maps.yaml --seeds 0 \
#     --maps SingleTurn SimpleLoop SharpLoop Complex --procedural 5:7000:0.5 --procedural 5:7100:0.8 --out ...
# With what lifted Complex (configs/recommended/Complex.yaml): the encoder pre-trained with the movers labelled
# (encoder64_movers), the imitation weighted 11x where the movers change the teacher's label (evasion_weight),
# every role 128 wide, navigation acting with its Beta's mode, the generated training maps at the test maps'
# density (difficulty 0.5-0.9), and the rate annealed to 0 over 1M env steps or the 40 minutes, whichever is
# further along (ppo.lr_decay_clock): chosen on validation episodes (the paper maps and six generated maps never
# trained or tested on, seed 0): every map at or above session 26's run, the mean share of max EL 0.853 against
# 0.818, the worst generated map 0.70 against 0.64; on the test maps the worst unseen map 0.66 against 0.56
# (session 31, docs/results.md).
env:
  map: SingleTurn
  frame_size: [64, 64]
  randomize: {target_speed: 0.2, start_along: 2.0, start_across: 0.5, obstacle_phase: true}
  route_start: {probability: 0.5, max_fraction: 0.9, gap: 6.0, encounter: 0.5}
  lidar_observation: true
agents:
  method: csaot-gt
  first_layer: supervised
  critic: {separate: true, privileged: true}
  encoder: {kind: pretrained, weights_path: ../weights/encoder64_movers.safetensors, freeze: true, feature_dim: 128}
  teacher: {enabled: true, kind: corner, distance: 6.0, coef: 5.0, decay_steps: null, drive: 0.5,
            drive_decay_steps: 120000, evasion_weight: 10.0}
  navigation_margin: 0.1
  lidar_input: true
  action_point: mode
  mlp_hidden: 128
  lstm_hidden: 128
ppo:
  learning_rate: 0.0003
  lr_decay_steps: 1000000
  lr_decay_clock: true  # ...or the share of runtime.budget.wall_time_s used, whichever is further along
  lr_final: 0.0
  entropy_coef: 0.03
  epochs: 4
  supervised_epochs: 2
  minibatches: 4
  batch_fragments: 8
runtime:
  envs_per_worker: 4
  fragment_length: 32
  train_maps: [SingleTurn, SimpleLoop, SharpLoop, Complex]
  procedural_train: {count: 200, seed: 100000, difficulty: [0.5, 0.9], share: 0.5}
  budget: {env_steps: 1000000, wall_time_s: 2400}  # the 40-minute target: the clock decides
tracking:
  experiment: recommended-all_maps
