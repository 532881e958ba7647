"""Role agents: frame encoder, MLP, LSTM memory, Mixture-of-Policies head, and the worker-side Policy."""

from csaot_dist.agents.policy import ActOutput, Policy, build_policy, build_role_agent
from csaot_dist.agents.role_agent import RoleAgent, extra_dim, navigation_extra, obs_vector, roles_for

__all__ = [
    "ActOutput",
    "Policy",
    "RoleAgent",
    "build_policy",
    "build_role_agent",
    "extra_dim",
    "navigation_extra",
    "obs_vector",
    "roles_for",
]
