"""The transformer layer's CPU dropout: PyTorch's layer, parameters and eval path, masks of the same
distribution drawn from another random stream."""

import pytest
import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from lerobot_policy_viper.transformer import EncoderLayer, attention, dropout, keep_mask


def layers(p: float) -> tuple[nn.TransformerEncoderLayer, EncoderLayer]:
    torch.manual_seed(0)
    ref = nn.TransformerEncoderLayer(32, 4, 64, p, batch_first=True)
    ours = EncoderLayer(32, 4, 64, p, batch_first=True)
    ours.load_state_dict(ref.state_dict())
    return ref, ours


@pytest.mark.parametrize("p", [0.1, 0.5])
def test_keep_mask_has_the_keep_probability_and_follows_torch_seed(p):
    torch.manual_seed(3)
    keep, scale = keep_mask(torch.Size((1000, 1000)), p)
    assert keep.shape == (1000, 1000) and keep.dtype == torch.bool
    assert abs(keep.float().mean().item() - (1 - p)) < 2e-3
    assert scale == pytest.approx(1 / (1 - p), rel=1e-4)
    again = keep_mask(torch.Size((1000, 1000)), p)[0]
    torch.manual_seed(3)
    assert torch.equal(keep_mask(torch.Size((1000, 1000)), p)[0], keep)  # torch.manual_seed fixes the stream
    assert not torch.equal(again, keep)  # each call draws a new mask


def test_dropout_keeps_the_expectation_and_is_identity_outside_training():
    x = torch.rand(400, 500) + 0.5
    y = dropout(x, 0.1, True)
    zeros = (y == 0).float().mean().item()
    assert abs(zeros - 0.1) < 5e-3
    assert torch.allclose(y[y != 0], (x / 0.9)[y != 0], rtol=1e-4)
    assert abs(y.mean().item() / x.mean().item() - 1) < 5e-3
    assert dropout(x, 0.1, False) is x or torch.equal(dropout(x, 0.1, False), x)
    assert torch.equal(dropout(x, 0.0, True), x)


def test_layer_has_pytorch_parameters_and_eval_outputs():
    ref, ours = layers(0.1)
    assert list(ours.state_dict()) == list(ref.state_dict())
    x = torch.randn(2, 7, 32)
    ref.eval(), ours.eval()
    assert torch.allclose(ours(x), ref(x), atol=1e-6)


def test_training_path_is_pytorch_attention_when_nothing_is_dropped():
    """A dropout so small that no 16-bit level drops anything: our training path (own attention
    and masks) against PyTorch's, which then drops nothing either in practice."""
    ref, ours = layers(1e-9)
    ref.train(), ours.train()
    x = torch.randn(3, 9, 32, requires_grad=True)
    y_ref, y = ref(x), ours(x)
    assert torch.allclose(y, y_ref, atol=1e-5)
    q, k, v = torch.randn(3, 2, 4, 6, 8).unbind(0)
    assert torch.allclose(attention(q, k, v, 0.0), F.scaled_dot_product_attention(q, k, v), atol=1e-6)


def test_training_path_drops_and_backpropagates():
    _, ours = layers(0.5)
    ours.train()
    x = torch.randn(4, 16, 32, requires_grad=True)
    torch.manual_seed(1)
    a = ours(x)
    torch.manual_seed(1)
    b = ours(x)
    assert torch.equal(a, b) and not torch.equal(a, ours(x))
    a.square().sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    assert all(p.grad is not None for p in ours.parameters())
