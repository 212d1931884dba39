"""The IVLR model on the tiny preset: masks, caching, losses, checkpoints, variants, policy."""

import json

import numpy as np
import pytest
import torch

from ivlr_gym import Trace
from ivlr_gym.model.action_head import pad_chunk
from ivlr_gym.model.config import IVLRConfig, preset
from ivlr_gym.model.ivlr import CheckpointError, IVLRModel, TraceSample, sample_flow_noise
from ivlr_gym.model.sequence import KIND_ACT, KIND_TEXT, Context, StageInput, collate
from ivlr_gym.model.tokenizer import build_word_tokenizer

TEXTS = ["put the bowl on the plate", "grasp the bowl", "place the bowl on the plate", "lift the bowl"]
INSTR = TEXTS[0]


def rng_images(n, seed=0, size=64):
    return list(np.random.default_rng(seed).integers(0, 255, (n, size, size, 3), dtype=np.uint8))


def tiny(variant="full", **kw) -> IVLRModel:
    torch.manual_seed(0)
    return IVLRModel(
        preset("tiny", variant=variant, max_stages=3, flow_steps=3, **kw), build_word_tokenizer(TEXTS)
    ).eval()


def sample(seed=0, actions=True) -> TraceSample:
    o0, k1, k2, o = rng_images(4, seed)
    acts = np.random.default_rng(seed).normal(size=(8, 7)).astype(np.float32) if actions else None
    return TraceSample(
        INSTR, o0, ["grasp the bowl", "place the bowl on the plate"], [k1, k2], o, np.zeros(8), actions=acts
    )


def _row_with_noise_and_two_queries(m, seed=0):
    """A reasoning row (noisy keyframe copies) with two action queries, and its pieces."""
    o0, k1, k2, oa, ob = [m.encode_images(x[None])[0] for x in rng_images(5, seed)]
    gen = torch.Generator().manual_seed(seed)
    stages = [
        StageInput(m.tokens("grasp the bowl"), k1, sample_flow_noise(k1.shape, gen, None)),
        StageInput(m.tokens("lift the bowl"), k2, sample_flow_noise(k2.shape, gen, None)),
    ]
    row = m.new_row()
    row.prefix(m.tokens(INSTR), o0, stages, predict=True)
    prefix_len = row.length
    row.query([oa], np.zeros(8))
    row.query([ob], np.ones(8))
    return row, prefix_len


def test_segmented_attention_keeps_private_segments_private():
    m = tiny()
    row, prefix_len = _row_with_noise_and_two_queries(m)
    batch = collate([row], m.token_dim)
    with torch.no_grad():
        embeds = m.embed(batch)
        base = m.run(embeds, batch)[0]

        def changed(index):
            e = embeds.clone()
            e[0, index] += 1.0
            return m.run(e, batch)[0]

        kind, noisy = batch.kind[0], batch.noisy[0]
        first_noisy = int(torch.nonzero(noisy)[0])
        out = changed(first_noisy)
        later_shared = [
            i for i in range(first_noisy + m.n_img, prefix_len) if not noisy[i] and batch.segment[0, i] == 0
        ]
        assert torch.equal(out[later_shared], base[later_shared])  # no shared position sees a noisy copy
        assert torch.equal(out[prefix_len:], base[prefix_len:])  # nor does a query
        assert (out[first_noisy + 1] - base[first_noisy + 1]).abs().max() > 1e-4  # its own block does
        acts = torch.nonzero(kind == KIND_ACT)[:, 0]
        out = changed(prefix_len + 1)  # an image token of the first query
        assert (out[acts[0]] - base[acts[0]]).abs().max() > 1e-4
        assert torch.equal(out[acts[1]], base[acts[1]])  # the second query does not see the first
        eot = prefix_len - 1
        out = changed(eot)
        assert torch.equal(out[:eot], base[:eot])  # causal: nothing before [EOT] moves


def test_noisy_copy_sees_what_the_ode_sampler_sees():
    """Train as you infer: the hidden states of a noisy keyframe copy in a training row equal
    those of the same block run as a velocity query against the cached context at inference."""
    m = tiny()
    o0, k1 = [m.encode_images(x[None])[0] for x in rng_images(2, 7)]
    x0, tau = sample_flow_noise(k1.shape, torch.Generator().manual_seed(1), None)
    row = m.new_row()
    row.prefix(m.tokens(INSTR), o0, [StageInput(m.tokens("grasp the bowl"), k1, (x0, tau))], predict=True)
    batch = collate([row], m.token_dim)
    with torch.no_grad():
        trained = m.run(m.embed(batch), batch)[0][batch.noisy[0]]
        cache = m.new_cache()
        ctx = m.new_row()
        ctx.text([m.special.bos, *m.tokens(INSTR)], predict=False)
        ctx.shared_image(o0)
        ctx.text(m.tokens("grasp the bowl") + [m.special.img], predict=False)
        m._run_row(ctx, cache)
        query = m.new_row(start=cache.get_seq_length())
        query.private_image(tau * k1 + (1 - tau) * x0, tau)
        inferred = m._run_row(query, cache)[1:]
    torch.testing.assert_close(trained, inferred, atol=1e-5, rtol=1e-5)


def test_packed_and_unpacked_losses_agree():
    """Two queries behind one prefix give the same losses as one row per query."""
    m = tiny()
    gen = torch.Generator().manual_seed(3)
    acts = [np.random.default_rng(i).normal(size=(8, 7)).astype(np.float32) for i in range(3)]
    o0, k1, oa, ob, oc = [m.encode_images(x[None])[0] for x in rng_images(5, 4)]
    stages = [StageInput(m.tokens("grasp the bowl"), k1, sample_flow_noise(k1.shape, gen, None))]
    queries = [(oa, np.zeros(8), acts[0][:5]), (ob, np.ones(8), acts[1]), (oc, -np.ones(8), acts[2])]

    def row(qs):
        r = m.new_row()
        r.prefix(m.tokens(INSTR), o0, stages, predict=True)
        for obs, state, a in qs:
            r.query([obs], state)
            r.action_target(*pad_chunk(a, 8))
        return r

    with torch.no_grad():
        packed = m(collate([row(queries)], m.token_dim))
        unpacked = m(collate([row([q]) for q in queries], m.token_dim))
    for key in ("text", "flow"):
        torch.testing.assert_close(packed[key], unpacked[key], atol=1e-5, rtol=1e-5)
    # L1 means over the unpadded steps of every query: packing changes nothing
    torch.testing.assert_close(packed["action"], unpacked["action"], atol=1e-5, rtol=1e-5)


def test_a_masked_keyframe_ends_its_stage_with_eoc_in_every_variant_with_captions():
    m = tiny()
    o0, k1 = [m.encode_images(x[None])[0] for x in rng_images(2)]
    row = m.new_row()
    row.prefix(
        m.tokens(INSTR),
        o0,
        [StageInput(m.tokens("grasp the bowl"), None), StageInput(m.tokens("lift"), k1)],
        predict=True,
    )
    cols = row.columns()
    text = cols["token"][cols["kind"] == KIND_TEXT].tolist()
    ids = m.special
    assert text.count(ids.eoc) == 1 and text.count(ids.img) == 1 and text[-1] == ids.eot
    assert text.index(ids.eoc) < text.index(ids.img)  # stage order kept


@pytest.mark.parametrize("variant", ["full", "text_only", "vision_only", "no_trace"])
def test_cached_and_uncached_decoding_agree(variant):
    m = tiny(variant)
    o0, k1, k2, o = rng_images(4, 2)
    ctx = Context(INSTR, o0, ["grasp the bowl", "lift the bowl"], [k1, k2], o, np.linspace(-1, 1, 8))
    cache = m.build_prefix(ctx)
    cached = m.decode_actions(cache, o, ctx.state)
    again = m.decode_actions(cache, o, ctx.state)  # the cache was cropped back
    full = m.decode_actions_uncached(ctx)
    np.testing.assert_allclose(cached, full, atol=1e-5)
    np.testing.assert_array_equal(cached, again)
    assert cached.shape == (8, 7)


def test_overfitting_one_batch_drives_every_loss_down():
    """Fresh flow noise every step (one generator, never reseeded): the flow loss must fall on
    the distribution of noisy inputs, not on one memorised pair; measured on held-out noise."""
    m = tiny().train()
    batch = [sample(0), sample(1)]
    opt = torch.optim.AdamW([p for p in m.parameters() if p.requires_grad], lr=3e-3)
    gen = torch.Generator().manual_seed(0)

    def evaluate():
        with torch.no_grad():
            runs = [m.compute_losses(batch, generator=torch.Generator().manual_seed(1000 + i)) for i in range(4)]
        return {k: float(np.mean([float(r[k]) for r in runs])) for k in ("text", "flow", "action")}

    first = evaluate()
    for step in range(150):
        losses = m.compute_losses(batch, generator=gen)
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
    last = evaluate()
    for key, factor in (("text", 0.3), ("flow", 0.8), ("action", 0.3)):
        assert last[key] < factor * first[key], (key, first[key], last[key])


def test_generate_trace_returns_valid_trace():
    m = tiny()
    trace, cache = m.generate_trace(INSTR, rng_images(1)[0], generator=torch.Generator().manual_seed(0))
    assert isinstance(trace, Trace) and 1 <= len(trace) <= 3
    assert all(s.keyframe.shape == (64, 64, 3) and s.keyframe.dtype == np.uint8 for s in trace.stages)
    assert cache.get_seq_length() > 0
    text_only, _ = tiny("text_only").generate_trace(INSTR, rng_images(1)[0])
    assert all(s.keyframe is None for s in text_only.stages)
    vision_only, _ = tiny("vision_only").generate_trace(INSTR, rng_images(1)[0])
    assert all(s.caption == "" and s.keyframe is not None for s in vision_only.stages)
    assert len(tiny("no_trace").generate_trace(INSTR, rng_images(1)[0])[0]) == 0


def test_keyframe_noise_zero_makes_the_keyframes_deterministic_and_flow_steps_count():
    m, o0 = tiny(), rng_images(1)[0]

    def keyframes(seed, **kw):
        trace, _ = m.generate_trace(INSTR, o0, generator=torch.Generator().manual_seed(seed), max_stages=1, **kw)
        return trace.stages[0].keyframe

    assert not np.array_equal(keyframes(0), keyframes(1))  # the learnt distribution: two draws differ
    assert np.array_equal(keyframes(0, keyframe_noise=0.0), keyframes(1, keyframe_noise=0.0))
    assert not np.array_equal(keyframes(0, keyframe_noise=0.5), keyframes(0))
    calls = []
    velocity = m.flow_head.velocity
    m.flow_head.velocity = lambda *a, **k: calls.append(1) or velocity(*a, **k)
    keyframes(0, flow_steps=5)
    assert len(calls) == 5  # Euler: one velocity call per step (the config's 3 otherwise)
    for bad in ({"flow_steps": 0}, {"keyframe_noise": -1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            keyframes(0, **bad)


def test_keyframe_residual_draws_keyframes_as_offsets_from_o0(tmp_path):
    """keyframe_residual: L_flow's target (and the noisy copy's clean end) is keyframe − o_0, and
    a sampled keyframe is o_0 + the ODE's output. At initialisation the flow head's velocity is
    zero, so the deterministic draw (no starting noise) is o_0 itself, against a blank latent."""
    residual, whole = tiny(keyframe_residual=True), tiny()
    o0, k1 = [whole.encode_images(x[None])[0] for x in rng_images(2, 3)]
    x0, tau = sample_flow_noise(k1.shape, torch.Generator().manual_seed(2), None)
    for m, target in ((residual, k1 - o0), (whole, k1)):
        row = m.new_row()
        row.prefix(m.tokens(INSTR), o0, [StageInput(m.tokens("grasp the bowl"), k1, (x0, tau))], predict=True)
        batch = collate([row], m.token_dim)
        torch.testing.assert_close(batch.flow_x1[0], target)
        noisy_block = batch.images[batch.image[batch.noisy].reshape(-1, m.n_img)[:, 0] // m.n_img][0]
        torch.testing.assert_close(noisy_block, tau * target + (1 - tau) * x0)

    frame = rng_images(1, 3)[0]

    def drawn(m):
        trace, _ = m.generate_trace(INSTR, frame, max_stages=1, keyframe_noise=0.0)
        return trace.stages[0].keyframe

    assert np.array_equal(drawn(residual), residual.decode_tokens(o0[None])[0])
    assert np.array_equal(drawn(whole), whole.decode_tokens(torch.zeros_like(o0)[None])[0])
    again = IVLRModel.from_pretrained(residual.save_pretrained(tmp_path / "residual"))
    assert again.config.keyframe_residual and again.layout.keyframe_residual


@pytest.mark.parametrize(
    "variant, change",
    [("text_only", "keyframes"), ("vision_only", "captions"), ("no_trace", "keyframes"), ("no_trace", "captions")],
)
def test_variants_ignore_what_they_should(variant, change):
    m = tiny(variant)
    o0, k1, k2, o = rng_images(4, 3)
    caps, kfs = ["grasp the bowl", "lift the bowl"], [k1, k2]
    a = m.decode_actions_uncached(Context(INSTR, o0, caps, kfs, o, np.zeros(8)))
    if change == "keyframes":
        kfs = rng_images(2, 9)
    else:
        caps = ["place the bowl on the plate", "put the bowl"]
    b = m.decode_actions_uncached(Context(INSTR, o0, caps, kfs, o, np.zeros(8)))
    np.testing.assert_array_equal(a, b)
    full = tiny("full")
    assert not np.allclose(
        full.decode_actions_uncached(Context(INSTR, o0, ["grasp the bowl", "lift the bowl"], [k1, k2], o, np.zeros(8))),
        full.decode_actions_uncached(Context(INSTR, o0, caps, kfs, o, np.zeros(8))),
    )


def test_save_load_same_outputs_and_action_stats(tmp_path):
    m = tiny()
    m.action_head.set_stats(np.arange(7) * 0.1, np.full(7, 2.0))
    m.set_state_stats(np.arange(11) * 0.1, np.full(11, 3.0))
    m.save_pretrained(tmp_path / "ckpt")
    loaded = IVLRModel.from_pretrained(tmp_path / "ckpt")
    o0, k1, o = rng_images(3, 4)
    ctx = Context(INSTR, o0, ["grasp the bowl"], [k1], o, np.ones(8))
    np.testing.assert_allclose(loaded.decode_actions_uncached(ctx), m.decode_actions_uncached(ctx), atol=1e-6)
    assert loaded.action_head.std.tolist() == [2.0] * 7 and loaded.state_std.tolist() == [3.0] * 11
    assert loaded.tokenizer("grasp the bowl").input_ids == m.tokenizer("grasp the bowl").input_ids


def test_binary_gripper_is_a_logistic_choice_decoded_to_plus_or_minus_one(tmp_path):
    """Entry 6 as a two-way choice: its loss is the logistic loss on the target's sign (the
    other entries keep L1), its decoded value is exactly ±1, and the switch survives a reload."""
    from ivlr_gym.model.action_head import ActionHead

    torch.manual_seed(0)
    head = ActionHead(16, 4, 7, binary_dims=(6,))
    head.set_stats(np.full(7, 0.2), np.full(7, 0.5))
    hidden = torch.randn(3, 16)
    actions = torch.randn(3, 4, 7)
    actions[..., 6] = torch.tensor([1.0, -1.0, 1.0, -1.0])
    pad = torch.zeros(3, 4, dtype=torch.bool)
    pad[2, 2:] = True
    pred = head(hidden).reshape(3, 4, 7)
    per_entry = torch.abs(pred - (actions - 0.2) / 0.5)
    per_entry[..., 6] = torch.nn.functional.binary_cross_entropy_with_logits(
        pred[..., 6], (actions[..., 6] > 0).float(), reduction="none"
    )
    expected = per_entry[~pad].mean()
    torch.testing.assert_close(head.loss(hidden, actions, pad), expected)
    assert not torch.allclose(ActionHead(16, 4, 7).loss(hidden, actions, pad), expected)  # it is a different loss

    with torch.no_grad():
        chunk = head.decode(hidden[0])
    logits = pred[0, :, 6].detach().numpy()
    np.testing.assert_array_equal(chunk[:, 6], np.where(logits > 0, 1.0, -1.0))
    np.testing.assert_allclose(chunk[:, :6], pred[0, :, :6].detach().numpy() * 0.5 + 0.2, atol=1e-6)

    m = tiny(binary_action_dims=[6])
    m.save_pretrained(tmp_path / "ckpt")
    loaded = IVLRModel.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.binary_action_dims == (6,) and loaded.action_head.binary.tolist() == [False] * 6 + [True]
    o0, k1, o = rng_images(3, 4)
    ctx = Context(INSTR, o0, ["grasp the bowl"], [k1], o, np.ones(8))
    assert set(np.abs(loaded.decode_actions_uncached(ctx)[:, 6])) == {1.0}
    with pytest.raises(ValueError, match="binary_action_dims=\\(7,\\) must be distinct entries"):
        IVLRConfig(binary_action_dims=(7,))


def _format2(state: dict) -> dict:
    """``state`` under format 2's names (before the action statistics moved into the action
    head and the token head's timestep MLP was named ``time_embedder``)."""
    old = {"action_head.mean": "action_mean", "action_head.std": "action_std"}
    return {old.get(k, k.replace("time_embedder.", "time_in.", 1)): v for k, v in state.items()}


def test_format2_checkpoints_and_training_states_load_under_todays_names(tmp_path):
    """LEGACY_KEYS: a folder written before the tensors moved loads with the same outputs, and
    a training state saved then resumes through load_state_dict (as accelerate loads it)."""
    from safetensors.torch import load_file, load_model, save_file

    m = tiny()
    m.action_head.set_stats(np.arange(7) * 0.1, np.full(7, 2.0))
    folder = m.save_pretrained(tmp_path / "ckpt")
    state = _format2(load_file(str(folder / "model.safetensors")))
    assert "action_mean" in state and "time_in.0.weight" in state and "action_head.mean" not in state
    save_file(state, str(folder / "model.safetensors"))
    meta = json.loads((folder / "config.json").read_text())
    (folder / "config.json").write_text(json.dumps({**meta, "format": 2}))
    loaded = IVLRModel.from_pretrained(folder)
    o0, k1, o = rng_images(3, 4)
    ctx = Context(INSTR, o0, ["grasp the bowl"], [k1], o, np.ones(8))
    np.testing.assert_array_equal(loaded.decode_actions_uncached(ctx), m.decode_actions_uncached(ctx))
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in m.state_dict().items())
    resumed = tiny(chunk_size=8)
    torch.nn.init.zeros_(resumed.action_head[0].weight)
    resumed.load_state_dict(_format2(m.state_dict()))
    assert torch.equal(resumed.action_head[0].weight, m.action_head[0].weight)
    save_file({k: v.contiguous() for k, v in _format2(m.state_dict()).items()}, str(tmp_path / "state.safetensors"))
    resumed.action_head.set_stats(np.zeros(7), np.ones(7))
    load_model(resumed, str(tmp_path / "state.safetensors"))  # strict: no key left over or missing
    assert resumed.action_head.std.tolist() == [2.0] * 7


def test_corrupt_checkpoints_raise_clear_errors(tmp_path):
    m = tiny()
    folder = m.save_pretrained(tmp_path / "ok")
    with pytest.raises(CheckpointError, match="'full' checkpoint, but variant 'text_only'"):
        IVLRModel.from_pretrained(folder, variant="text_only")
    (folder / "model.safetensors").write_bytes(b"\x00" * 64)
    with pytest.raises(CheckpointError, match="model.safetensors is not a readable safetensors"):
        IVLRModel.from_pretrained(folder)
    other = tiny(chunk_size=4).save_pretrained(tmp_path / "other")
    meta = json.loads((other / "config.json").read_text())
    meta["ivlr"]["chunk_size"] = 8  # config says 8, weights were saved for 4
    (other / "config.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"wrong shapes .*action_head"):
        IVLRModel.from_pretrained(other)
    nan = tiny().save_pretrained(tmp_path / "nan")
    from safetensors.torch import load_file, save_file

    state = load_file(str(nan / "model.safetensors"))
    state["action_head.0.weight"][0, 0] = float("nan")
    save_file(state, str(nan / "model.safetensors"))
    with pytest.raises(CheckpointError, match=r"non-finite values in \['action_head.0.weight'\]"):
        IVLRModel.from_pretrained(nan)
    (other / "config.json").write_text("{")
    with pytest.raises(CheckpointError, match="is not an IVLR config"):
        IVLRModel.from_pretrained(other)
    (other / "tokenizer.json").unlink()
    with pytest.raises(CheckpointError, match="has no tokenizer.json"):
        IVLRModel.from_pretrained(other)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="variant='both'"):
        IVLRConfig(variant="both")
    with pytest.raises(ValueError, match="chunk_size must be >= 1"):
        IVLRConfig(chunk_size=0)
    with pytest.raises(ValueError, match="image_size=60 must be divisible"):
        IVLRModel(IVLRConfig(image_size=60), build_word_tokenizer(TEXTS))


def test_backbone_from_a_local_hf_directory(tmp_path):
    from transformers import Qwen2Config, Qwen2ForCausalLM

    tok = build_word_tokenizer(TEXTS)
    lm = Qwen2ForCausalLM(
        Qwen2Config(
            vocab_size=len(tok),
            hidden_size=64,
            intermediate_size=128,
            num_hidden_layers=1,
            num_attention_heads=4,
            num_key_value_heads=2,
        )
    )
    lm.save_pretrained(tmp_path / "qwen")
    tok.save_pretrained(tmp_path / "qwen")
    m = IVLRModel.from_backbone(tmp_path / "qwen", preset("tiny"))
    assert m.hidden == 64
    torch.testing.assert_close(m.backbone.layers[0].mlp.up_proj.weight, lm.model.layers[0].mlp.up_proj.weight)
    n = lm.lm_head.weight.shape[0]  # loading through the Qwen2 class may add its own eos token
    torch.testing.assert_close(m.lm_head.weight[:n], lm.lm_head.weight)
    assert len(m.tokenizer) >= n and m.special.img != m.tokenizer.unk_token_id
    with pytest.raises(CheckpointError, match="not a Hugging Face model directory"):
        IVLRModel.from_backbone(tmp_path / "missing", preset("tiny"))


def test_policy_acts_on_the_trace_in_obs_and_renders_on_decode_steps():
    from policies import IVLRPolicy
    from wrappers import TraceWrapper

    from conftest import FakeSuiteEnv, ListTraceGenerator

    policy = IVLRPolicy(tiny(chunk_size=4))
    generated, _ = policy.model.generate_trace(INSTR, rng_images(1)[0])  # its own traces are valid obs too
    Trace.from_obs(generated.to_obs(3, (64, 64)))
    env = TraceWrapper(
        FakeSuiteEnv(success_at=99, max_episode_steps=50), ListTraceGenerator(2), max_stages=3, keyframe_size=32
    )
    policy.reset(seed=0)
    obs, info = env.reset(seed=0)
    assert Trace.from_obs(obs).stages[0].caption == info["trace"].stages[0].caption
    first = policy.act(obs)
    assert not policy.needs_images()  # 3 actions of the chunk are still queued
    policy.reset(seed=0)
    masked = dict(obs)
    masked["trace_keyframe_mask"] = np.zeros_like(obs["trace_keyframe_mask"])
    assert not np.allclose(policy.act(masked), first)  # a masked trace in obs changes the actions


def test_model_with_the_wan_vae_codec():
    from ivlr_gym.model.codec import WanVAECodec

    torch.manual_seed(0)
    codec = WanVAECodec.from_config(WanVAECodec.tiny_config())
    m = IVLRModel(
        preset("tiny", max_stages=1, flow_steps=2, codec=codec.config_dict()), build_word_tokenizer(TEXTS), codec=codec
    ).eval()
    trace, _ = m.generate_trace(INSTR, rng_images(1)[0])
    assert all(s.keyframe is None or s.keyframe.shape == (64, 64, 3) for s in trace.stages)
    losses = m.compute_losses([sample(0)])
    assert all(torch.isfinite(v) for v in losses.values())


def test_sb3_predict_keeps_a_context_per_env_and_resets_it():
    from policies import IVLRPolicy

    policy = IVLRPolicy(tiny(chunk_size=2))
    o = rng_images(3, 5, size=32)
    from ivlr_gym import Stage
    from ivlr_gym.contract import encode_text

    trace = Trace([Stage("grasp the bowl", o[0])]).to_obs(3, (32, 32))

    def batch(images):
        n = len(images)
        return {
            "image": np.stack(images),
            "state": np.zeros((n, 8), np.float32),
            "instruction": np.stack([encode_text(INSTR, 256)] * n),
            **{k: np.stack([v] * n) for k, v in trace.items()},
        }

    policy.predict(batch([o[0], o[1]]), episode_start=np.array([True, True]))
    first = {slot: ctx.obs0.copy() for slot, ctx in policy._contexts.items()}
    assert set(first) == {0, 1} and not np.array_equal(first[0], first[1])
    policy.predict(batch([o[2], o[2]]), episode_start=np.array([False, True]))
    np.testing.assert_array_equal(policy._contexts[0].obs0, first[0])  # env 0 keeps its o_0
    np.testing.assert_array_equal(policy._contexts[1].obs0, o[2])  # env 1 started over


def test_inputs_follow_the_model_dtype():
    """Every tensor the model makes follows its parameters (bf16 here; the same path moves
    inputs to the model's device on a GPU)."""
    m = tiny().to(torch.bfloat16)
    o0, k, o = rng_images(3)
    cache = m.build_prefix(Context(INSTR, o0, ["grasp the bowl"], [k]))
    assert m.decode_actions(cache, o, np.zeros(8)).shape == (8, 7)
    trace, _ = m.generate_trace(INSTR, o0)
    assert all(s.keyframe.dtype == np.uint8 for s in trace.stages)
    assert all(torch.isfinite(v) for v in m.compute_losses([sample(0)]).values())


def test_state_rotation_is_continuous_where_axis_angle_flips():
    """A top-down gripper sits near a rotation angle of π, where axis-angle jumps between
    n·θ and −n·θ' for nearly the same orientation; the model's rot6d features do not."""
    from scipy.spatial.transform import Rotation

    from ivlr_gym.model.ivlr import axis_angle_to_rot6d

    m = tiny()
    near_pi = np.array([2.540, 1.844, 0.004]), np.array([-2.542, -1.843, 0.008])  # seen in StackCube demos
    r0, r1 = (Rotation.from_rotvec(v) for v in near_pi)
    assert (r0.inv() * r1).magnitude() < 0.02  # about one degree apart
    states = np.array([[0.1, 0.0, 0.1, *near_pi[0], 0.02, 0.02], [0.1, 0.0, 0.1, *near_pi[1], 0.02, 0.02]])
    feats = m.state_features(states).numpy()
    assert np.abs(feats[0] - feats[1]).max() < 0.02 and np.abs(states[0] - states[1]).max() > 5
    rvs = Rotation.random(5, random_state=0).as_rotvec()
    want = Rotation.from_rotvec(rvs).as_matrix()[:, :, :2].transpose(0, 2, 1).reshape(-1, 6)
    np.testing.assert_allclose(axis_angle_to_rot6d(torch.tensor(rvs)).numpy(), want, atol=1e-6)
    assert m.state_in.in_features == 11 and tiny(state_rotation="raw").state_in.in_features == 8


def test_latency_bench_reports_trace_first_action_and_rate():
    from ivlr_gym.bench.model import bench_latency

    ((name, row),) = bench_latency(("tiny",), devices=["cpu"], repeats=1)
    assert "tiny" in name and "cpu" in name
    assert 0 < row["trace_s"] < row["first_action_s"] and row["decode_ms"] > 0
    assert row["stages"] >= 1 and np.isclose(row["ratio"], 8 / (row["decode_ms"] / 1e3))
