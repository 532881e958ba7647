# Train on each map, test on all (the paper's protocol) at the budgets where the full method reaches its
# targets: csaot-gt (beyond the paper: ground-truth training signals) against single-gt, each map trained with
# the config made for it (configs/recommended/*.yaml and the single-gt study configs that extend them), each
# with its own minutes. Long (about 3 h a seed for the eight cells): stop it any time and run the same
# command again, finished cells are taken as they are.
#   csaot generalize --config configs/generalization_gt.yaml
experiment: generalization-gt
run_name: generalization-gt
methods: [csaot-gt, single-gt]
base_configs:
  csaot-gt:
    SingleTurn: recommended/SingleTurn.yaml
    SimpleLoop: recommended/SimpleLoop.yaml
    SharpLoop: recommended/SharpLoop.yaml
    Complex: recommended/Complex.yaml
  single-gt:
    SingleTurn: studies/single-gt_SingleTurn.yaml
    SimpleLoop: studies/single-gt_SimpleLoop.yaml
    SharpLoop: studies/single-gt_SharpLoop.yaml
    Complex: studies/single-gt_Complex.yaml
train_maps: [SingleTurn, SimpleLoop, SharpLoop, Complex]
test_maps: [SingleTurn, SimpleLoop, SharpLoop, Complex]
seeds: [0]
budget: null                     # each cell keeps its config's own budget (--budget still scales it)
eval: {episodes: 20, seed: 0}    # randomised test episodes per cell and test map
procedural: {count: 5, difficulty: 0.5, seed: 7000}   # unseen maps (seeds never used in training)
