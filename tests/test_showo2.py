"""Show-o2 1.5B's architecture and the converter from its released checkpoint.

No checkpoint can be downloaded here, so the tests write a scaled-down one in Show-o2's key
layout (same names, small widths, random values) and compare the converted model's parts
with computations written out from Show-o2's formulas on the same tensors.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from ivlr_gym.model.codec import WanVAECodec
from ivlr_gym.model.config import SHOWO2_VOCAB, preset
from ivlr_gym.model.convert_showo2 import SHOWO2_ADDED_TOKENS, CheckpointError
from ivlr_gym.model.ivlr import IVLRModel, TraceSample, count_parameters_meta
from ivlr_gym.model.sequence import Context, collate
from ivlr_gym.model.showo2 import block_owners
from ivlr_gym.model.tokenizer import ADDED_TOKENS

WORDS = ["pick", "up", "the", "red", "cube", "grasp", "it", "lift"]
D, LAYERS, HEADS, KV, FF = 32, 2, 4, 2, 64  # the LM
SW, SL, SH, SF = 24, 2, 2, 40  # the SigLIP path
HH, HL, HHEADS, HKV, HD, HF = 48, 2, 4, 2, 12, 96  # the flow head
C, P, GRID, FREQ = 4, 2, 4, 16  # latent channels, patch, tokens per side, timestep sinusoid


# ---- a scaled-down Show-o2 checkpoint, written from Show-o2's names and shapes -------------------
def _qwen_dir(tmp_path):
    """A Qwen2-like LM folder: config.json + a tokenizer without any of IVLR's tokens."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, Qwen2Config

    vocab = {"[UNK]": 0, **{w: i + 1 for i, w in enumerate(WORDS)}, "<|endoftext|>": len(WORDS) + 1}  # Qwen2's eos
    vocab["<|vision_start|>"] = len(vocab)  # Show-o2's image opener: [IMG]'s row starts as its copy
    tok = Tokenizer(models.WordLevel(vocab, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    folder = tmp_path / "qwen"
    PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="[UNK]").save_pretrained(folder)
    Qwen2Config(
        hidden_size=D, intermediate_size=FF, num_hidden_layers=LAYERS, num_attention_heads=HEADS,
        num_key_value_heads=KV, vocab_size=151936, max_position_embeddings=512, tie_word_embeddings=True,
    ).save_pretrained(folder)  # fmt: skip
    return folder, len(vocab) + 1 + len(SHOWO2_ADDED_TOKENS)  # + [PAD]


def _showo2_state(vocab: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)

    def r(*shape, mean=0.0):
        return mean + 0.2 * torch.randn(*shape, generator=g)

    s: dict[str, torch.Tensor] = {
        "showo.model.embed_tokens.weight": r(vocab, D),
        "showo.model.norm.weight": r(D, mean=1),
    }
    hd = D // HEADS
    for i in range(LAYERS):
        a = f"showo.model.layers.{i}."
        s |= {
            a + "self_attn.q_proj.weight": r(D, D), a + "self_attn.q_proj.bias": r(D),
            a + "self_attn.k_proj.weight": r(KV * hd, D), a + "self_attn.k_proj.bias": r(KV * hd),
            a + "self_attn.v_proj.weight": r(KV * hd, D), a + "self_attn.v_proj.bias": r(KV * hd),
            a + "self_attn.o_proj.weight": r(D, D), a + "mlp.gate_proj.weight": r(FF, D),
            a + "mlp.up_proj.weight": r(FF, D), a + "mlp.down_proj.weight": r(D, FF),
            a + "input_layernorm.weight": r(D, mean=1), a + "post_attention_layernorm.weight": r(D, mean=1),
        }  # fmt: skip
    s["showo.lm_head.weight"] = r(vocab, D)
    s |= {
        "image_embedder_gen.proj.weight": r(D, C, P, P), "image_embedder_gen.proj.bias": r(D),
        "image_embedder_und.proj.weight": r(SW, C, P, P), "image_embedder_und.proj.bias": r(SW),
        "position_embedding.weight": r(GRID * GRID, SW),
        "fusion_proj.0.weight": r(SW + D, mean=1), "fusion_proj.1.weight": r(D, SW + D), "fusion_proj.1.bias": r(D),
        "fusion_proj.3.weight": r(D, D), "fusion_proj.3.bias": r(D),
        "time_embed.mlp.0.weight": r(HH, FREQ), "time_embed.mlp.0.bias": r(HH),
        "time_embed.mlp.2.weight": r(HH, HH), "time_embed.mlp.2.bias": r(HH),
        "time_embed_proj.weight": r(D, HH), "time_embed_proj.bias": r(D),
        "diff_proj.0.weight": r(HH, D), "diff_proj.0.bias": r(HH),
        "diff_proj.2.weight": r(HH, HH), "diff_proj.2.bias": r(HH),
        "diffusion_head_b.norm_final.weight": r(HH, mean=1), "diffusion_head_b.linear.weight": r(P * P * C, HH),
        "diffusion_head_b.linear.bias": r(P * P * C), "diffusion_head_b.adaLN_modulation.1.weight": r(2 * HH, HH),
        "diffusion_head_b.adaLN_modulation.1.bias": r(2 * HH),
    }  # fmt: skip
    for i in range(SL):
        a = f"und_trans.layers.{i}."
        s |= {
            a + "layer_norm1.weight": r(SW, mean=1), a + "layer_norm1.bias": r(SW),
            a + "layer_norm2.weight": r(SW, mean=1), a + "layer_norm2.bias": r(SW),
            a + "mlp.fc1.weight": r(SF, SW), a + "mlp.fc1.bias": r(SF),
            a + "mlp.fc2.weight": r(SW, SF), a + "mlp.fc2.bias": r(SW),
            **{a + f"self_attn.{n}.{w}": r(SW, SW) if w == "weight" else r(SW)
               for n in ("q_proj", "k_proj", "v_proj", "out_proj") for w in ("weight", "bias")},
        }  # fmt: skip
    for i in range(HL):
        a = f"diffusion_head_a.{i}."
        s |= {
            a + "self_attn.q_proj.weight": r(HHEADS * HD, HH), a + "self_attn.k_proj.weight": r(HKV * HD, HH),
            a + "self_attn.v_proj.weight": r(HKV * HD, HH), a + "self_attn.o_proj.weight": r(HH, HHEADS * HD),
            a + "self_attn.q_norm.weight": r(HD, mean=1), a + "self_attn.k_norm.weight": r(HD, mean=1),
            a + "mlp.gate_proj.weight": r(HF, HH), a + "mlp.up_proj.weight": r(HF, HH),
            a + "mlp.down_proj.weight": r(HH, HF),
            a + "input_layernorm.weight": r(HH, mean=1), a + "post_attention_layernorm.weight": r(HH, mean=1),
            a + "adaLN_modulation.1.weight": r(6 * HH, HH), a + "adaLN_modulation.1.bias": r(6 * HH),
        }  # fmt: skip
    return s


def _write_checkpoint(folder, state, **config):
    folder.mkdir(parents=True, exist_ok=True)
    cfg = {
        "_class_name": "Showo2Qwen2_5", "hidden_size": D, "image_latent_dim": C, "image_latent_height": GRID,
        "image_latent_width": GRID, "patch_size": P, "clip_latent_dim": SW, "num_diffusion_layers": HL,
        "add_time_embeds": True, "llm_vocab_size": state["showo.model.embed_tokens.weight"].shape[0],
    } | config  # fmt: skip
    (folder / "config.json").write_text(json.dumps(cfg))
    torch.save(state, folder / "pytorch_model.bin")
    return folder


@pytest.fixture(scope="module")
def showo2(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("showo2")
    llm, vocab = _qwen_dir(tmp)
    state = _showo2_state(vocab)
    codec = WanVAECodec.from_config(WanVAECodec.tiny_config(z_dim=C))
    folder = _write_checkpoint(tmp / "ckpt", state)
    model = IVLRModel.from_showo2(folder, llm, codec=codec, semantic_heads=SH, max_stages=2, flow_steps=2)
    return dict(tmp=tmp, llm=llm, vocab=vocab, state=state, codec=codec, folder=folder, model=model)


# ---- the preset ---------------------------------------------------------------------------------
def test_preset_has_showo2_parameter_count():
    """Show-o2 1.5B has 3,063,740,640 parameters; the preset's Show-o2 parts have exactly that
    many, with IVLR's own (the [ACT] query, state input, action head, its token rows) apart."""
    ivlr_tokens = 2 + len(ADDED_TOKENS)  # [BOS] and [UNK] (Qwen2.5 has neither) + the trace tokens
    counts = count_parameters_meta(preset("showo2-1.5b"), vocab_size=SHOWO2_VOCAB + ivlr_tokens)
    d = preset("showo2-1.5b").backbone["hidden_size"]
    ivlr_rows = 2 * ivlr_tokens * d  # input embedding and (untied) LM head
    showo2 = sum(counts[k] for k in ("backbone", "lm_head", "image_input", "time_input", "flow_head")) - ivlr_rows
    assert showo2 == 3_063_740_640
    assert counts["flow_head"] == 7_344_128 + 859_997_440 + 8_525_888  # diff_proj, 10 adaLN blocks, final layer
    assert counts["image_input"] == 99_840 + 397_141_792 + 6_493_824  # gen patches, semantic path, fusion
    assert counts["action"] + ivlr_rows == counts["total"] - counts["codec"] - showo2 > 0
    cfg = preset("showo2-1.5b")  # Show-o2's flow schedule: 50 Euler steps on a grid shifted by 3,
    assert (cfg.flow_steps, cfg.sampler, cfg.time_shift) == (50, "euler", 3.0)  # training τ by exp(μ(730 tokens))
    assert cfg.training_time_shift == pytest.approx(math.exp(0.5 + (730 - 256) * 0.65 / 3840))


# ---- the converter -----------------------------------------------------------------------------
def test_every_key_lands_and_ids_are_kept(showo2):
    model, state, vocab = showo2["model"], showo2["state"], showo2["vocab"]
    from ivlr_gym.model.convert_showo2 import map_key

    target = model.state_dict()
    for key, value in state.items():
        got = target[map_key(key)]
        got = got[:vocab] if key.endswith(("embed_tokens.weight", "lm_head.weight")) else got
        assert torch.equal(got, value), key
    tok = model.tokenizer
    assert [tok.convert_tokens_to_ids(w) for w in WORDS] == list(range(1, len(WORDS) + 1))  # Qwen's ids unchanged
    assert tok.convert_tokens_to_ids(["[PAD]", *SHOWO2_ADDED_TOKENS]) == list(range(len(WORDS) + 3, vocab))
    assert tok.pad_token == "[PAD]"
    assert min(tok.convert_tokens_to_ids(list(ADDED_TOKENS))) >= vocab  # IVLR's tokens come after Show-o2's
    assert model.config.image_size == GRID * P * 8 and model.n_img == GRID * GRID
    rows = model.backbone.get_input_embeddings().weight
    assert torch.equal(rows[tok.convert_tokens_to_ids("[IMG]")], rows[tok.convert_tokens_to_ids("<|vision_start|>")])
    assert torch.allclose(rows[tok.convert_tokens_to_ids("[MASK]")], state["showo.model.embed_tokens.weight"].mean(0))


def test_backbone_matches_qwen2_on_the_same_tensors(showo2):
    from transformers import Qwen2Config, Qwen2ForCausalLM

    model, state, vocab = showo2["model"], showo2["state"], showo2["vocab"]
    ref = Qwen2ForCausalLM(Qwen2Config(
        hidden_size=D, intermediate_size=FF, num_hidden_layers=LAYERS, num_attention_heads=HEADS,
        num_key_value_heads=KV, vocab_size=vocab, max_position_embeddings=512, tie_word_embeddings=False,
    )).eval()  # fmt: skip
    ref.load_state_dict({k.removeprefix("showo."): v for k, v in state.items() if k.startswith("showo.")})
    ids = torch.tensor([[1, 3, 4, 5, 2, 6]])
    with torch.no_grad():
        want = ref(input_ids=ids).logits[0, :, :vocab]
        row = model.new_row()
        row.text(ids[0].tolist(), predict=False)
        batch = collate([row], model.token_dim)
        got = model.lm_head(model.run(model.embed(batch), batch))[0, :, :vocab]
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


def _layer_norm(x, w, b):
    return F.layer_norm(x, (x.shape[-1],), w, b, eps=1e-6)


def _rms(x, w, eps):
    return w * (x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps))


def test_semantic_branch_matches_showo2_formula(showo2):
    """conv patches + positions → SigLIP layers (pre-LN, MHA, tanh-GELU MLP) → fused with the
    generation patches by RMSNorm → Linear → GELU → Linear."""
    model, s = showo2["model"], showo2["state"]
    latents = torch.randn(2, C, GRID * P, GRID * P, generator=torch.Generator().manual_seed(1))
    x = F.conv2d(latents, s["image_embedder_und.proj.weight"], s["image_embedder_und.proj.bias"], stride=P)
    x = x.flatten(2).transpose(1, 2) + s["position_embedding.weight"]
    for i in range(SL):
        a = f"und_trans.layers.{i}."
        lin = lambda t, n: F.linear(t, s[a + n + ".weight"], s[a + n + ".bias"])  # noqa: E731
        h = _layer_norm(x, s[a + "layer_norm1.weight"], s[a + "layer_norm1.bias"])
        q, k, v = (
            lin(h, f"self_attn.{n}").reshape(2, -1, SH, SW // SH).transpose(1, 2)
            for n in ("q_proj", "k_proj", "v_proj")
        )
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(SW // SH), -1) @ v
        x = x + lin(att.transpose(1, 2).reshape(2, -1, SW), "self_attn.out_proj")
        h = _layer_norm(x, s[a + "layer_norm2.weight"], s[a + "layer_norm2.bias"])
        x = x + lin(F.gelu(lin(h, "mlp.fc1"), approximate="tanh"), "mlp.fc2")
    gen = (
        F.conv2d(latents, s["image_embedder_gen.proj.weight"], s["image_embedder_gen.proj.bias"], stride=P)
        .flatten(2)
        .transpose(1, 2)
    )
    fused = _rms(torch.cat([x, gen], -1), s["fusion_proj.0.weight"], 1e-6)
    want = F.linear(
        F.gelu(F.linear(fused, s["fusion_proj.1.weight"], s["fusion_proj.1.bias"])),
        s["fusion_proj.3.weight"],
        s["fusion_proj.3.bias"],
    )
    with torch.no_grad():
        got = model.image_embedder(latents)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


def _llama3_inv_freq(dim, theta=500000.0, factor=32.0, low=1.0, high=4.0, original=8192):
    inv = 1.0 / theta ** (torch.arange(0, dim, 2).float() / dim)
    wavelen = 2 * math.pi / inv
    scaled = torch.where(wavelen > original / low, inv / factor, inv)
    smooth = (original / wavelen - low) / (high - low)
    medium = (wavelen >= original / high) & (wavelen <= original / low)
    return torch.where(medium, (1 - smooth) * scaled / factor + smooth * scaled, scaled)


def _rope(x, pos, inv):
    ang = pos[:, None].float() * inv[None]
    cos, sin = torch.cat([ang.cos()] * 2, -1), torch.cat([ang.sin()] * 2, -1)
    half = x.shape[-1] // 2
    return x * cos + torch.cat([-x[..., half:], x[..., :half]], -1) * sin


def test_flow_head_matches_showo2_formula(showo2):
    """diff_proj → adaLN blocks (modulated on the image block only; q/k RMSNorm; Llama-3 RoPE;
    GQA; SwiGLU) → final layer → Show-o2's unpatchify, against the model's head + token layout."""
    model, s = showo2["model"], showo2["state"]
    g = torch.Generator().manual_seed(2)
    n, before, after = GRID * GRID, 3, 2
    length = before + 1 + n + after
    hidden = torch.randn(1, length, D, generator=g)
    t = torch.tensor([0.37])
    freqs = torch.exp(-math.log(10000) * torch.arange(FREQ // 2).float() / (FREQ // 2))
    sinus = torch.cat([torch.cos(t[:, None] * freqs), torch.sin(t[:, None] * freqs)], -1)
    temb = F.linear(
        F.silu(F.linear(sinus, s["time_embed.mlp.0.weight"], s["time_embed.mlp.0.bias"])),
        s["time_embed.mlp.2.weight"],
        s["time_embed.mlp.2.bias"],
    )
    image = torch.zeros(length, dtype=torch.bool)
    image[before : before + 1 + n] = True  # the timestep token and the block are modulated
    pos, inv = torch.arange(length), _llama3_inv_freq(HD)
    x = F.linear(
        F.gelu(F.linear(hidden, s["diff_proj.0.weight"], s["diff_proj.0.bias"])),
        s["diff_proj.2.weight"],
        s["diff_proj.2.bias"],
    )

    def mod(name, k):
        m = F.linear(F.silu(temb), s[name + ".weight"], s[name + ".bias"]).chunk(k, -1)
        ident = [torch.zeros(HH), torch.zeros(HH), torch.ones(HH)] * 2
        return [torch.where(image[:, None], mi, ident[j]) for j, mi in enumerate(m)]

    for i in range(HL):
        a = f"diffusion_head_a.{i}."
        sh1, sc1, g1, sh2, sc2, g2 = mod(a + "adaLN_modulation.1", 6)
        h = _rms(x, s[a + "input_layernorm.weight"], 1e-5) * (1 + sc1) + sh1
        q = F.linear(h, s[a + "self_attn.q_proj.weight"]).reshape(length, HHEADS, HD).transpose(0, 1)
        k = F.linear(h, s[a + "self_attn.k_proj.weight"]).reshape(length, HKV, HD).transpose(0, 1)
        v = F.linear(h, s[a + "self_attn.v_proj.weight"]).reshape(length, HKV, HD).transpose(0, 1)
        q, k = (
            _rope(_rms(q, s[a + "self_attn.q_norm.weight"], 1e-6), pos, inv),
            _rope(_rms(k, s[a + "self_attn.k_norm.weight"], 1e-6), pos, inv),
        )
        k, v = k.repeat_interleave(HHEADS // HKV, 0), v.repeat_interleave(HHEADS // HKV, 0)
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(HD), -1) @ v  # full attention in this test
        x = x + g1 * F.linear(att.transpose(0, 1).reshape(1, length, -1), s[a + "self_attn.o_proj.weight"])
        h = _rms(x, s[a + "post_attention_layernorm.weight"], 1e-5) * (1 + sc2) + sh2
        x = x + g2 * F.linear(
            F.silu(F.linear(h, s[a + "mlp.gate_proj.weight"])) * F.linear(h, s[a + "mlp.up_proj.weight"]),
            s[a + "mlp.down_proj.weight"],
        )
    shift, scale = mod("diffusion_head_b.adaLN_modulation.1", 2)[:2]
    out = F.linear(
        _rms(x, s["diffusion_head_b.norm_final.weight"], 1e-6) * (1 + scale) + shift,
        s["diffusion_head_b.linear.weight"],
        s["diffusion_head_b.linear.bias"],
    )
    block = out[0, before + 1 : before + 1 + n]  # Show-o2's unpatchify: token k → raster latent pixels 4k … 4k+3
    want = block.reshape(GRID, GRID, P, P, C).reshape(GRID * P * GRID * P, C).T.reshape(C, GRID * P, GRID * P)

    kind = torch.full((1, length), 1)
    kind[0, before], kind[0, before + 1 : before + 1 + n] = 2, 3
    patch = torch.zeros(1, length, dtype=torch.long)
    patch[0, before + 1 : before + 1 + n] = torch.arange(n)
    with torch.no_grad():
        cond = model.time_embedder.condition(t)
        raw = model.flow_head(
            hidden, block_owners(kind, patch), cond, pos[None], torch.ones(1, length, length, dtype=torch.bool)
        )
        got = model.unpatchify(model.flow_head.to_tokens(raw[:, before + 1 : before + 1 + n]))[0]
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize(
    "change, named",
    [
        (lambda s: s.pop("und_trans.layers.1.mlp.fc2.bias"), "und_trans.layers.1.mlp.fc2.bias"),
        (
            lambda s: s.__setitem__("und_trans.layers.0.mlp.fc_1.weight", s.pop("und_trans.layers.0.mlp.fc1.weight")),
            "fc_1",
        ),
        (lambda s: s.__setitem__("fusion_proj.3.bias", torch.zeros(D + 1)), "fusion_proj.3.bias"),
        (lambda s: s.__setitem__("vision_tower.extra.weight", torch.zeros(3)), "vision_tower.extra.weight"),
    ],
    ids=["missing", "renamed", "misshaped", "unmapped"],
)
def test_bad_checkpoint_names_the_key(showo2, tmp_path, change, named):
    state = dict(showo2["state"])
    change(state)
    folder = _write_checkpoint(tmp_path / "bad", state)
    with pytest.raises(CheckpointError, match=named.replace(".", r"\.")):
        IVLRModel.from_showo2(folder, showo2["llm"], codec=showo2["codec"], semantic_heads=SH)


def test_missing_files_are_named(showo2, tmp_path):
    with pytest.raises(CheckpointError, match="no config.json"):
        IVLRModel.from_showo2(tmp_path, showo2["llm"], codec=showo2["codec"])
    (tmp_path / "config.json").write_text(json.dumps({"_class_name": "Showo2Qwen2_5"}))
    with pytest.raises(CheckpointError, match="holds no Show-o2 weights"):
        IVLRModel.from_showo2(tmp_path, showo2["llm"], codec=showo2["codec"])
    (tmp_path / "pytorch_model.bin").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        IVLRModel.from_showo2(tmp_path, showo2["llm"], codec=showo2["codec"])
    with pytest.raises(CheckpointError, match="Wan2.1 VAE"):
        IVLRModel.from_showo2(showo2["folder"], showo2["llm"])
    with pytest.raises(CheckpointError, match="pass llm=DIR.*not a local folder"):
        IVLRModel.from_showo2(showo2["folder"], codec=showo2["codec"])  # llm_model_path unset


def test_llm_folder_from_the_checkpoint_config(showo2, tmp_path):
    folder = _write_checkpoint(tmp_path / "ckpt", showo2["state"], llm_model_path=str(showo2["llm"]))
    model = IVLRModel.from_showo2(folder, codec=showo2["codec"], semantic_heads=SH)
    assert len(model.tokenizer) == len(showo2["model"].tokenizer)


# ---- the converted model in use ----------------------------------------------------------------
def _sample(seed=0):
    rng = np.random.default_rng(seed)
    img = lambda: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)  # noqa: E731
    return TraceSample(
        "pick up the red cube", img(), ["grasp it", "lift it"], [img(), img()], obs={"image": img()},
        state=rng.normal(size=8).astype(np.float32), actions=rng.normal(size=(8, 7)).astype(np.float32),
    )  # fmt: skip


def test_generation_velocity_equals_training_velocity(showo2):
    """Train as you infer: the velocity of a noisy keyframe in a training row equals the one the
    ODE sampler gets from the cached context (backbone and head caches), for the sequence head."""
    model, s = showo2["model"], _sample()
    ids = model.special
    tau = 0.4
    with torch.no_grad():
        obs0 = model.encode_images(np.asarray(s.obs0)[None])[0]
        k1 = model.encode_images(np.asarray(s.keyframes[0])[None])[0]
        x0 = torch.randn(k1.shape, generator=torch.Generator().manual_seed(3))
        row = model.new_row()
        row.text([ids.bos, *model.tokens(s.instruction)], predict=False)
        row.shared_image(obs0)
        row.text(model.tokens(s.captions[0]) + [ids.img], predict=True)
        row.noisy_image(x0, k1, tau)
        row.shared_image(k1)
        batch = collate([row], model.token_dim)
        hidden = model.run(model.embed(batch), batch)
        x_tau, t = (tau * k1 + (1 - tau) * x0)[None], torch.tensor([tau])
        trained = model.flow_head.velocity(hidden, batch, x_tau, t, model.time_embedder)[0]

        cache = model.new_cache(with_flow_head=True)
        ctx = model.new_row()
        ctx.text([ids.bos, *model.tokens(s.instruction)], predict=False)
        ctx.shared_image(obs0)
        ctx.text(model.tokens(s.captions[0]) + [ids.img], predict=False)
        model._run_row(ctx, cache)  # into both caches
        query = model.new_row(start=cache.get_seq_length())
        query.private_image(x_tau[0], tau, noisy=True)
        hidden, batch, past = model._forward_row(query, cache)
        sampled = model.flow_head.velocity(hidden, batch, x_tau, t, model.time_embedder, past, cache.head)[0]
    torch.testing.assert_close(sampled, trained, rtol=1e-4, atol=1e-5)
    assert float(trained.abs().mean()) > 1e-3  # the comparison is not between two zeros


def test_converted_model_trains_saves_and_acts(showo2, tmp_path):
    """Losses and gradients flow through every Show-o2 part; the folder reloads equal; cached
    action decoding equals the full-context pass; a trace is generated with the sequence head."""
    model, s = showo2["model"], _sample(1)
    model.train()
    losses = model.compute_losses([s], generator=torch.Generator().manual_seed(0))
    losses["total"].backward()
    for part in ("image_embedder", "time_embedder", "flow_head"):
        grads = [p.grad for p in getattr(model, part).parameters()]
        assert all(g is not None for g in grads) and any(float(g.abs().sum()) > 0 for g in grads), part
    model.zero_grad(set_to_none=True)
    model.eval()
    folder = model.save_pretrained(tmp_path / "converted")
    again = IVLRModel.from_pretrained(folder)
    ctx = Context(s.instruction, s.obs0, s.captions, s.keyframes, obs=s.obs, state=s.state)
    cached = again.decode_actions(again.build_prefix(ctx), s.obs, s.state)
    np.testing.assert_allclose(cached, again.decode_actions_uncached(ctx), atol=1e-4)
    np.testing.assert_allclose(cached, model.decode_actions_uncached(ctx), atol=1e-4)
    trace, cache = again.generate_trace(s.instruction, s.obs0, generator=torch.Generator().manual_seed(0))
    assert 1 <= len(trace) <= 2 and trace.stages[0].keyframe.shape == (64, 64, 3) and cache.head is None


def test_cli_converts_with_a_vae_folder(showo2, tmp_path):
    from ivlr_gym.cli import main

    vae = tmp_path / "vae"
    showo2["codec"].vae.save_pretrained(vae)
    out = tmp_path / "ivlr"
    assert (
        main(
            [
                "convert",
                "showo2",
                str(showo2["folder"]),
                str(out),
                "--llm",
                str(showo2["llm"]),
                "--vae",
                str(vae),
                "--semantic-heads",
                str(SH),
            ]
        )
        == 0
    )
    loaded = IVLRModel.from_pretrained(out)
    assert loaded.config.image_embedder == "dual_path" and loaded.config.flow_head_type == "sequence"
