"""The Graph Network-based Simulator (GNS; Sanchez-Gonzalez et al. 2020, "Learning to Simulate
Complex Physics with Graph Networks"), as LagrangeBench configures it, in plain torch.

Encoder-processor-decoder on a dense radius graph (torchsph.surrogate.graph: row i receives from
``senders[i, k]`` where ``mask[i, k]``):
  encoder    h_i = MLP_v([node features_i, embedding(type_i)]),  e_ij = MLP_e(edge features_ij)
  processor  S steps, each with its own weights, residual:
               e_ij <- e_ij + MLP_e^s([h_j, h_i, e_ij])
               h_i  <- h_i  + MLP_v^s([h_i, sum_j mask_ij e_ij])     (e_ij the updated edges)
  decoder    a_hat_i = MLP_d(h_i)   (normalised acceleration, dim values)
Every MLP has ``num_mlp_layers`` hidden layers of ``latent_size`` with ReLU, a linear output layer,
and a LayerNorm on the output except the decoder's. GNS-10-128: S = 10, latent 128, 2 hidden
layers, a 16-dim embedding of the particle type (types -1..3 -> rows 0..4 of a 9-row table).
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
    num_mlp_layers: int = 2  # hidden layers per MLP
    embedding_size: int = 16  # particle-type embedding
    input_seq_length: int = 6  # positions in, so input_seq_length - 1 velocities


def mlp(n_in: int, latent: int, n_out: int, hidden_layers: int, layer_norm: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = n_in
    for _ in range(hidden_layers):
        layers += [nn.Linear(width, latent), nn.ReLU()]
        width = latent
    layers.append(nn.Linear(width, n_out))
    if layer_norm:
        layers.append(nn.LayerNorm(n_out))
    return nn.Sequential(*layers)


class GNS(nn.Module):
    def __init__(self, node_in: int, edge_in: int, dim: int, cfg: GNSConfig):
        super().__init__()
        L, H = cfg.latent_size, cfg.num_mlp_layers
        self.dim = dim
        self.embedding = nn.Embedding(NUM_TYPE_EMBEDDINGS, cfg.embedding_size)
        self.node_encoder = mlp(node_in + cfg.embedding_size, L, L, H, True)
        self.edge_encoder = mlp(edge_in, L, L, H, True)
        self.edge_updates = nn.ModuleList([mlp(3 * L, L, L, H, True) for _ in range(cfg.num_mp_steps)])
        self.node_updates = nn.ModuleList([mlp(2 * L, L, L, H, True) for _ in range(cfg.num_mp_steps)])
        self.decoder = mlp(L, L, dim, H, False)

    def forward(self, nodes: torch.Tensor, edges: torch.Tensor, particle_type: torch.Tensor,
                senders: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """nodes (M, F), edges (M, K, G), particle_type (M,), senders/mask (M, K) -> (M, dim)."""
        h = self.node_encoder(torch.cat([nodes, self.embedding(particle_type + 1)], -1))
        m = mask[..., None].to(h.dtype)
        e = self.edge_encoder(edges)
        L = h.shape[-1]
        for edge_mlp, node_mlp in zip(self.edge_updates, self.node_updates):
            # edge_mlp([h_j, h_i, e_ij]): its first layer W [h_j, h_i, e] + b is applied blockwise,
            # W_s h and W_r h per node (M rows) before the gather, instead of on M K concatenations
            first = edge_mlp[0]
            W = first.weight
            x = (nn.functional.linear(h, W[:, :L])[senders] + nn.functional.linear(h, W[:, L:2 * L])[:, None, :]
                 + nn.functional.linear(e, W[:, 2 * L:], first.bias))
            e = e + edge_mlp[1:](x)
            h = h + node_mlp(torch.cat([h, (e * m).sum(1)], -1))
        return self.decoder(h)


__all__ = ["GNSConfig", "GNS", "mlp"]
