# Study config: single, the paper's SingleAgent baseline (one PPO agent on the navigation reward, no MoP, no task
# rewards), with everything else of configs/studies/csaot-ae_SingleTurn.yaml (the frozen label-free autoencoder
# features, training randomisation, sizes, budget, and its start-state curriculum where it has one): the
# paper-faithful pair's CSAOT-vs-SingleAgent comparison (area under the learning curve) in docs/results.md.
# Nothing privileged enters training. It extends the csaot-ae config, so a change made there reaches it too.
extends: csaot-ae_SingleTurn.yaml
agents: {method: single, use_mop: false, task_rewards: false}
tracking: {experiment: study-single-ae-SingleTurn}
