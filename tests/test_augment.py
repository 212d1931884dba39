"""Trace augmentation and the masking the stress tests reuse: stage order kept, rates hit,
identity when off; the latent shift is a shift."""

import numpy as np
import pytest
import torch

from ivlr_gym.model.config import preset
from ivlr_gym.model.ivlr import IVLRModel
from ivlr_gym.model.sequence import KIND_ACT, KIND_TEXT
from ivlr_gym.model.tokenizer import MASK_TOKEN, build_word_tokenizer
from ivlr_gym.trace import Stage, Trace
from ivlr_gym.training.augment import (
    AugmentConfig,
    choose,
    mask_keyframes,
    mask_tokens,
    mask_trace,
    perturb_latents,
    shift_latent_tokens,
)
from ivlr_gym.training.config import DataConfig
from ivlr_gym.training.data import Episode, RowDataset


def test_bernoulli_and_exact_rates():
    rng = np.random.default_rng(0)
    flags = np.concatenate([choose(50, 0.3, rng) for _ in range(400)])
    assert flags.mean() == pytest.approx(0.3, abs=0.01)
    assert choose(20, 0.3, rng, exact=True).sum() == 6 and choose(7, 0.0, rng).sum() == 0
    with pytest.raises(ValueError, match="mask rate"):
        choose(3, 1.5, rng)


def test_masking_keeps_order_and_counts():
    rng = np.random.default_rng(1)
    stages = [list(range(10 * i, 10 * i + n)) for i, n in enumerate((3, 5, 4))]
    masked = mask_tokens(stages, 0.5, rng, -1, exact=True)
    assert [len(s) for s in masked] == [3, 5, 4]
    assert sum(t == -1 for s in masked for t in s) == 6
    for orig, new in zip(stages, masked):  # every kept token is where it was
        assert all(n in (-1, o) for o, n in zip(orig, new))
    keep = mask_keyframes([True, False, True, True], 1 / 3, rng, exact=True)
    assert keep[1] is False and sum(keep) == 2
    assert mask_tokens(stages, 0.0, rng, -1) == stages and mask_keyframes([True, True], 0.0, rng) == [True, True]


def test_mask_trace_for_the_stress_test():
    kf = np.zeros((8, 8, 3), np.uint8)
    trace = Trace([Stage("grasp the red cube", kf), Stage("lift the red cube", kf), Stage("place it on green", kf)])
    out = mask_trace(trace, 0.3, 1 / 3, np.random.default_rng(0))
    words = [w for s in out.stages for w in s.caption.split()]
    assert len(out) == 3 and len(words) == 12 and words.count(MASK_TOKEN) == round(0.3 * 12)
    assert sum(s.keyframe is None for s in out.stages) == 1
    for a, b in zip(trace.stages, out.stages):  # stage order: unmasked words stay in place
        assert all(w in (MASK_TOKEN, v) for v, w in zip(a.caption.split(), b.caption.split()))
    tok = build_word_tokenizer(["grasp the red cube"])
    assert tok(f"grasp {MASK_TOKEN} red", add_special_tokens=False).input_ids[1] == tok.convert_tokens_to_ids(
        MASK_TOKEN
    )


def test_latent_shift_moves_the_latent_and_is_off_at_zero():
    torch.manual_seed(0)
    model = IVLRModel(preset("tiny"), build_word_tokenizer(["a"]))
    latent = torch.randn(1, 4, 16, 16)
    tokens = model.patchify(latent)[0].numpy()
    rng = np.random.default_rng(3)
    assert shift_latent_tokens(tokens, model.grid, 4, 0, rng) is tokens
    seen = set()
    for _ in range(30):
        seed = int(rng.integers(1 << 30))
        dy, dx = np.random.default_rng(seed).integers(0, 3, size=2)
        out = shift_latent_tokens(tokens, model.grid, 4, 1, np.random.default_rng(seed))
        back = model.unpatchify(torch.from_numpy(out)[None])[0].numpy()
        padded = np.pad(latent[0].numpy(), ((0, 0), (1, 1), (1, 1)), mode="edge")
        np.testing.assert_allclose(back, padded[:, dy : dy + 16, dx : dx + 16], atol=1e-6)
        seen.add((int(dy), int(dx)))
    assert len(seen) == 9
    noisy = perturb_latents(tokens, 0.5, np.random.default_rng(0))
    assert 0 < np.abs(noisy - tokens).std() < 0.5


class _Cache:
    def __init__(self, n_img, dim):
        self.tokens = np.random.default_rng(0).normal(size=(40, n_img, dim)).astype(np.float16)

    def frame(self, demo_id, t):
        return self.tokens[t]


def _dataset(aug: AugmentConfig, reasoning: float = 0.0, **data):
    texts = ["stack the cube", "grasp the red cube", "lift the red cube", "place the red cube"]
    model = IVLRModel(preset("tiny", observation_keys=("image",)), build_word_tokenizer(texts))
    ep = Episode("d0", texts[0], np.zeros((30, 7), np.float32), np.zeros((31, 8), np.float32), "upright",
                 captions=texts[1:], keyframes=[10, 20, 30])  # fmt: skip
    cache = _Cache(model.n_img, model.token_dim)
    cfg = DataConfig(demos="unused.hdf5", reasoning_fraction=reasoning, **data)
    return model, RowDataset(model, [ep] * 200, {"image": cache}, cfg, aug, seed=0)


def test_row_augmentation_rates_and_identity_when_off():
    model, data = _dataset(AugmentConfig(mask_prob=0.5, text_mask_rate=0.3, keyframe_mask_rate=0.3))
    ids = model.special
    masked_tokens = total_tokens = dropped = keyframes = 0
    for i in range(len(data)):
        plan = data.plan(i)
        masked_tokens += sum(t == ids.mask for s in plan.stages for t in s.caption_ids)
        total_tokens += sum(len(s.caption_ids) for s in plan.stages)
        dropped += sum(s.keyframe is None for s in plan.stages)
        keyframes += len(plan.stages)
        cols = data.row(plan).columns()
        text = cols["token"][cols["kind"] == KIND_TEXT].tolist()
        assert text.count(ids.eoc) + text.count(ids.img) == 3  # three stages, in place, always
    assert masked_tokens / total_tokens == pytest.approx(0.5 * 0.3, abs=0.03)
    assert dropped / keyframes == pytest.approx(0.5 * 0.3, abs=0.03)
    off = AugmentConfig(trace_noise=False, context_mask=False, obs_shift=0)
    model, data = _dataset(off)
    for i in range(0, len(data), 17):
        plan = data.plan(i)
        assert [list(s.caption_ids) for s in plan.stages] == data.caption_ids[0]
        for s, k in zip(plan.stages, (10, 20, 30)):
            np.testing.assert_array_equal(s.keyframe, data.latents["image"].frame("d0", k))
        assert plan.shifts is None


@pytest.mark.parametrize("hold", [False, True])
def test_chunks_past_the_demo_end_repeat_its_last_action_and_count_only_when_held(hold):
    model, data = _dataset(AugmentConfig(obs_shift=0), hold_last_action=hold)
    ep = data.episodes[0]
    ep.actions[-1, 6] = -1.0  # the release: the demo's last action
    plan = data.plan(0)
    plan.steps[0] = len(ep.actions) - 3  # a chunk of K = 8 that starts 3 steps before the end
    row = data.row(plan, queries=[0])
    target, pad = row.actions[0], row.action_pad[0]
    np.testing.assert_array_equal(target[2:, 6], -1.0)  # the last action, repeated
    assert pad.tolist() == ([False] * 8 if hold else [False] * 3 + [True] * 5)


def test_prefix_shift_moves_o0_and_the_keyframes_of_context_rows_only():
    shifted = AugmentConfig(trace_noise=False, context_mask=False, obs_shift=1, prefix_shift=True)
    plain = AugmentConfig(trace_noise=False, context_mask=False, obs_shift=1)
    model, on = _dataset(shifted, reasoning=0.5)
    _, off = _dataset(plain, reasoning=0.5)
    clean = [on.latents["image"].frame("d0", k) for k in (10, 20, 30)]
    obs0 = on.latents["image"].frame("d0", 0)
    moved = kept = 0
    for i in range(0, len(on), 7):
        a, b = on.plan(i), off.plan(i)
        assert (a.reasoning, a.steps, a.shifts) == (b.reasoning, b.steps, b.shifts)  # drawn after all else
        assert b.obs0_shift is None and all(np.array_equal(s.keyframe, c) for s, c in zip(b.stages, clean))
        if a.reasoning:  # the planner's condition and targets stay exact
            assert a.obs0_shift is None
            assert all(np.array_equal(s.keyframe, c) for s, c in zip(a.stages, clean))
            continue
        for s, c in zip(a.stages, clean):  # a shift of the clean keyframe, or (dy, dx) = 0
            assert s.keyframe.shape == c.shape and np.isin(s.keyframe, c.astype(np.float32)).all()
            moved += not np.array_equal(s.keyframe, c)
            kept += 1
        row, twin = on.row(a), off.row(b)  # images: o_0, the keyframes, then the live frames
        expect = shift_latent_tokens(obs0, model.grid, model.config.patch_size, 1, np.random.default_rng(a.obs0_shift))
        np.testing.assert_array_equal(row.images[0], expect)
        np.testing.assert_array_equal(twin.images[0], obs0)
        for x, y in zip(row.images[4:], twin.images[4:]):  # the live frames: the same shifts as without the switch
            np.testing.assert_array_equal(x, y)
        moved += not np.array_equal(row.images[0], obs0)
        kept += 1
    assert kept and moved / kept == pytest.approx(8 / 9, abs=0.1)  # 8 of the 9 (dy, dx) move an image


@pytest.mark.parametrize("reasoning_actions", [True, False])
def test_reasoning_rows_carry_action_queries_only_when_asked(reasoning_actions):
    _, data = _dataset(AugmentConfig(), reasoning=0.5, reasoning_actions=reasoning_actions)
    seen = {True: 0, False: 0}
    for i in range(0, len(data), 5):
        plan = data.plan(i)
        row = data.row(plan)
        acts = int((row.columns()["kind"] == KIND_ACT).sum())
        expect = len(plan.steps) if reasoning_actions or not plan.reasoning else 0
        assert acts == expect == len(row.actions) and plan.steps  # the plan still draws its steps
        seen[plan.reasoning] += 1
    assert seen[True] and seen[False]
    batch = data.collate([data[i] for i in range(8)])
    assert batch.actions is None or batch.actions.shape[0] == sum(len(data.row(data.plan(i)).actions) for i in range(8))
