"""Per-agent layers: one set of weights per UAV, all agents in one batched matrix product.

Methods without parameter sharing (MADDPG: one actor and one critic per UAV) keep the weights of
all N networks stacked along a leading agent axis, as ``torch.func.stack_module_state`` would,
but as plain parameters: the networks then live in one module, one optimizer and one state dict,
and a forward pass costs one ``baddbmm`` per layer instead of N small matmuls.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch import Tensor, nn


class PerAgentLinear(nn.Module):
    """N independent affine maps, ``y[b, i] = x[b, i] @ weight[i] + bias[i]``.

    Agent i's output depends only on agent i's input row and agent i's weights. Each agent's
    weights are initialised like an ``nn.Linear(in_dim, out_dim)`` of its own (uniform in
    ``+-1/sqrt(in_dim)``, weights and bias).

    The product is ``torch.baddbmm`` on the agent-major view ``(N, B, in)``: at B = 128, N = 20,
    out = 64 it was 1.2x faster than ``einsum("bni,nio->bno")`` at in = 48 and on par at
    in = 250..1000, forward and forward + backward, and 2x faster at B = 4 (CPU, one thread;
    no GPU measured).

    Args:
        num_agents: Number of agents N.
        in_dim: Input size per agent.
        out_dim: Output size per agent.

    Attributes:
        weight: ``(N, in_dim, out_dim)`` (note: transposed with respect to ``nn.Linear.weight``).
        bias: ``(N, out_dim)``.
    """

    def __init__(self, num_agents: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        if num_agents < 1:
            raise ValueError(f"PerAgentLinear: num_agents must be >= 1, got {num_agents}")
        self.num_agents = num_agents
        self.in_features = in_dim
        self.out_features = out_dim
        self.weight = nn.Parameter(torch.empty(num_agents, in_dim, out_dim))
        self.bias = nn.Parameter(torch.empty(num_agents, out_dim))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """``nn.Linear``'s default: kaiming-uniform with ``a = sqrt(5)`` is ``U(+-1/sqrt(in))``."""
        bound = 1.0 / math.sqrt(self.in_features) if self.in_features > 0 else 0.0
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor) -> Tensor:
        """``x (B, N, in_dim) -> (B, N, out_dim)``, agent i through its own weights."""
        assert x.dim() == 3 and x.shape[1:] == (self.num_agents, self.in_features), (
            f"PerAgentLinear: x must be (B, {self.num_agents}, {self.in_features}), got {tuple(x.shape)}: "
            "a network without parameter sharing runs only with the number of agents it was built for"
        )
        # (N, B, out) = bias + (N, B, in) @ (N, in, out), then back to batch first
        return torch.baddbmm(self.bias.unsqueeze(1), x.transpose(0, 1), self.weight).transpose(0, 1)

    def extra_repr(self) -> str:
        return f"num_agents={self.num_agents}, in_features={self.in_features}, out_features={self.out_features}"


class PerAgentParams(list):
    """Parameters of per-agent layers (leading axis: the agent), clipped per agent: N
    independent networks kept in one tensor must not share one gradient norm, or one agent's
    large gradient would shrink every other agent's step."""

    def __init__(self, params: Iterable[nn.Parameter], num_agents: int) -> None:
        super().__init__(params)
        wrong = [tuple(p.shape) for p in self if p.dim() < 1 or p.shape[0] != num_agents]
        if wrong:
            raise ValueError(f"PerAgentParams: every parameter needs a leading axis of {num_agents} agents, got {wrong}")
        self.num_agents = num_agents


@torch.no_grad()
def clip_grad_norm_per_agent_(params: PerAgentParams, max_norm: float) -> Tensor:
    """``torch.nn.utils.clip_grad_norm_`` for each agent on its own: agent i's gradients (row i
    of every parameter) are scaled by ``min(1, max_norm / (||g_i|| + 1e-6))``, ``||g_i||`` the
    2-norm of all of agent i's gradients together. Returns the ``(N,)`` norms before clipping."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(params.num_agents)
    norms = torch.stack([g.reshape(params.num_agents, -1).square().sum(1) for g in grads]).sum(0).sqrt()
    coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(coef.view(-1, *([1] * (g.dim() - 1))).to(g.dtype))
    return norms


def linear(in_dim: int, out_dim: int, num_agents: int | None = None) -> nn.Module:
    """One ``nn.Linear`` shared by all agents (``num_agents`` None) or a :class:`PerAgentLinear`."""
    if num_agents is None:
        return nn.Linear(in_dim, out_dim)
    return PerAgentLinear(num_agents, in_dim, out_dim)
