"""Transformer layers equal torch's stock layers (positions off), position embedding layout, pose head."""

import pytest

torch = pytest.importorskip("torch")
from torch import nn  # noqa: E402

from models.layers import (  # noqa: E402
    AbsorbedAttention,
    MultiHeadAttention,
    PoseRegressor,
    PositionEmbeddingLearned,
    TransformerDecoder,
    TransformerDecoderLayer,
    TransformerEncoder,
    TransformerEncoderLayer,
    absorb_cross_attention,
)

D, H, FFN = 32, 4, 64


def _copy_attention(ours, stock: nn.MultiheadAttention):
    w_q, w_k, w_v = stock.in_proj_weight.chunk(3)
    b_q, b_k, b_v = stock.in_proj_bias.chunk(3)
    for proj, w, b in [(ours.q_proj, w_q, b_q), (ours.k_proj, w_k, b_k), (ours.v_proj, w_v, b_v)]:
        proj.weight.data.copy_(w)
        proj.bias.data.copy_(torch.randn_like(b))  # non-zero biases so a bias mix-up shows
        b.data.copy_(proj.bias.data)
    ours.out_proj.load_state_dict(stock.out_proj.state_dict())


def _copy_common(ours, stock, norms):
    ours.ffn[0].load_state_dict(stock.linear1.state_dict())
    ours.ffn[3].load_state_dict(stock.linear2.state_dict())
    for name in norms:
        getattr(ours, name).weight.data.copy_(torch.rand(D) + 0.5)
        getattr(stock, name).load_state_dict(getattr(ours, name).state_dict())


@pytest.mark.parametrize("norm_first", [False, True])
def test_encoder_layer_equals_torch_layer(norm_first):
    torch.manual_seed(0)
    stock = nn.TransformerEncoderLayer(D, H, FFN, dropout=0.0, activation="gelu", batch_first=True, norm_first=norm_first).eval()
    ours = TransformerEncoderLayer(D, H, FFN, dropout=0.0, norm_first=norm_first).eval()
    _copy_attention(ours.self_attn, stock.self_attn)
    _copy_common(ours, stock, ["norm1", "norm2"])
    x = torch.randn(2, 5, D)
    with torch.no_grad():
        torch.testing.assert_close(ours(x), stock(x), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("norm_first", [False, True])
def test_decoder_layer_equals_torch_layer(norm_first):
    torch.manual_seed(0)
    stock = nn.TransformerDecoderLayer(D, H, FFN, dropout=0.0, activation="gelu", batch_first=True, norm_first=norm_first).eval()
    ours = TransformerDecoderLayer(D, H, FFN, dropout=0.0, norm_first=norm_first).eval()
    _copy_attention(ours.self_attn, stock.self_attn)
    _copy_attention(ours.cross_attn, stock.multihead_attn)
    _copy_common(ours, stock, ["norm1", "norm2", "norm3"])
    tgt, memory = torch.randn(2, 3, D), torch.randn(2, 7, D)
    with torch.no_grad():
        torch.testing.assert_close(ours(tgt, memory), stock(tgt, memory), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("norm_first", [False, True])
def test_keep_computes_the_first_tokens_of_the_full_stack(norm_first):
    """``keep=k``: the stacks' outputs are the full computation's first k tokens, with positions on; the
    layers before the last still update every token (so their outputs reach the kept ones)."""
    torch.manual_seed(0)
    encoder = TransformerEncoder(D, H, 2, FFN, dropout=0.0, norm_first=norm_first, final_norm=True).eval()
    decoder = TransformerDecoder(D, H, 2, FFN, dropout=0.0, norm_first=norm_first).eval()
    x, pos, memory, memory_pos = torch.randn(3, 6, D), torch.randn(3, 6, D), torch.randn(3, 9, D), torch.randn(3, 9, D)
    with torch.no_grad():
        kept = encoder(x, pos, keep=2)
        assert kept.shape == (3, 2, D)
        torch.testing.assert_close(kept, encoder(x, pos)[:, :2], atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(decoder(x, memory, memory_pos, pos, keep=2),
                                   decoder(x, memory, memory_pos, pos)[:, :2], atol=1e-6, rtol=1e-5)
        moved = x.clone()
        moved[:, 5] += torch.randn(D)  # a token that is not kept still shapes the kept outputs
        assert not torch.allclose(encoder(moved, pos, keep=2), kept)


def test_positions_go_to_queries_and_keys_not_values():
    """With pos added to q and k only, a layer equals one whose attention sees (x+pos, x+pos, x)."""
    torch.manual_seed(0)
    layer = TransformerEncoderLayer(D, H, FFN, dropout=0.0, norm_first=False).eval()
    x, pos = torch.randn(2, 5, D), torch.randn(2, 5, D)
    with torch.no_grad():
        attn = layer.self_attn(x + pos, x + pos, x)
        expected = layer.norm2(layer.norm1(x + attn) + layer.ffn(layer.norm1(x + attn)))
        torch.testing.assert_close(layer(x, pos), expected)
        assert not torch.allclose(layer(x, pos), layer(x + pos))


def test_position_embedding_layout():
    emb = PositionEmbeddingLearned(d_model=8, max_size=5)
    pos = emb(2, 3)
    assert pos.shape == (6, 8)
    # token (y=1, x=2) is row-major index 5: [col_embed[2], row_embed[1]]
    torch.testing.assert_close(pos[5], torch.cat([emb.col_embed.weight[2], emb.row_embed.weight[1]]))
    with pytest.raises(ValueError, match="6x3 exceeds"):
        emb(6, 3)


def test_pose_regressor_gelu_mlp():
    torch.manual_seed(0)
    head = PoseRegressor(16, 3, hidden_dim=8)
    x = torch.randn(4, 16)
    expected = head.fc_o(torch.nn.functional.gelu(head.fc_h(x)))
    torch.testing.assert_close(head(x), expected)
    assert head(x).shape == (4, 3)


def test_absorbed_attention_is_the_same_function():
    """Keys and values that differ (positions on the keys), non-zero biases everywhere: the absorbed form
    equals the projected one, and a wrong fold (e.g. of the value bias) would show."""
    torch.manual_seed(0)
    attn = MultiHeadAttention(D, H, dropout=0.0).eval()
    for proj in (attn.q_proj, attn.k_proj, attn.v_proj, attn.out_proj):
        nn.init.normal_(proj.bias)
    absorbed = AbsorbedAttention(attn).eval()
    query, key, value = torch.randn(2, 3, D), torch.randn(2, 9, D), torch.randn(2, 9, D)
    with torch.no_grad():
        torch.testing.assert_close(absorbed(query, key, value), attn(query, key, value), atol=1e-5, rtol=1e-5)
    assert absorbed.query_key.weight.shape == (H * D, D) and absorbed.value_out.weight.shape == (D, H * D)


@pytest.mark.parametrize("norm_first", [False, True])
def test_absorb_cross_attention_keeps_the_decoder_output(norm_first):
    torch.manual_seed(0)
    decoder = TransformerDecoder(D, H, 2, FFN, dropout=0.0, norm_first=norm_first).eval()
    x, pos, memory, memory_pos = torch.randn(3, 6, D), torch.randn(3, 6, D), torch.randn(3, 9, D), torch.randn(3, 9, D)
    with torch.no_grad():
        expected = decoder(x, memory, memory_pos, pos, keep=2)
        absorb_cross_attention(decoder)
        torch.testing.assert_close(decoder(x, memory, memory_pos, pos, keep=2), expected, atol=1e-5, rtol=1e-5)
    assert all(isinstance(layer.cross_attn, AbsorbedAttention) for layer in decoder.layers)
    assert all(isinstance(layer.self_attn, MultiHeadAttention) for layer in decoder.layers)
