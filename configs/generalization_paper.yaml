# Train on each map, test on all (the paper's protocol) for the paper-faithful pair: csaot against single, both
# on the label-free autoencoder's frozen features (the stand-in for the paper's ImageNet ResNet-50) with each
# map's study config (configs/studies/csaot-ae_*.yaml: its budget, the start-state curriculum where it helps).
# Stop it any time and run the same command again: finished cells are taken as they are.
#   csaot generalize --config configs/generalization_paper.yaml
experiment: generalization-paper
run_name: generalization-paper
methods: [csaot, single]
base_configs:
  csaot: &ae
    SingleTurn: studies/csaot-ae_SingleTurn.yaml
    SimpleLoop: studies/csaot-ae_SimpleLoop.yaml
    SharpLoop: studies/csaot-ae_SharpLoop.yaml
    Complex: studies/csaot-ae_Complex.yaml
  single: *ae                    # the same configs; the single preset takes the four roles down to one agent
train_maps: [SingleTurn, SimpleLoop, SharpLoop, Complex]
test_maps: [SingleTurn, SimpleLoop, SharpLoop, Complex]
seeds: [0]
budget: null
eval: {episodes: 20, seed: 0}
procedural: {count: 5, difficulty: 0.5, seed: 7000}
