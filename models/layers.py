"""Transformer layers, 2-D position embedding and pose heads shared by the MS-Transformer and the RPR.

DETR-style layers (batch first, (B, N, D)); differences from ``torch.nn.TransformerEncoderLayer``/``DecoderLayer``:
- optional positions are added to queries and keys, never to values (``pos`` on memory, ``query_pos`` on targets);
- one ``norm_first`` flag picks pre-norm (MS-Transformer) or post-norm (the reference RPR, stock PyTorch layer);
- attention is written out (scaled scores, softmax, dropout, weighted sum), so eval and export trace the same ops;
  ``scaled_dot_product_attention`` trains no faster here and exports a dozen shape nodes around its key transpose;
- ``AbsorbedAttention`` is a trained attention's inference form without key and value projections (export).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class MultiHeadAttention(nn.Module):
    """Multi-head attention with separate q/k/v projections; dropout on the attention weights in training."""

    def __init__(self, d_model: int, nhead: int, dropout: float):
        super().__init__()
        if d_model % nhead:
            raise ValueError(f"d_model {d_model} is not divisible by nhead {nhead}")
        self.nhead = nhead
        self.dropout = dropout
        self.q_proj = nn.Linear(d_model, d_model)
        self.k_proj = nn.Linear(d_model, d_model)
        self.v_proj = nn.Linear(d_model, d_model)
        self.out_proj = nn.Linear(d_model, d_model)
        # As nn.MultiheadAttention: Xavier-uniform input projections, zero biases.
        for proj in (self.q_proj, self.k_proj, self.v_proj):
            nn.init.xavier_uniform_(proj.weight)
            nn.init.zeros_(proj.bias)
        nn.init.zeros_(self.out_proj.bias)

    def _heads(self, x_bnd: torch.Tensor) -> torch.Tensor:
        b, n, d = x_bnd.shape
        return x_bnd.reshape(b, n, self.nhead, d // self.nhead).transpose(1, 2)

    def forward(self, query_bnd: torch.Tensor, key_bmd: torch.Tensor, value_bmd: torch.Tensor) -> torch.Tensor:
        q = self._heads(self.q_proj(query_bnd))
        k = self._heads(self.k_proj(key_bmd))
        v = self._heads(self.v_proj(value_bmd))
        weights = torch.softmax((q * q.shape[-1] ** -0.5) @ k.transpose(-2, -1), dim=-1)
        out = F.dropout(weights, self.dropout, self.training) @ v
        b, h, n, dh = out.shape
        return self.out_proj(out.transpose(1, 2).reshape(b, n, h * dh))


class AbsorbedAttention(nn.Module):
    """A trained ``MultiHeadAttention`` with its key and value projections folded into the query and output
    sides, for inference: per head, scores (q W_q^T + b_q) W_k k^T / sqrt(d_h) and outputs (P v) W_v^T W_o^T.

    The same function up to rounding (the key bias adds the same amount to every score of a query, which the
    softmax drops; the value bias passes through weights that sum to one), without projecting the keys and
    values: cheaper when heads x queries are fewer than the keys, as in a refinement step (4 heads x 6 tokens
    against 128 image tokens). Queries come out of ``query_key`` as (B, N * heads, d) with no transpose.
    """

    def __init__(self, attn: MultiHeadAttention):
        super().__init__()
        h, d = attn.nhead, attn.q_proj.in_features
        dh = d // h
        self.nhead = h
        self.dropout = attn.dropout
        self.query_key = nn.Linear(d, h * d)
        self.value_out = nn.Linear(h * d, d)
        with torch.no_grad():
            w_q, w_k, w_v = (proj.weight.reshape(h, dh, d) for proj in (attn.q_proj, attn.k_proj, attn.v_proj))
            scale = dh**-0.5
            self.query_key.weight.copy_(torch.einsum("hei,hej->hji", w_q, w_k).reshape(h * d, d) * scale)
            self.query_key.bias.copy_(torch.einsum("he,hej->hj", attn.q_proj.bias.reshape(h, dh), w_k).reshape(-1)
                                      * scale)
            w_o = attn.out_proj.weight.reshape(d, h, dh)
            self.value_out.weight.copy_(torch.einsum("hej,ohe->ohj", w_v, w_o).reshape(d, h * d))
            self.value_out.bias.copy_(attn.out_proj(attn.v_proj.bias))

    def forward(self, query_bnd: torch.Tensor, key_bmd: torch.Tensor, value_bmd: torch.Tensor) -> torch.Tensor:
        b, n, d = query_bnd.shape
        queries = self.query_key(query_bnd).reshape(b, n * self.nhead, d)
        weights = torch.softmax(queries @ key_bmd.transpose(-2, -1), dim=-1)
        out = F.dropout(weights, self.dropout, self.training) @ value_bmd
        return self.value_out(out.reshape(b, n, self.nhead * d))


class FeedForward(nn.Sequential):
    """Linear d->ffn, GELU, dropout, Linear ffn->d."""

    def __init__(self, d_model: int, dim_feedforward: int, dropout: float):
        super().__init__(
            nn.Linear(d_model, dim_feedforward), nn.GELU(), nn.Dropout(dropout), nn.Linear(dim_feedforward, d_model)
        )


def _with_pos(x: torch.Tensor, pos: torch.Tensor | None) -> torch.Tensor:
    return x if pos is None else x + pos


def _first(x_bnd: torch.Tensor | None, keep: int | None) -> torch.Tensor | None:
    """The first `keep` tokens of x (all of them for None; None stays None)."""
    return x_bnd if keep is None or x_bnd is None else x_bnd[:, :keep]


class TransformerEncoderLayer(nn.Module):
    """Self-attention + FFN, residuals with dropout, LayerNorm before (pre-norm) or after (post-norm) each."""

    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float, norm_first: bool):
        super().__init__()
        self.norm_first = norm_first
        self.self_attn = MultiHeadAttention(d_model, nhead, dropout)
        self.ffn = FeedForward(d_model, dim_feedforward, dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def forward(self, src_bnd: torch.Tensor, pos_bnd: torch.Tensor | None = None,
                keep: int | None = None) -> torch.Tensor:
        """keep: compute only the first `keep` tokens' outputs (their attention still reads every token)."""
        x = src_bnd
        if self.norm_first:
            h = self.norm1(x)
            qk = _with_pos(h, pos_bnd)
            x = _first(x, keep) + self.dropout1(self.self_attn(_first(qk, keep), qk, h))
            x = x + self.dropout2(self.ffn(self.norm2(x)))
        else:
            qk = _with_pos(x, pos_bnd)
            x = self.norm1(_first(x, keep) + self.dropout1(self.self_attn(_first(qk, keep), qk, x)))
            x = self.norm2(x + self.dropout2(self.ffn(x)))
        return x


class TransformerDecoderLayer(nn.Module):
    """Self-attention over targets, cross-attention to memory, FFN (DETR decoder layer)."""

    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float, norm_first: bool):
        super().__init__()
        self.norm_first = norm_first
        self.self_attn = MultiHeadAttention(d_model, nhead, dropout)
        self.cross_attn = MultiHeadAttention(d_model, nhead, dropout)
        self.ffn = FeedForward(d_model, dim_feedforward, dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm3 = nn.LayerNorm(d_model)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)

    def forward(
        self,
        tgt_bqd: torch.Tensor,
        memory_bnd: torch.Tensor,
        pos_bnd: torch.Tensor | None = None,
        query_pos_bqd: torch.Tensor | None = None,
        keep: int | None = None,
    ) -> torch.Tensor:
        """keep: compute only the first `keep` targets' outputs (their self-attention still reads every target)."""
        x = tgt_bqd
        key = _with_pos(memory_bnd, pos_bnd)
        if self.norm_first:
            h = self.norm1(x)
            qk = _with_pos(h, query_pos_bqd)
            x = _first(x, keep) + self.dropout1(self.self_attn(_first(qk, keep), qk, h))
            h = self.norm2(x)
            x = x + self.dropout2(self.cross_attn(_with_pos(h, _first(query_pos_bqd, keep)), key, memory_bnd))
            x = x + self.dropout3(self.ffn(self.norm3(x)))
        else:
            qk = _with_pos(x, query_pos_bqd)
            x = self.norm1(_first(x, keep) + self.dropout1(self.self_attn(_first(qk, keep), qk, x)))
            x = self.norm2(x + self.dropout2(self.cross_attn(_with_pos(x, _first(query_pos_bqd, keep)), key,
                                                              memory_bnd)))
            x = self.norm3(x + self.dropout3(self.ffn(x)))
        return x


class TransformerEncoder(nn.Module):
    """A stack of encoder layers with an optional final LayerNorm (DETR adds it for pre-norm)."""

    def __init__(
        self, d_model: int, nhead: int, num_layers: int, dim_feedforward: int, dropout: float, norm_first: bool,
        final_norm: bool,
    ):
        super().__init__()
        self.layers = nn.ModuleList(
            TransformerEncoderLayer(d_model, nhead, dim_feedforward, dropout, norm_first) for _ in range(num_layers)
        )
        self.norm = nn.LayerNorm(d_model) if final_norm else nn.Identity()

    def forward(self, src_bnd: torch.Tensor, pos_bnd: torch.Tensor | None = None,
                keep: int | None = None) -> torch.Tensor:
        """keep: return only the first `keep` tokens, which the last layer alone computes (the rest of its
        output would be discarded)."""
        x = src_bnd
        for i, layer in enumerate(self.layers):
            x = layer(x, pos_bnd, keep if i == len(self.layers) - 1 else None)
        return self.norm(x)


class TransformerDecoder(nn.Module):
    """A stack of decoder layers followed by a LayerNorm (always present in DETR)."""

    def __init__(
        self, d_model: int, nhead: int, num_layers: int, dim_feedforward: int, dropout: float, norm_first: bool
    ):
        super().__init__()
        self.layers = nn.ModuleList(
            TransformerDecoderLayer(d_model, nhead, dim_feedforward, dropout, norm_first) for _ in range(num_layers)
        )
        self.norm = nn.LayerNorm(d_model)

    def forward(
        self, tgt_bqd: torch.Tensor, memory_bnd: torch.Tensor, pos_bnd: torch.Tensor | None,
        query_pos_bqd: torch.Tensor | None, keep: int | None = None,
    ) -> torch.Tensor:
        """keep: return only the first `keep` targets, which the last layer alone computes."""
        x = tgt_bqd
        for i, layer in enumerate(self.layers):
            x = layer(x, memory_bnd, pos_bnd, query_pos_bqd, keep if i == len(self.layers) - 1 else None)
        return self.norm(x)


def absorb_cross_attention(module: nn.Module) -> nn.Module:
    """`module`, every ``TransformerDecoderLayer``'s cross-attention replaced by its ``AbsorbedAttention`` (in
    place; for export, where the keys and values are image tokens and the queries a few)."""
    for layer in module.modules():
        if isinstance(layer, TransformerDecoderLayer) and isinstance(layer.cross_attn, MultiHeadAttention):
            layer.cross_attn = AbsorbedAttention(layer.cross_attn)
    return module


def xavier_init_(module: nn.Module) -> None:
    """Xavier-uniform on every parameter with more than one dimension (DETR's ``_reset_parameters``)."""
    for p in module.parameters():
        if p.dim() > 1:
            nn.init.xavier_uniform_(p)


class PositionEmbeddingLearned(nn.Module):
    """Learned absolute 2-D position embedding (DETR): column and row tables of ``max_size`` entries, d/2 each.

    ``forward(h, w)`` returns (h*w, d) in row-major token order, [col_embed(x), row_embed(y)] per token.
    Maps larger than ``max_size`` in either direction are rejected.
    """

    def __init__(self, d_model: int = 256, max_size: int = 50):
        super().__init__()
        if d_model % 2:
            raise ValueError(f"d_model {d_model} must be even")
        self.max_size = max_size
        self.row_embed = nn.Embedding(max_size, d_model // 2)
        self.col_embed = nn.Embedding(max_size, d_model // 2)
        nn.init.uniform_(self.row_embed.weight)
        nn.init.uniform_(self.col_embed.weight)

    def forward(self, h: int, w: int) -> torch.Tensor:
        if h > self.max_size or w > self.max_size:
            raise ValueError(f"feature map {h}x{w} exceeds the position table ({self.max_size}x{self.max_size})")
        x_wc = self.col_embed.weight[:w]
        y_hc = self.row_embed.weight[:h]
        pos_hwd = torch.cat([x_wc[None].expand(h, w, -1), y_hc[:, None].expand(h, w, -1)], dim=-1)
        return pos_hwd.reshape(h * w, -1)


class PoseRegressor(nn.Module):
    """MLP head: Linear d->hidden, GELU, Linear hidden->out, Xavier-uniform weights (MS-Transformer's head)."""

    def __init__(self, d_model: int, out_dim: int, hidden_dim: int = 1024):
        super().__init__()
        self.fc_h = nn.Linear(d_model, hidden_dim)
        self.fc_o = nn.Linear(hidden_dim, out_dim)
        xavier_init_(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc_o(F.gelu(self.fc_h(x)))
