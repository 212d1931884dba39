"""VLMCaptioner on tiny randomly initialised VLMs saved locally (nothing is downloaded).

The shared fixture is a tiny LLaVA (CLIP vision tower + Llama text model) because its
processor loads without torchvision; a Qwen2.5-VL twin runs where torchvision is installed
(Qwen-VL processors need it for their video processor). Random weights answer garbage, which
is what the filters must reject; a scripted answer shows well-formed JSON is kept.
"""

from __future__ import annotations

import json
import logging
import time

import numpy as np
import pytest

from ivlr_gym.cli import main
from ivlr_gym.data.annotate.captioners import make_captioner
from ivlr_gym.data.annotate.filters import INVALID_JSON, apply_filters
from ivlr_gym.data.annotate.pseudotrace import TraceBuildReport, build_traces, read_trace_lines
from ivlr_gym.data.annotate.vlm_captioner import (
    VLMCaptioner,
    VLMCaptionerConfig,
    build_prompt,
    sample_frames,
)
from ivlr_gym.data.io.demo import Demo, write_demos
from ivlr_gym.errors import IVLRError, MissingModelError
from ivlr_gym.trace import RECORD_FIELDS

INSTRUCTION = "pick up the red cube and stack it on top of the green cube"
SEGMENTS = [(0, 9), (10, 19), (20, 29)]
CORPUS = [INSTRUCTION, '{"stage_id": 0, "caption": "grasp the red cube", "objects": ["red cube"]}']


def _tokenizer(special: list[str], eos: str, pad: str):
    """A byte-level BPE trained on two sentences, wrapped for transformers."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=400, special_tokens=special, initial_alphabet=pre_tokenizers.ByteLevel.alphabet()
    )
    tok.train_from_iterator(CORPUS * 3, trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tok, eos_token=eos, pad_token=pad)


def _template(image: str, start: str, end: str, after_role: str = "") -> str:
    """A chat template that puts ``image`` where the message has an image."""
    return (
        "{% for m in messages %}" + start + "{{ m['role'] }}" + after_role + "\n"
        "{% if m['content'] is string %}{{ m['content'] }}{% else %}{% for c in m['content'] %}"
        "{% if c['type'] == 'image' %}" + image + "{% elif c['type'] == 'text' %}{{ c['text'] }}"
        "{% endif %}{% endfor %}{% endif %}" + end + "\n{% endfor %}"
        "{% if add_generation_prompt %}" + start + "assistant" + after_role + "\n{% endif %}"
    )


def _save_random(model_cls, config, processor, folder, eos: int, pad: int) -> None:
    """Seeded random weights, generation ids set, model and processor saved side by side."""
    import torch

    torch.manual_seed(0)
    model = model_cls(config)
    model.generation_config.eos_token_id = eos
    model.generation_config.pad_token_id = pad
    model.save_pretrained(folder)
    processor.save_pretrained(folder)


def build_tiny_llava(folder) -> None:
    from transformers import (
        CLIPVisionConfig,
        LlamaConfig,
        LlavaConfig,
        LlavaForConditionalGeneration,
        LlavaProcessor,
    )  # fmt: skip
    from transformers.models.clip.image_processing_pil_clip import CLIPImageProcessorPil

    tok = _tokenizer(["<pad>", "<eos>", "<image>"], eos="<eos>", pad="<pad>")
    ids = {t: tok.convert_tokens_to_ids(t) for t in ("<pad>", "<eos>", "<image>")}
    processor = LlavaProcessor(
        image_processor=CLIPImageProcessorPil(size={"shortest_edge": 28}, crop_size={"height": 28, "width": 28}),
        tokenizer=tok, patch_size=14, vision_feature_select_strategy="default", num_additional_image_tokens=1,
        chat_template=_template("<image>", "<|", "<eos>", after_role="|>"),
    )  # fmt: skip
    config = LlavaConfig(
        vision_config=CLIPVisionConfig(
            hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
            image_size=28, patch_size=14, projection_dim=32,
        ),
        text_config=LlamaConfig(
            vocab_size=len(tok), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
            num_attention_heads=2, num_key_value_heads=1, bos_token_id=ids["<eos>"],
            eos_token_id=ids["<eos>"], pad_token_id=ids["<pad>"],
        ),
        image_token_id=ids["<image>"], vision_feature_select_strategy="default", vision_feature_layer=-1,
    )  # fmt: skip
    _save_random(LlavaForConditionalGeneration, config, processor, folder, ids["<eos>"], ids["<pad>"])


def build_tiny_qwen2_5_vl(folder) -> None:
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration, Qwen2_5_VLProcessor
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil
    from transformers.models.qwen2_vl.video_processing_qwen2_vl import Qwen2VLVideoProcessor

    special = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
               "<|image_pad|>", "<|video_pad|>"]  # fmt: skip
    tok = _tokenizer(special, eos="<|im_end|>", pad="<|endoftext|>")
    ids = {t: tok.convert_tokens_to_ids(t) for t in special}
    processor = Qwen2_5_VLProcessor(
        image_processor=Qwen2VLImageProcessorPil(min_pixels=28 * 28, max_pixels=56 * 56),
        tokenizer=tok, video_processor=Qwen2VLVideoProcessor(),
        chat_template=_template("<|vision_start|><|image_pad|><|vision_end|>", "<|im_start|>", "<|im_end|>"),
    )  # fmt: skip
    config = Qwen2_5_VLConfig(
        text_config=dict(
            vocab_size=len(tok), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
            num_attention_heads=2, num_key_value_heads=1, bos_token_id=ids["<|endoftext|>"],
            eos_token_id=ids["<|im_end|>"], pad_token_id=ids["<|endoftext|>"],
            rope_parameters={"rope_type": "default", "mrope_section": [2, 3, 3], "rope_theta": 10000.0},
        ),
        vision_config=dict(
            depth=1, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=32,
            fullatt_block_indexes=[0], window_size=28,
        ),
        image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"],
    )  # fmt: skip
    _save_random(Qwen2_5_VLForConditionalGeneration, config, processor, folder, ids["<|im_end|>"], ids["<|endoftext|>"])


@pytest.fixture(scope="module")
def tiny_vlm(tmp_path_factory):
    folder = tmp_path_factory.mktemp("models") / "tiny-llava"
    t0 = time.perf_counter()
    build_tiny_llava(folder)
    assert time.perf_counter() - t0 < 20
    assert sum(p.stat().st_size for p in folder.iterdir()) < 5e6
    return folder


def stack_demo(demo_id: str = "demo_0", length: int = 30, privileged: bool = True) -> Demo:
    """Three colour phases of random noise (so UVD has stages) and the StackCube cubes' poses."""
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 40, (length, 32, 32, 3)).astype(np.uint8)
    for phase, colour in enumerate([(200, 30, 30), (30, 200, 30), (30, 30, 200)]):
        frames[phase * length // 3 : (phase + 1) * length // 3] += np.array(colour, np.uint8)
    priv = {}
    if privileged:
        priv = {
            "tcp_pos": np.linspace([0.1, 0.0, 0.2], [0.0, 0.0, 0.1], length),
            "objects/cubeA/pos": np.repeat([[0.1, 0.0, 0.02]], length, 0),
            "objects/cubeB/pos": np.repeat([[-0.05, 0.05, 0.02]], length, 0),
        }
    return Demo(
        demo_id, np.zeros((length, 7)), obs={"agentview_rgb": frames}, instruction=INSTRUCTION,
        env_id="IVLR-ManiSkill-StackCube-v0", privileged=priv,
    )  # fmt: skip


# ---- prompt and frame choice (no model) ---------------------------------------------------
def test_prompt_asks_for_the_six_fields_only():
    prompt = build_prompt(INSTRUCTION, 2, 57, [40, 46, 51, 57], num_stages=4, scene_objects=["red cube"])
    assert INSTRUCTION in prompt and "robotics video annotator" in prompt
    assert "stage 2 of 4" in prompt and "frames 40, 46, 51, 57" in prompt and "frame 57" in prompt
    assert "ONLY one valid JSON object" in prompt and "red cube" in prompt
    assert "do not guess unseen" in prompt
    skeleton = json.loads(prompt.splitlines()[-1])
    assert list(skeleton) == list(RECORD_FIELDS)
    assert skeleton["stage_id"] == 2 and skeleton["keyframe_index"] == 57
    assert all(field in prompt for field in RECORD_FIELDS)
    assert "Objects in the scene" not in build_prompt(INSTRUCTION, 0, 9, [9])


def test_frames_are_spread_and_end_on_the_keyframe():
    assert sample_frames(10, 40, 4) == [10, 20, 30, 40]
    assert sample_frames(5, 6, 4) == [5, 6]
    assert sample_frames(0, 99, 1) == [99]
    assert sample_frames(3, 3, 4) == [3]
    with pytest.raises(ValueError):
        sample_frames(5, 4, 2)
    with pytest.raises(ValueError, match="frames_per_segment"):
        VLMCaptionerConfig("x", frames_per_segment=0)


# ---- model folder errors ------------------------------------------------------------------
def test_missing_or_empty_model_dir_says_how_to_fetch(tmp_path):
    missing = tmp_path / "Qwen2.5-VL-7B-Instruct"
    with pytest.raises(MissingModelError, match="does not exist") as info:
        VLMCaptioner(missing)
    assert isinstance(info.value, IVLRError) and isinstance(info.value, FileNotFoundError)
    assert str(missing) in str(info.value) and "huggingface-cli download" in str(info.value)
    missing.mkdir()
    (missing / "README.md").write_text("weights go here")
    with pytest.raises(MissingModelError, match="holds no model.*README.md"):
        make_captioner(f"vlm:{missing}")
    with pytest.raises(ValueError, match="needs a local model folder"):
        make_captioner("vlm")


# ---- the tiny model -----------------------------------------------------------------------
def test_raw_answers_are_deterministic_and_garbage_is_rejected(tiny_vlm, caplog):
    cap = make_captioner("vlm", model_path=str(tiny_vlm), max_new_tokens=12, frames_per_segment=3)
    assert cap.name == "vlm:tiny-llava"
    demo = stack_demo()
    assert cap.scene_objects(demo) == ["red cube", "green cube"]
    raw = cap.caption(demo, SEGMENTS, demo.frames())
    assert len(raw) == len(SEGMENTS) and all(isinstance(r, str) for r in raw)
    assert cap.caption(demo, SEGMENTS, demo.frames()) == raw
    with caplog.at_level(logging.INFO, logger="ivlr_gym.data.annotate.filters"):
        kept, report = apply_filters(raw, cap.scene_objects(demo), INSTRUCTION)
    assert kept == [] and report.counts[INVALID_JSON] == len(SEGMENTS)
    assert "invalid_json" in caplog.text


def test_well_formed_answer_is_kept(tiny_vlm, monkeypatch):
    cap = VLMCaptioner(VLMCaptionerConfig(tiny_vlm, frames_per_segment=2))
    answers = {
        0: ("grasp the red cube", ["red cube"], "close", ""),
        1: ("place the red cube on top of the green cube", ["red cube", "green cube"], "open",
            "red cube on top of green cube"),
        2: ("place the red cube on top of the green cube", ["red cube", "green cube"], "open",
            "red cube on top of green cube"),
    }  # fmt: skip
    seen = []

    def scripted(frames, frame_indices, prompt):
        seen.append((list(frame_indices), len(frames)))
        record = json.loads(prompt.splitlines()[-1])
        caption, objects, action, relation = answers[record["stage_id"]]
        record.update(caption=caption, objects=objects, gripper_action=action, spatial_relation=relation)
        text = json.dumps(record)
        return f"```json\n{text}\n```" if record["stage_id"] == 1 else text

    monkeypatch.setattr(cap, "generate", scripted)
    demo = stack_demo()
    raw = cap.caption(demo, SEGMENTS)
    assert seen == [([0, 9], 2), ([10, 19], 2), ([20, 29], 2)]
    kept, report = apply_filters(raw, cap.scene_objects(demo), INSTRUCTION)
    assert [r["caption"] for r in kept] == [answers[0][0], answers[2][0]], report.details
    assert [r["keyframe_index"] for r in kept] == [9, 29]
    assert report.counts == {"duplicate_adjacent": 1}
    assert cap.model is None  # the scripted answers never loaded the model


def test_scene_objects_from_metadata_or_unknown(tiny_vlm):
    cap = VLMCaptioner(tiny_vlm)
    bare = stack_demo(privileged=False)
    assert cap.scene_objects(bare) is None
    bare.metadata["scene_objects"] = ["alphabet_soup_1", "basket_1"]
    assert cap.scene_objects(bare) == ["alphabet_soup_1", "basket_1"]


def test_build_traces_with_the_vlm(tiny_vlm, tmp_path):
    h5 = tmp_path / "demos.hdf5"
    write_demos(h5, [stack_demo("demo_0"), stack_demo("demo_1", length=24)])
    out = tmp_path / "traces.jsonl"
    cap = make_captioner(f"vlm:{tiny_vlm}", max_new_tokens=12)
    report = build_traces(h5, out, captioner=cap, min_interval=6)
    assert report.demos == 2 and report.stages_kept == 0
    assert report.rejections == {INVALID_JSON: report.stages_raw}
    lines = read_trace_lines(out)
    assert [line["demo_id"] for line in lines] == ["demo_0", "demo_1"]
    for line in lines:
        assert line["annotator"] == "vlm:tiny-llava"
        assert len(line["raw"]) == line["filter"]["total"] >= 2
        assert line["filter"]["counts"] == {INVALID_JSON: line["filter"]["total"]}
        assert line["stages"] == [] and len(line["filter"]["details"]) == line["filter"]["total"]
    with pytest.raises(ValueError, match="goes with captioner 'vlm'"):
        build_traces(h5, out, captioner="privileged", vlm_path=tiny_vlm)


def test_cli_passes_the_vlm_folder(tiny_vlm, tmp_path, monkeypatch):
    import ivlr_gym.data.annotate.pseudotrace as pseudotrace

    calls = []
    monkeypatch.setattr(pseudotrace, "build_traces", lambda *a, **kw: calls.append((a, kw)) or TraceBuildReport("x"))
    assert main(["traces", "build", "d.hdf5", "--captioner", "vlm", "--vlm-path", str(tiny_vlm)]) == 0
    assert main(["annotate", "d.hdf5"]) == 0
    assert calls[0][1]["captioner"] == "vlm" and calls[0][1]["vlm_path"] == str(tiny_vlm)
    assert calls[1][1]["captioner"] is None and calls[1][1]["vlm_path"] is None


def test_tiny_qwen2_5_vl(tmp_path):
    pytest.importorskip("torchvision", reason="Qwen-VL processors need torchvision")
    folder = tmp_path / "tiny-qwen2.5-vl"
    build_tiny_qwen2_5_vl(folder)
    cap = VLMCaptioner(folder, max_new_tokens=8, frames_per_segment=2)
    demo = stack_demo()
    raw = cap.caption(demo, SEGMENTS[:2])
    assert len(raw) == 2 and all(isinstance(r, str) for r in raw)
    assert cap.caption(demo, SEGMENTS[:2]) == raw
    kept, report = apply_filters(raw, cap.scene_objects(demo), INSTRUCTION)
    assert report.total == 2
