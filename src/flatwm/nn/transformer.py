"""A causal Transformer-XL-style stack over time: relative sinusoidal position scores with learned
content and position biases (u, v), a left context of ``context`` past steps, masking across
episode starts, post-norm blocks, and a key/value cache for step-by-step decoding.

Masking is by *segment*: a query may look at a key only when no episode starts strictly after the
key and at or before the query, and when the key lies at most ``context`` steps back. The cache
carries, for each cached key, whether it still belongs to the current episode, so decoding step
by step gives what the whole sequence gives at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from flatwm.nn.layers import Dropout


def sinusoid(distances: Tensor, dim: int) -> Tensor:
    """Sinusoidal encodings of (non-negative) distances: sin on even features, cos on odd ones."""
    freq = 10000.0 ** (-2.0 * torch.arange(dim // 2, dtype=torch.float32, device=distances.device) / dim)
    angles = distances.float()[:, None] * freq[None]
    out = torch.empty(len(distances), dim, device=distances.device)
    out[:, 0::2], out[:, 1::2] = angles.sin(), angles.cos()
    return out


@dataclass
class KVCache:
    """Per block, keys and values of the last (at most ``context``) steps, detached, and which of
    them belong to the current episode (``valid``, shape ``(B, T_cache)``)."""

    keys: list[Tensor]
    values: list[Tensor]
    valid: Tensor

    @property
    def length(self) -> int:
        return self.valid.shape[1]

    def last(self, n: int) -> KVCache:
        return KVCache([k[:, -n:] for k in self.keys], [v[:, -n:] for v in self.values], self.valid[:, -n:])

    def to(self, device: torch.device) -> KVCache:
        return KVCache([k.to(device) for k in self.keys], [v.to(device) for v in self.values], self.valid.to(device))


def visibility(is_first: Tensor, valid_cache: Tensor | None, context: int) -> Tensor:
    """``(B, T, T_cache + T)`` booleans: may query ``i`` of this chunk attend to key ``j``?

    ``is_first`` (B, T) marks episode starts in the chunk; ``valid_cache`` (B, T_cache) marks the
    cached keys that belong to the episode the chunk continues.
    """
    b, t = is_first.shape
    tc = 0 if valid_cache is None else valid_cache.shape[1]
    q_pos = torch.arange(tc, tc + t, device=is_first.device)
    k_pos = torch.arange(tc + t, device=is_first.device)
    dist = q_pos[:, None] - k_pos[None, :]
    in_window = (dist >= 0) & (dist <= context)
    # segment ids: cached keys (valid ones) are segment 0; each start in the chunk opens a new one
    seg_chunk = torch.cumsum(is_first.long(), dim=1)
    seg_keys = (
        seg_chunk if valid_cache is None else torch.cat([torch.zeros_like(valid_cache, dtype=torch.long), seg_chunk], 1)
    )
    same = seg_chunk[:, :, None] == seg_keys[:, None, :]
    if valid_cache is not None:
        same = (
            same & torch.cat([valid_cache, torch.ones(b, t, dtype=torch.bool, device=is_first.device)], 1)[:, None, :]
        )
    return same & in_window[None]


class RelativeSelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"attention width {dim} is not divisible by {heads} heads")
        self.dim, self.heads = dim, heads
        self.query, self.key, self.value, self.out = (nn.Linear(dim, dim) for _ in range(4))
        self.pos = nn.Linear(dim, dim)
        self.u = nn.Parameter(torch.zeros(dim))  # content bias
        self.v = nn.Parameter(torch.zeros(dim))  # position bias
        self.dropout = Dropout(dropout)

    def _split(self, x: Tensor) -> Tensor:
        b, t, _ = x.shape
        return x.view(b, t, self.heads, -1).transpose(1, 2)

    def forward(
        self, x: Tensor, visible: Tensor, past: tuple[Tensor, Tensor] | None
    ) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """``x`` (B, T, D); ``visible`` (B, T, T_past + T); returns the output and this chunk's
        keys and values (detached, for a cache)."""
        b, t, d = x.shape
        q, k, v = self.query(x), self.key(x), self.value(x)
        new_kv = (k.detach(), v.detach())
        if past is not None:
            k, v = torch.cat([past[0], k], 1), torch.cat([past[1], v], 1)
        n = k.shape[1]
        tp = n - t
        # scores against every distance 0..n-1, then picked per (query, key) pair
        rel = self.pos(sinusoid(torch.arange(n, device=x.device), d).to(x.dtype))  # (n, D)
        qu, qv = self._split(q + self.u), self._split(q + self.v)
        kh, vh = self._split(k), self._split(v)
        rel_h = rel.view(n, self.heads, -1).transpose(0, 1)  # (H, n, d_h)
        content = qu @ kh.transpose(-1, -2)  # (B, H, T, n)
        by_distance = torch.einsum("bhtd,hnd->bhtn", qv, rel_h)  # (B, H, T, n) indexed by distance
        dist = (torch.arange(tp, n, device=x.device)[:, None] - torch.arange(n, device=x.device)[None, :]).clamp(min=0)
        position = by_distance.gather(-1, dist.expand(b, self.heads, t, n))
        scores = (content + position) / math.sqrt(d // self.heads)
        scores = scores.masked_fill(~visible[:, None], -1e9)
        weights = self.dropout(F.softmax(scores, dim=-1))
        o = (weights @ vh).transpose(1, 2).reshape(b, t, d)
        return self.out(o), new_kv


class PostNormBlock(nn.Module):
    """``x + attention`` then LayerNorm, ``x + FFN`` then LayerNorm; ReLU FFN, dropout on both."""

    def __init__(self, dim: int, heads: int, ffn: int, dropout: float) -> None:
        super().__init__()
        self.attention = RelativeSelfAttention(dim, heads, dropout)
        self.attention_drop = Dropout(dropout)
        self.attention_norm = nn.LayerNorm(dim, eps=1e-6)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn), nn.ReLU(), nn.Linear(ffn, dim), Dropout(dropout))
        self.ffn_norm = nn.LayerNorm(dim, eps=1e-6)

    def forward(
        self, x: Tensor, visible: Tensor, past: tuple[Tensor, Tensor] | None
    ) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        a, kv = self.attention(x, visible, past)
        x = self.attention_norm(x + self.attention_drop(a))
        return self.ffn_norm(x + self.ffn(x)), kv


class CausalTransformer(nn.Module):
    def __init__(self, dim: int, blocks: int, heads: int, ffn: int, dropout: float, context: int) -> None:
        super().__init__()
        self.context = context
        self.blocks = nn.ModuleList(PostNormBlock(dim, heads, ffn, dropout) for _ in range(blocks))

    def forward(self, x: Tensor, is_first: Tensor, cache: KVCache | None = None) -> tuple[Tensor, KVCache]:
        """``x`` (B, T, D) in time order, ``is_first`` (B, T). Returns the outputs and the cache
        after this chunk (all T_cache + T steps; :meth:`KVCache.last` trims it)."""
        visible = visibility(is_first, None if cache is None else cache.valid, self.context)
        keys, values = [], []
        for i, block in enumerate(self.blocks):
            past = None if cache is None else (cache.keys[i], cache.values[i])
            x, (k, v) = block(x, visible, past)
            keys.append(k if past is None else torch.cat([past[0], k], 1))
            values.append(v if past is None else torch.cat([past[1], v], 1))
        # a key stays valid for later queries while no episode has started after it
        starts_after = torch.flip(torch.cumsum(torch.flip(is_first.long(), [1]), 1), [1]) - is_first.long()
        chunk_valid = starts_after == 0
        if cache is not None:
            prior_valid = cache.valid & ~is_first.any(dim=1, keepdim=True)
            chunk_valid = torch.cat([prior_valid, chunk_valid], 1)
        return x, KVCache(keys, values, chunk_valid)
