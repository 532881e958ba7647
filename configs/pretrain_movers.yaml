# Encoder pretraining with the moving obstacles labelled too (beyond the paper; csaot-gt only):
#   csaot pretrain --config configs/pretrain_movers.yaml     (from the repository root)
# As configs/pretrain.yaml (box, centre, visibility, LIDAR distance), plus two heads: the box around the
# moving obstacles' pixels and whether any shows (mover_weight). On Complex a student reading the shipped
# encoder64 features tracks like a planner blind to the crossing obstacles (docs/results.md): those
# features tell a nearby mover in view from none at a balanced accuracy of 0.70 (a linear probe).
# Complex three times in the map list (episode i on map i mod 6): its movers are what the heads learn.
frame_size: [64, 64]
maps: [SingleTurn, SimpleLoop, SharpLoop, Complex, Complex, Complex]
n_procedural: 8
procedural_difficulty: [0.2, 0.9]
episodes: 3000
frames: 60000
lost_patience: 6
start_jitter: 1.5
workers: 2
holdout: 0.1
epochs: 15
batch_size: 128
lr: 0.001
box_weight: 10.0
mover_weight: 1.0
seed: 10000000
feature_dim: 128
torch_threads: 1
out: configs/weights/encoder64_movers.safetensors
experiment: pretrain
