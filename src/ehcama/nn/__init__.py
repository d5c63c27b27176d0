"""Layers and networks: HGAT encoders, recurrent cores, policy and value heads (no learning logic)."""

from ehcama.nn.core import RecurrentCore, reset_hidden
from ehcama.nn.heads import (
    ACTION_CLAMP,
    DeterministicHead,
    QHead,
    SquashedGaussianHead,
    gaussian_exploration,
    squashed_gaussian_distribution,
    squashed_gaussian_log_prob,
    squashed_gaussian_log_prob_of_pre_tanh,
    squashed_gaussian_rsample,
    squashed_gaussian_sample,
    tanh_log_det_jacobian,
)
from ehcama.nn.hgat import FlatEncoder, GraphEncoder, HGATLayer
from ehcama.nn.networks import Actor, ActorOut, Critic, build_actor, build_critic
from ehcama.nn.per_agent import PerAgentLinear

__all__ = [
    "ACTION_CLAMP",
    "Actor",
    "ActorOut",
    "Critic",
    "DeterministicHead",
    "FlatEncoder",
    "GraphEncoder",
    "HGATLayer",
    "PerAgentLinear",
    "QHead",
    "RecurrentCore",
    "SquashedGaussianHead",
    "build_actor",
    "build_critic",
    "gaussian_exploration",
    "reset_hidden",
    "squashed_gaussian_distribution",
    "squashed_gaussian_log_prob",
    "squashed_gaussian_log_prob_of_pre_tanh",
    "squashed_gaussian_rsample",
    "squashed_gaussian_sample",
    "tanh_log_det_jacobian",
]
