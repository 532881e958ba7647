env:
  map: SimpleLoop
  frame_size:
  - 64
  - 64
  renderer: tiny
  control_period: 1.0
  physics_hz: 60
  physics: kinematic
  camera_fov: 70.0
  lidar_rays: 36
  lidar_range: 20.0
  lidar_observation: false
  lidar_rate: false
  max_speed: 8.0
  start_jitter: 0.5
  render_size:
  - 240
  - 320
  reward:
    track: 1.0
    nav: 1.0
    diff: 1.0
    move_penalty: 3.0
    steer_penalty: 3.0
    collision: -50.0
    detect: 1.0
    obstacle: 1.0
    movement: 1.0
    speed_epsilon: 0.05
    lost: -1.0
    lost_patience: 3
    lost_end: -40.0
  randomize:
    target_speed: 0.2
    start_along: 2.0
    start_across: 0.5
    obstacle_phase: true
  route_start:
    probability: 0.5
    max_fraction: 0.9
    gap: 6.0
    encounter: 0.0
    encounter_lead:
    - 3.0
    - 10.0
    encounter_spread: 2.0
agents:
  method: csaot-gt
  encoder:
    kind: pretrained
    weights_path: /work/runner2/configs/weights/encoder64.safetensors
    feature_dim: 128
    freeze: true
  mlp_hidden: 64
  lstm_hidden: 64
  use_lstm: true
  use_mop: true
  task_rewards: true
  first_layer: supervised
  navigation_margin: 0.0
  mover_aux: 0.0
  mover_input: false
  lidar_input: false
  action_point: mean
  weights: current
  critic:
    separate: true
    privileged: true
    movers: false
    hidden: 128
  mover_shaping:
    coef: 0.0
    reach: 6.0
    potential: true
  teacher:
    enabled: false
    kind: route
    distance: 6.0
    coef: 5.0
    decay_steps: null
    decay_start: 0
    drive: 0.0
    drive_decay_steps: null
    takeover: 0.0
    mover_weight: 0.0
    mover_radius: 10.0
    obstacle_weight: 0.0
    obstacle_radius: 5.0
    evasion_weight: 0.0
    evasion_gap: 0.2
    movers: known
    smooth: 0.0
    accel_smooth: 0.0
    clearance: null
    mover_clearance: null
    evade: any
    horizon: 3
    label_every: 1
    loss: mse
    aggregate: 0
    aggregate_minibatches: 8
    aggregate_fragments: 16
  mop:
    n_experts: 4
    k: 2
    gate: softmax
    load_balance_coef: 0.01
    hidden: 64
ppo:
  learning_rate: 0.0003
  lr_kl_target: null
  lr_bounds:
  - 1.0e-05
  - 0.003
  lr_final: 0.0
  lr_decay_steps: null
  lr_decay_clock: false
  weight_average: null
  epochs: 4
  minibatches: 4
  batch_fragments: 8
  gamma: 0.99
  first_layer_gamma: 0.0
  gae_lambda: 0.95
  clip: 0.2
  target_kl: 0.05
  value_coef: 0.5
  agac_coef: 0.0
  agac_decay_steps: null
  agac_hidden: 64
  agac_adversary_lr_scale: 1.0
  entropy_coef: 0.03
  entropy_coef_final: 0.0
  entropy_decay_steps: null
  max_grad_norm: 0.5
  normalize_advantages: true
  normalize_returns: true
  clip_value: false
  supervised_coef: 1.0
  supervised_epochs: null
  epsilon_greedy: 0.0
  epsilon_decay: 0.9
  epsilon_decay_steps: null
  epsilon_min: 0.0
  device: cpu
runtime:
  mode: ray
  ship_features: true
  share_observations: true
  num_workers: null
  envs_per_worker: 4
  train_maps: null
  procedural_train:
    count: 0
    seed: 100000
    difficulty:
    - 0.3
    - 0.8
    share: null
  fragment_length: 32
  max_policy_lag: 4
  weights_interval_s: 0.0
  learner_queue: 64
  worker_cpus: 0.5
  learner_cpus: 0.25
  learner_gpus: 0.0
  torch_threads: 1
  checkpoint_every: 20
  checkpoint_dir: /work/runner2/checkpoints
  log_interval_s: 2.0
  dashboard: false
  dashboard_host: 127.0.0.1
  dashboard_port: 8265
  liveliness_timeout_s: 60.0
  start_timeout_s: 600.0
  seed: 0
  budget:
    env_steps: 150000
    episodes: null
    wall_time_s: 5400.0
transport:
  listen:
  - tcp/127.0.0.1:0
  connect: []
  advertise: []
  zenoh_config: null
  max_payload_bytes: 67108864
  shared_memory: false
  tls: null
  insecure: false
tracking:
  uri: sqlite:////work/studies/mlflow.db
  experiment: ablations-csaot-gt-SimpleLoop
  run_name: csaot-gt [SimpleLoop] no-teacher-seed0
  log_checkpoints: true
  register_model: true
  model_name: null
