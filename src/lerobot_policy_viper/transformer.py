"""The transformer layer of `ViperModel`: PyTorch's `nn.TransformerEncoderLayer` (same parameters,
same checkpoints, same eval-mode path) whose training-time dropout masks are drawn cheaply on CPU.

Dropout on CPU costs more than the matrix products around it at the CPU presets' sizes: torch's
Bernoulli sampling draws one 32-bit number per element from a Mersenne twister, and a masked
attention matrix sends `scaled_dot_product_attention` down its unfused path. `keep_mask` draws
16 bits per element from NumPy's PCG64 instead, seeded from torch's generator (so
`torch.manual_seed` fixes it); the masks have the same distribution (keep probability 1 - p to
1/65536, scaled so the expectation is unchanged), only the random stream differs. On other devices,
and in eval mode, every path is PyTorch's own. `benchmarks/bench_dropout.py` measures it.
"""

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

_LEVELS = 1 << 16


def keep_mask(shape: torch.Size, p: float) -> tuple[Tensor, float]:
    """(bool mask of `shape`, True with probability 1 - p, to 1/65536) and the inverse keep
    probability that rescales the kept entries."""
    dropped = round(p * _LEVELS)
    n = int(np.prod(shape))
    seed = int(torch.randint(0, 2**62, ()).item())
    raw = np.random.Generator(np.random.PCG64(seed)).bit_generator.random_raw(-(-n // 4))
    bits = torch.from_numpy(raw.view(np.int16)[:n]).view(shape)
    return bits >= dropped - _LEVELS // 2, _LEVELS / (_LEVELS - dropped)


def dropout(x: Tensor, p: float, training: bool) -> Tensor:
    """`F.dropout(x, p, training)` with `keep_mask`'s masks for CPU tensors."""
    if not training or p == 0 or x.device.type != "cpu":
        return F.dropout(x, p, training)
    keep, scale = keep_mask(x.shape, p)
    return x * keep.to(x.dtype).mul_(scale)


class Dropout(nn.Dropout):
    def forward(self, x: Tensor) -> Tensor:
        return dropout(x, self.p, self.training)


class EncoderLayer(nn.TransformerEncoderLayer):
    """`nn.TransformerEncoderLayer` (batch first) with `dropout`'s masks in training on CPU; the
    state dict, the eval-mode computation and every other device are PyTorch's."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.dropout, self.dropout1, self.dropout2 = (Dropout(m.p) for m in (self.dropout, self.dropout1, self.dropout2))

    def _sa_block(self, x: Tensor, attn_mask, key_padding_mask, is_causal: bool = False) -> Tensor:
        attn = self.self_attn
        own = self.training and attn.dropout > 0 and x.device.type == "cpu"
        if not own or attn_mask is not None or key_padding_mask is not None or not attn.batch_first:
            return super()._sa_block(x, attn_mask, key_padding_mask, is_causal)
        qkv = F.linear(x, attn.in_proj_weight, attn.in_proj_bias).unflatten(-1, (3, attn.num_heads, -1))
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, heads, T, head_dim)
        y = attention(q, k, v, attn.dropout)
        return self.dropout1(attn.out_proj(y.transpose(1, 2).flatten(2)))


def attention(q: Tensor, k: Tensor, v: Tensor, p: float) -> Tensor:
    """dropout(softmax(q k^T / sqrt(d))) v, the attention of `scaled_dot_product_attention` in training."""
    weights = (q @ k.transpose(-2, -1) * q.shape[-1] ** -0.5).softmax(-1)
    return dropout(weights, p, True) @ v
