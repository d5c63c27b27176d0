"""The recurrent core between encoder and heads: a GRU cell shared by all agents, or an MLP layer."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ehcama.nn.per_agent import linear


class RecurrentCore(nn.Module):
    """A ``GRUCell`` applied to all ``B * N`` agents at once, or a Linear + ReLU without memory.

    Args:
        in_dim: Size of the input features.
        hidden: Width of the GRU (or of the Linear layer).
        recurrent: False replaces the GRU by Linear + ReLU; the hidden state then has size 0.
        num_agents: None: shared by all agents. An int N: one Linear per agent (memoryless only).

    Attributes:
        hidden_size: Size of the hidden state (``hidden``, or 0 when not recurrent).
        out_dim: Size of the output features (``hidden``).
    """

    def __init__(self, in_dim: int, hidden: int, recurrent: bool = True, num_agents: int | None = None) -> None:
        super().__init__()
        if recurrent and num_agents is not None:
            raise ValueError("RecurrentCore: per-agent weights (num_agents) are implemented for the memoryless core only")
        self.in_dim = in_dim
        self.recurrent = recurrent
        self.cell: nn.GRUCell | None = nn.GRUCell(in_dim, hidden) if recurrent else None
        self.linear: nn.Module | None = None if recurrent else linear(in_dim, hidden, num_agents)
        self.hidden_size = hidden if recurrent else 0
        self.out_dim = hidden

    def initial_state(
        self, batch: int, num_agents: int, device: torch.device | str | None = None
    ) -> Tensor:
        """Zero hidden state ``(batch, num_agents, hidden_size)`` (episode start)."""
        return torch.zeros(batch, num_agents, self.hidden_size, device=device)

    def forward(self, x: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
        """One step for every agent.

        Args:
            x: ``(B, N, in_dim)`` features.
            h: ``(B, N, hidden_size)`` hidden state (``(B, N, 0)`` when not recurrent).

        Returns:
            ``(out (B, N, out_dim), h_new (B, N, hidden_size))``; for the GRU ``out`` is ``h_new``.
        """
        assert x.dim() == 3 and x.shape[-1] == self.in_dim, (
            f"RecurrentCore: x must be (B, N, {self.in_dim}), got {tuple(x.shape)}"
        )
        b, n, _ = x.shape
        assert tuple(h.shape) == (b, n, self.hidden_size), (
            f"RecurrentCore: h must be ({b}, {n}, {self.hidden_size}), got {tuple(h.shape)}"
        )
        if self.cell is None:
            assert self.linear is not None
            return F.relu(self.linear(x)), x.new_zeros(b, n, 0)
        h_new = self.cell(x.reshape(b * n, -1), h.reshape(b * n, -1)).view(b, n, -1)
        return h_new, h_new


def reset_hidden(h: Tensor, done_mask: Tensor) -> Tensor:
    """Zero the hidden state of the environments whose episode finished.

    Args:
        h: ``(B, ...)`` hidden state.
        done_mask: ``(B,)`` bool, True where the episode ended (its next step starts a new one).

    Returns:
        ``h`` with the rows of finished environments set to zero.
    """
    assert done_mask.shape == h.shape[:1], (
        f"reset_hidden: done_mask must be ({h.shape[0]},), got {tuple(done_mask.shape)}"
    )
    mask = done_mask.to(torch.bool).view(-1, *([1] * (h.dim() - 1)))
    return torch.where(mask, torch.zeros_like(h), h)
