# Encoder pretraining on simulator ground truth: `csaot pretrain --config configs/pretrain.yaml`
# (run from the repository root; writes the shipped configs/weights/encoder64.safetensors).
# Episode i resets with seed `seed + i`, procedural map k is generated with seed `seed + k`;
# seed 10_000_000 keeps the data off evaluation's seeds and generalization's unseen maps.
# Use the file with agents.method csaot-gt or single-gt and env.frame_size [64, 64]:
#   agents: {encoder: {kind: pretrained, weights_path: weights/encoder64.safetensors, freeze: true}}
frame_size: [64, 64]
maps: [SingleTurn, SimpleLoop, SharpLoop, Complex]
n_procedural: 8
procedural_difficulty: [0.2, 0.9]
episodes: 2000
frames: 40000
lost_patience: 6
start_jitter: 1.5
workers: 2
holdout: 0.1
epochs: 15
batch_size: 128
lr: 0.001
box_weight: 10.0
seed: 10000000
feature_dim: 128
torch_threads: 1
out: configs/weights/encoder64.safetensors
experiment: pretrain
