# The paper's generalization protocol (its Tables 2 and 3): for each method × training map × seed,
# train through the normal runtime, then test on all four maps plus unseen procedural maps.
#   csaot generalize --config configs/generalization.yaml                 # the full study
#   csaot generalize --config configs/generalization.yaml --budget 0.01 --set base_config=smoke.yaml \
#       --set 'seeds=[0]' --set eval.episodes=2 --set procedural.count=1       # a quick pass (minutes)
# Results: one parent MLflow run in experiment `generalization` with the EL/CR tables and heat maps.
experiment: generalization
run_name: generalization
base_config: null                # every cell starts from this experiment YAML (relative to this file);
                                 # null: the built-in defaults, as configs/{csaot,single}_*.yaml use
overrides: []                    # --set style, e.g. ["runtime.num_workers=4", "ppo.learning_rate=0.001"]
methods: [csaot, single]         # csaot: four role agents; single: the SingleAgent baseline
train_maps: [SingleTurn, SimpleLoop, SharpLoop, Complex]
test_maps: [SingleTurn, SimpleLoop, SharpLoop, Complex]
seeds: [0, 1, 2]
budget: {env_steps: 50000}       # per cell; --budget multiplies it. The paper trained 50 episodes per map
                                 # ({episodes: 50} reproduces that literally)
eval: {episodes: 10, seed: 0}    # deterministic episodes per cell and test map, randomised by default
                                 # (eval.randomize; {target_speed: 0, start_along: 0, start_across: 0,
                                 # obstacle_phase: false} tests on the maps as written)
procedural: {count: 4, difficulty: 0.5, seed: 1000}   # unseen test maps Procedural0..3
