"""The Graph Network-based Simulator (GNS; Sanchez-Gonzalez et al. 2020, "Learning to Simulate
Complex Physics with Graph Networks"), as LagrangeBench configures it, in plain torch.

Encoder-processor-decoder on a dense radius graph (torchsph.surrogate.graph: row i receives from
``senders[i, k]`` where ``mask[i, k]``):
  encoder    h_i = MLP_v([node features_i, embedding(type_i)]),  e_ij = MLP_e(edge features_ij)
  processor  S steps, each with its own weights (a jraph ``GraphNetwork`` block), then residual:
               de_ij = MLP_e^s([h_j, h_i, e_ij])
               dh_i  = MLP_v^s([h_i, sum_j mask_ij de_ij])     (``aggregate="delta"``)
               e_ij <- e_ij + de_ij,   h_i <- h_i + dh_i
  decoder    a_hat_i = MLP_d(h_i)   (normalised acceleration, dim values)
As in LagrangeBench (``models/gns.py``, ``build_mlp`` in ``models/utils.py``) and the original
GNS, the node update aggregates the edge *increments* de_ij; ``aggregate="updated"`` aggregates
the updated edges e_ij + de_ij instead (the ``gns_10_128_h2`` variant).
Every MLP has ``num_mlp_layers`` linear layers (LagrangeBench's count: num_mlp_layers - 1 hidden
layers of ``latent_size`` with ReLU, then the output layer), and a LayerNorm (scale and offset) on
the output except the decoder's. Initialisation as Haiku's defaults (``hk.Linear``, ``hk.Embed``): weights
1 / sqrt(fan_in) x a standard normal truncated to [-2, 2], zero biases, the type embedding a
standard normal truncated to [-2, 2]. GNS-10-128: S = 10, latent 128, 2 linear layers per MLP, a 16-dim embedding of the
particle type (types -1..3 -> rows 0..4 of a 9-row table); 1,212,306 parameters in 2D with the
DAM features (10 velocity + 4 boundary + 2 force node inputs, 3 edge inputs).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

NUM_TYPE_EMBEDDINGS = 9


@dataclass
class GNSConfig:
    name: str = "gns"
    num_mp_steps: int = 10  # message-passing steps S
    latent_size: int = 128
    num_mlp_layers: int = 2  # linear layers per MLP (LagrangeBench's count): num_mlp_layers - 1 hidden
    embedding_size: int = 16  # particle-type embedding
    input_seq_length: int = 6  # positions in, so input_seq_length - 1 velocities
    aggregate: str = "delta"  # node update sums the edge increments (delta, LagrangeBench) or the updated edges


AGGREGATES = ("delta", "updated")


def truncated_normal_(t: torch.Tensor, std: float) -> torch.Tensor:
    """Haiku's ``TruncatedNormal(stddev=std)``: std x a standard normal truncated to [-2, 2] (so the
    values' std is 0.88 std)."""
    return nn.init.trunc_normal_(t, 0.0, std, -2.0 * std, 2.0 * std)


def mlp(n_in: int, latent: int, n_out: int, num_layers: int, layer_norm: bool) -> nn.Sequential:
    """``num_layers`` linear layers (widths latent, ..., latent, n_out) with ReLU between them and
    an optional LayerNorm on the output; Haiku's initialisation."""
    if num_layers < 1:
        raise ValueError(f"an MLP needs at least one linear layer, got num_layers={num_layers}")
    layers: list[nn.Module] = []
    width = n_in
    for _ in range(num_layers - 1):
        layers += [nn.Linear(width, latent), nn.ReLU()]
        width = latent
    layers.append(nn.Linear(width, n_out))
    for m in layers:
        if isinstance(m, nn.Linear):
            truncated_normal_(m.weight, 1.0 / m.in_features ** 0.5)
            nn.init.zeros_(m.bias)
    if layer_norm:
        layers.append(nn.LayerNorm(n_out))
    return nn.Sequential(*layers)


class GNS(nn.Module):
    def __init__(self, node_in: int, edge_in: int, dim: int, cfg: GNSConfig):
        super().__init__()
        L, H = cfg.latent_size, cfg.num_mlp_layers
        if cfg.aggregate not in AGGREGATES:
            raise ValueError(f"model.aggregate={cfg.aggregate!r}; choose {' or '.join(AGGREGATES)}")
        self.dim = dim
        self.aggregate_delta = cfg.aggregate == "delta"
        self.embedding = nn.Embedding(NUM_TYPE_EMBEDDINGS, cfg.embedding_size)
        truncated_normal_(self.embedding.weight, 1.0)
        self.node_encoder = mlp(node_in + cfg.embedding_size, L, L, H, True)
        self.edge_encoder = mlp(edge_in, L, L, H, True)
        self.edge_updates = nn.ModuleList([mlp(3 * L, L, L, H, True) for _ in range(cfg.num_mp_steps)])
        self.node_updates = nn.ModuleList([mlp(2 * L, L, L, H, True) for _ in range(cfg.num_mp_steps)])
        self.decoder = mlp(L, L, dim, H, False)

    def forward(self, nodes: torch.Tensor, edges: torch.Tensor, particle_type: torch.Tensor,
                senders: torch.Tensor, mask: torch.Tensor, receivers: torch.Tensor | None = None) -> torch.Tensor:
        """nodes (M, F), particle_type (M,) -> (M, dim); the edges in one of two layouts
        (torchsph.surrogate.graph): dense rows, edges (M, K, G) with senders/mask (M, K), or a
        flat list, edges (E, G) with senders/receivers/mask (E,). Both give the same sums."""
        h = self.node_encoder(torch.cat([nodes, self.embedding(particle_type + 1)], -1))
        m = mask[..., None].to(h.dtype)
        e = self.edge_encoder(edges)
        L = h.shape[-1]
        for edge_mlp, node_mlp in zip(self.edge_updates, self.node_updates):
            # edge_mlp([h_j, h_i, e_ij]): its first layer W [h_j, h_i, e] + b is applied blockwise,
            # W_s h and W_r h per node (M rows) before the gather, instead of on every edge's concatenation
            first = edge_mlp[0]
            W = first.weight
            hs, hr = nn.functional.linear(h, W[:, :L]), nn.functional.linear(h, W[:, L:2 * L])
            x = hs[senders] + (hr[:, None, :] if receivers is None else hr[receivers]) \
                + nn.functional.linear(e, W[:, 2 * L:], first.bias)
            de = edge_mlp[1:](x)
            e = e + de
            msg = (de if self.aggregate_delta else e) * m
            agg = msg.sum(1) if receivers is None else h.new_zeros(h.shape).index_add_(0, receivers, msg)
            h = h + node_mlp(torch.cat([h, agg], -1))
        return self.decoder(h)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


__all__ = ["GNSConfig", "GNS", "mlp", "truncated_normal_", "AGGREGATES"]
