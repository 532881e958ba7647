# Study config: single-gt, SingleAgent with every switch of configs/recommended/SharpLoop.yaml that a single agent
# can use (the same frozen pre-trained encoder, privileged critic, training randomisation, start-state
# curriculum, teacher, margin, sizes and budget; it has no first layer to supervise and no MoP), for the
# CSAOT-vs-SingleAgent comparison (area under the learning curve) in docs/results.md.
# It extends the recommended config, so a switch added there reaches it too.
extends: ../recommended/SharpLoop.yaml
agents: {method: single-gt, use_mop: false, task_rewards: false, first_layer: ppo}
ppo: {supervised_epochs: null}
tracking: {experiment: study-single-gt-SharpLoop}
