# Hyperparameter search (Ray Tune, ASHA) for CSAOT on SingleTurn, chosen on VALIDATION episodes only:
#   csaot tune --config configs/tune/SingleTurn.yaml --out best.yaml
#   csaot tune --config configs/tune/SingleTurn.yaml --set base=configs/single_single_turn.yaml   # SingleAgent,
#       the same space, trials and env-step budget (scheduler.max_env_steps x num_samples)
# Validation episodes use their own seeds (csaot_dist/tune/validation.py: never a training reset, never a
# test episode) and are never reported; report `csaot eval` of a run trained with best.yaml.
base: ../csaot_single_turn.yaml    # relative to this file; a --set base=... is relative to the working directory
overrides: []                      # --set style, applied to the base before each trial's values
space:                             # dotted config key -> distribution (loguniform, uniform, choice, randint)
  ppo.learning_rate: {kind: loguniform, low: 1.0e-4, high: 3.0e-3}
  ppo.entropy_coef: {kind: loguniform, low: 1.0e-3, high: 5.0e-2}
  ppo.epochs: {kind: choice, values: [2, 4, 8]}
scheduler:
  kind: asha
  max_env_steps: 20000             # one trial's training budget (replaces the base's runtime.budget)
  grace_period_steps: 4000         # no trial stops before this
  reduction_factor: 3              # ASHA keeps the top third at each rung (4000, 12000 env steps)
num_samples: 8
report_every_steps: 2000           # validation episodes and a report to Tune every this many env steps
metric: val_el                     # maximised: validation mean episode length over maps and episodes
validation:
  maps: null                       # null: the base config's env.map
  episodes: 5                      # per map and report, randomised like test episodes
  seed: 0
seed: 0                            # the search's seed: the same seed samples the same trials
cpus_per_trial: 1                  # a trial is one serial-mode process
tracking:
  experiment: tune-SingleTurn      # tag tune.split=validation on every run: no results table reads them
