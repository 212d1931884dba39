"""The gated trace reader (``IVLRConfig.trace_read="gated"``): action queries see only the
instruction in the backbone, read the trace through zero-initialised output layers, decode the same
cached and uncached, and a no-trace model warm-started as one acts exactly as it did."""

import numpy as np
import pytest
import torch
from test_model import INSTR, TEXTS, rng_images, tiny

from ivlr_gym.model.action_head import pad_chunk
from ivlr_gym.model.sequence import KIND_ACT, Context, StageInput, collate
from ivlr_gym.model.tokenizer import add_words, build_word_tokenizer

CAPTIONS = ["grasp the bowl", "place the bowl on the plate"]


def context(seed=0) -> Context:
    o0, k1, k2, o, w = rng_images(5, seed)
    return Context(INSTR, o0, CAPTIONS, [k1, k2], {"image": o}, np.linspace(-1, 1, 8))


def open_reader(model, scale=0.1):
    """Random weights in the reader's zero-initialised output layers: a reader that reads."""
    gen = torch.Generator().manual_seed(0)
    reader = model.trace_reader
    with torch.no_grad():
        for layer in (reader.attention.out_proj, reader.ff[-1]):
            layer.weight.copy_(torch.randn(layer.weight.shape, generator=gen) * scale)


def test_action_queries_see_the_instruction_and_not_the_trace_in_the_backbone():
    m = tiny(trace_read="gated")
    o0, k1, oa = [m.encode_images(x[None])[0] for x in rng_images(3, 1)]
    row = m.new_row()
    row.prefix(m.tokens(INSTR), o0, [StageInput(m.tokens("grasp the bowl"), k1)], predict=False)
    instruction_end, prefix_len = row.query_start, row.length
    row.query([oa], np.zeros(8))
    batch = collate([row], m.token_dim)
    assert batch.position[0, prefix_len] == instruction_end  # queries start where a no-trace row's would
    assert batch.trace[0, :instruction_end].sum() == 0 and batch.trace[0, instruction_end:prefix_len].all()
    with torch.no_grad():
        embeds = m.embed(batch)
        base = m.run(embeds, batch)[0]
        for index, moves in ((prefix_len - 3, False), (instruction_end, False), (1, True)):  # trace, o_0, instruction
            e = embeds.clone()
            e[0, index] += 1.0
            delta = (m.run(e, batch)[0][prefix_len:] - base[prefix_len:]).abs().max()
            assert (delta > 1e-4) == moves, (index, float(delta))


def test_gated_cached_and_uncached_decoding_agree_and_the_gates_decide_whether_the_trace_counts():
    m = tiny(trace_read="gated")
    ctx = context()
    other = Context(ctx.instruction, ctx.obs0, ctx.captions, rng_images(2, 9), ctx.obs, ctx.state)
    closed = [m.decode_actions_uncached(c) for c in (ctx, other)]
    np.testing.assert_array_equal(closed[0], closed[1])  # output layers at 0: the keyframes cannot matter
    open_reader(m)
    uncached = m.decode_actions_uncached(ctx)
    cached = m.decode_actions(m.build_prefix(ctx), ctx.obs, ctx.state)
    np.testing.assert_allclose(cached, uncached, atol=1e-5)
    assert np.abs(m.decode_actions_uncached(other) - uncached).max() > 1e-4
    _, cache = m.generate_trace(INSTR, ctx.obs0, generator=torch.Generator().manual_seed(0))
    # generation's cache holds a reader state for every position after the instruction
    assert cache.query_start == 1 + len(m.tokens(INSTR))
    assert len(cache.trace) == cache.get_seq_length() - cache.query_start
    first = m.decode_actions(cache, ctx.obs, ctx.state)
    np.testing.assert_array_equal(first, m.decode_actions(cache, ctx.obs, ctx.state))  # cropped back


def test_packed_gated_rows_read_their_own_trace():
    """Rows of different trace lengths packed in one batch give each query its own row's trace:
    the same action loss as one batch per row."""
    m = tiny(trace_read="gated")
    open_reader(m)
    o0, k1, k2, oa, ob = [m.encode_images(x[None])[0] for x in rng_images(5, 3)]
    acts = [np.random.default_rng(i).normal(size=(8, 7)).astype(np.float32) for i in range(2)]

    def row(stages, obs, a):
        r = m.new_row()
        r.prefix(m.tokens(INSTR), o0, stages, predict=False)
        r.query([obs], np.zeros(8))
        r.action_target(*pad_chunk(a, 8))
        return r

    one = [StageInput(m.tokens("grasp the bowl"), k1)]
    two = [*one, StageInput(m.tokens("lift the bowl"), k2)]
    rows = [lambda: row(one, oa, acts[0]), lambda: row(two, ob, acts[1])]
    with torch.no_grad():
        packed = m(collate([r() for r in rows], m.token_dim))["action"]
        alone = [m(collate([r()], m.token_dim))["action"] for r in rows]
    torch.testing.assert_close(packed, sum(alone) / 2, atol=1e-5, rtol=1e-5)


def test_a_no_trace_model_warm_started_as_gated_full_acts_exactly_as_before(tmp_path):
    nt = tiny("no_trace")
    ctx = context(2)
    before = nt.decode_actions_uncached(Context(INSTR, obs=ctx.obs, state=ctx.state))
    ids = nt.tokenizer(INSTR).input_ids
    added = nt.warm_start("full", "gated", [*CAPTIONS, "rotate the cup"])
    assert added == ["rotate", "cup"] and nt.tokenizer(INSTR).input_ids == ids
    assert nt.lm_head.out_features == len(nt.tokenizer) == nt.backbone.get_input_embeddings().num_embeddings
    assert nt.config.variant == "full" and nt.trace_reader.output_norms == (0.0, 0.0)
    np.testing.assert_allclose(nt.decode_actions_uncached(ctx), before, atol=1e-6)
    np.testing.assert_allclose(nt.decode_actions(nt.build_prefix(ctx), ctx.obs, ctx.state), before, atol=1e-6)
    open_reader(nt)
    nt.save_pretrained(tmp_path / "gated")
    from ivlr_gym.model.ivlr import IVLRModel

    loaded = IVLRModel.from_pretrained(tmp_path / "gated")
    assert loaded.config.trace_read == "gated"
    np.testing.assert_array_equal(loaded.decode_actions_uncached(ctx), nt.decode_actions_uncached(ctx))
    with pytest.raises(ValueError, match="only a no_trace model"):
        tiny("full").warm_start("text_only", "gated")


def test_gated_training_rows_train_the_reader():
    m = tiny(trace_read="gated").train()
    o0, k1, oa = [m.encode_images(x[None])[0] for x in rng_images(3, 4)]
    row = m.new_row()
    row.prefix(m.tokens(INSTR), o0, [StageInput(m.tokens("grasp the bowl"), k1)], predict=False)
    row.query([oa], np.zeros(8))
    row.action_target(*pad_chunk(np.ones((8, 7), np.float32), 8))
    batch = collate([row], m.token_dim)
    assert int((batch.kind == KIND_ACT).sum()) == 1
    m(batch)["action"].backward()
    out = m.trace_reader.attention.out_proj.weight
    assert out.grad.abs().max().item() > 0  # the zero layer learns from the first step
    assert m.trace_reader.ff[-1].weight.grad.abs().max().item() > 0
    assert any(p is out for p in m.param_groups()["action"])


def test_add_words_keeps_every_old_id():
    tok = build_word_tokenizer(TEXTS)
    grown, added = add_words(tok, ["lift the cup", "grasp the bowl"])
    assert added == ["cup"] and len(grown) == len(tok) + 1
    assert {w: i for w, i in grown.get_vocab().items() if w in tok.get_vocab()} == tok.get_vocab()
    assert add_words(grown, ["lift the cup"]) == (grown, [])
