"""scripts/gpu_check.sh on this CPU (``--device cpu --preset tiny``): every part runs and the
JSON it writes holds the figures the GPU run will fill in, so the CUDA check cannot rot."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("environment", "train_tiny", "decode_shipped", "inference", "train_step")


def test_gpu_check_script_on_cpu_writes_valid_json(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHON=sys.executable)
    proc = subprocess.run(
        ["bash", "scripts/gpu_check.sh", "--device", "cpu", "--preset", "tiny", "--out", str(tmp_path)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-3000:], report.get("errors"))
    assert report["device"] == "cpu" and report["preset"] == "tiny" and report["errors"] == []
    parts = report["parts"]
    assert set(PARTS) <= set(parts)
    assert all("error" not in parts[p] and parts[p]["seconds"] >= 0 for p in PARTS)

    train = parts["train_tiny"]
    assert train["fp32_equal"] and set(train["fp32_losses_device"]) == {"text", "flow", "action", "total"}
    for precision in ("fp32", "bf16_autocast"):  # bf16 autocast runs on the CPU too
        assert train[precision]["finite"] and train[precision]["decreasing"], train[precision]

    shipped = parts["decode_shipped"]
    assert {"full", "no_trace", "text_only", "vision_only"} <= set(shipped) and shipped["ok"]
    assert all(shipped[v]["max_abs_action_diff"] <= shipped["atol"] for v in ("full", "no_trace"))

    inference = parts["inference"]
    for key in (
        "trace_s",
        "stages",
        "keyframe_s_each",
        "token_ms_each",
        "decode_ms",
        "actions_per_s",
        "first_action_s",
        "trace_vs_paper",
        "actions_vs_paper",
        "process_max_rss_gib",
    ):
        assert key in inference, key
    assert inference["actions_per_s"] > 0 and inference["keyframes"] <= inference["max_stages"]

    step = parts["train_step"]
    assert step["returncode"] == 0 and step["finite"] and not step["fsdp"]
    assert step["checkpointed_layers"] == 2  # the tiny backbone's two decoder layers
    assert step["losses"]["total"] > 0 and step["step_s"] > 0


def test_cast_model_keeps_the_normalisation_statistics_in_float32():
    import torch

    from ivlr_gym.gpu_check import NORMALISATION, build_model, cast_model

    model = cast_model(build_model("tiny", "cpu"), torch.bfloat16)
    buffers = dict(model.named_buffers())
    assert all(buffers[n].dtype == torch.float32 for n in NORMALISATION)
    assert model.action_head[0].weight.dtype == torch.bfloat16
