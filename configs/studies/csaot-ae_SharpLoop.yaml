# Study config: the paper-faithful csaot (every role on its own PPO and task reward, no ground truth in
# training) reading the frozen features of a frame encoder pre-trained WITHOUT labels (an autoencoder of
# simulator frames: `csaot pretrain --config configs/pretrain.yaml --set objective=reconstruction
# --set frames=20000 --set epochs=8 --out configs/weights/autoencoder64.safetensors`), the stand-in for the
# paper's ImageNet ResNet-50 features, which cannot be downloaded here. Otherwise as
# configs/studies/csaot-ae_SimpleLoop.yaml (sizes, training randomisation, entropy bonus), with the start-state
# curriculum (env.route_start: the agents never see where an episode starts; nothing privileged enters
# training) and the 30-minute budget of the SharpLoop target (docs/results.md), for the row beside the paper's Table 2.
# Results: docs/results.md.
env:
  map: SharpLoop
  frame_size: [64, 64]
  randomize: {target_speed: 0.2, start_along: 2.0, start_across: 0.5, obstacle_phase: true}
  route_start: {probability: 0.5, max_fraction: 0.9, gap: 6.0}
agents:
  method: csaot
  encoder: {kind: autoencoder, weights_path: ../weights/autoencoder64.safetensors, freeze: true, feature_dim: 128}
  mlp_hidden: 64
  lstm_hidden: 64
ppo: {learning_rate: 0.0003, entropy_coef: 0.03, epochs: 4, minibatches: 4, batch_fragments: 8}
runtime:
  envs_per_worker: 4
  fragment_length: 32
  budget: {wall_time_s: 1800}  # the 30-minute target: the clock decides (no step cap)
tracking:
  experiment: study-csaot-ae-SharpLoop
