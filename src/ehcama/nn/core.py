"""The recurrent core between encoder and heads: a GRU cell shared by all agents, or an MLP layer."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ehcama.nn.per_agent import PerAgentLinear, linear


@dataclass
class CorePrefix:
    """The part of one core step that reads only the first block of its input and the hidden
    state (:meth:`RecurrentCore.prefix`), so that several second blocks (a critic's actions) can
    follow one first block (its observation's features) at the cost of the second block alone.

    Attributes:
        gates: The first block's share of the input transform, bias included: the GRU's input
            gates ``W_ih[:, :P] x + b_ih`` ``(B * N, 3 * hidden)``, or the memoryless layer's
            pre-activation ``(B, N, hidden)``.
        hidden_gates: The GRU's hidden gates ``W_hh h + b_hh`` ``(B * N, 3 * hidden)``; None
            without recurrence.
        split: ``P``, the size of the first block.
    """

    gates: Tensor
    hidden_gates: Tensor | None
    split: int

    def detach(self) -> CorePrefix:
        """The same values, cut from the autograd graph (constants of a later loss)."""
        hidden_gates = None if self.hidden_gates is None else self.hidden_gates.detach()
        return CorePrefix(self.gates.detach(), hidden_gates, self.split)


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

    def prefix(self, x: Tensor, h: Tensor) -> CorePrefix:
        """What a step reads from the first ``P`` inputs ``x (B, N, P)`` and from ``h``: the
        step on ``[x, rest]`` is then :meth:`from_prefix` of it and ``rest``.

        The input transform is split by columns, ``W [x; rest] = W[:, :P] x + W[:, P:] rest``,
        which equals :meth:`forward` on the concatenation up to rounding (the products are
        summed in another order); the parameters are the same (``weight_ih`` and the others).
        """
        b, n, p = x.shape
        assert 0 < p < self.in_dim, f"RecurrentCore.prefix: x must have 1 to {self.in_dim - 1} features, got {p}"
        assert tuple(h.shape) == (b, n, self.hidden_size), (
            f"RecurrentCore: h must be ({b}, {n}, {self.hidden_size}), got {tuple(h.shape)}"
        )
        if self.cell is not None:
            cell = self.cell
            gates = torch.addmm(cell.bias_ih, x.reshape(b * n, p), cell.weight_ih[:, :p].t())
            hidden_gates = torch.addmm(cell.bias_hh, h.reshape(b * n, -1), cell.weight_hh.t())
            return CorePrefix(gates, hidden_gates, p)
        assert self.linear is not None
        if isinstance(self.linear, PerAgentLinear):
            layer = self.linear  # (N, B, out) = bias + (N, B, P) @ weight[:, :P]
            gates = torch.baddbmm(layer.bias.unsqueeze(1), x.transpose(0, 1), layer.weight[:, :p]).transpose(0, 1)
        else:
            gates = F.linear(x, self.linear.weight[:, :p], self.linear.bias)
        return CorePrefix(gates, None, p)

    def from_prefix(self, prefix: CorePrefix, rest: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
        """The step on ``[x, rest]`` from ``prefix = self.prefix(x, h)`` and the remaining
        inputs ``rest (B, N, in_dim - P)``; returns what :meth:`forward` returns."""
        b, n, r = rest.shape
        p = prefix.split
        assert p + r == self.in_dim, f"RecurrentCore: rest must have {self.in_dim - p} features, got {r}"
        if self.cell is None:
            assert self.linear is not None
            if isinstance(self.linear, PerAgentLinear):
                layer = self.linear
                pre = torch.baddbmm(prefix.gates.transpose(0, 1), rest.transpose(0, 1), layer.weight[:, p:]).transpose(0, 1)
            else:
                pre = prefix.gates + F.linear(rest, self.linear.weight[:, p:])
            return F.relu(pre), rest.new_zeros(b, n, 0)
        assert prefix.hidden_gates is not None
        gates = torch.addmm(prefix.gates, rest.reshape(b * n, r), self.cell.weight_ih[:, p:].t())
        h_new = gru_gates(gates, prefix.hidden_gates, h.reshape(b * n, -1)).view(b, n, -1)
        return h_new, h_new


def gru_gates(gates: Tensor, hidden_gates: Tensor, h: Tensor) -> Tensor:
    """A GRU cell's new state from its input gates ``W_ih x + b_ih``, hidden gates
    ``W_hh h + b_hh`` (both ``(M, 3 * H)``, in PyTorch's order reset, update, new) and state
    ``h (M, H)``: the arithmetic of ``torch.nn.GRUCell`` (ATen's CPU cell), written out
    because a cell that takes its gates precomputed is not in torch."""
    i_r, i_z, i_n = gates.chunk(3, 1)
    h_r, h_z, h_n = hidden_gates.chunk(3, 1)
    reset = torch.sigmoid(h_r + i_r)
    update = torch.sigmoid(h_z + i_z)
    new = torch.tanh(i_n + h_n * reset)
    return (h - new) * update + new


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
