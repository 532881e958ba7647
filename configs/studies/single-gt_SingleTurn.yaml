# Study config: single-gt, SingleAgent with the switches of configs/recommended/SingleTurn.yaml that a
# single agent can use (pre-trained frozen encoder, privileged critic; it has no first layer to
# supervise), for the CSAOT-vs-SingleAgent comparison (area under the learning curve) in docs/results.md.
# It extends the recommended config, so a switch added there reaches it too.
extends: ../recommended/SingleTurn.yaml
agents: {method: single-gt, use_mop: false, task_rewards: false, first_layer: ppo}
ppo: {entropy_coef: 0.01}
tracking: {experiment: study-single-gt-SingleTurn}
