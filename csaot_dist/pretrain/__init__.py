"""Encoder pretraining on simulator ground truth (``csaot pretrain``, ``agents.encoder.kind: pretrained``).

``data`` generates labelled frames from perturbed scripted-follower episodes; ``train`` fits the
agents' ``ConvEncoder`` with linear box/centre/visibility/distance heads and writes safetensors.
"""

from csaot_dist.pretrain.config import DATA_SEED_OFFSET, PretrainConfig, load_pretrain_config

__all__ = ["DATA_SEED_OFFSET", "PretrainConfig", "load_pretrain_config"]
