# Encoder pretraining with the moving obstacles and the road ahead labelled too (beyond the paper; csaot-gt):
#   csaot pretrain --config configs/pretrain_scene.yaml     (from the repository root)
# As configs/pretrain_movers.yaml, plus a head on the road's bend ahead (road_weight: sine and cosine of the
# route's heading 8 and 16 m on, relative to the tracker's). On SharpLoop the student with a full-lock
# margin brakes a step later than the teacher before the 120-degree corners (docs/results.md): the
# shipped encoder64 features explain the bend 8 m ahead at R^2 0.64 and 16 m ahead at 0.19 (linear probe).
frame_size: [64, 64]
maps: [SingleTurn, SimpleLoop, SharpLoop, SharpLoop, Complex, Complex]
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
road_weight: 1.0
seed: 10000000
feature_dim: 128
torch_threads: 1
out: configs/weights/encoder64_scene.safetensors
experiment: pretrain
