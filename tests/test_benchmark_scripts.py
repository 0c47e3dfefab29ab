"""The committed benchmark scripts that report the step-cost and inference-speed figures run and record what they claim."""

import importlib.util
import json
import subprocess
import sys

import pytest
from helpers import ROOT, SMALL, SUBPROCESS_ENV, make_tiny_dataset


def load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bench_policy_times_viper_and_act_side_by_side(tmp_path, monkeypatch):
    """One run, both policies, the same image, batch and device; the batch override applies to both."""
    bench_policy = load("bench_policy")
    viper = {k: v for k, v in SMALL.items() if k != "dropout"}
    act = dict(dim_model=32, n_heads=4, dim_feedforward=64, n_encoder_layers=1, n_decoder_layers=1,
               chunk_size=10, n_action_steps=10)
    monkeypatch.setitem(bench_policy.PRESETS, "tiny", ((32, 48), 2, viper, act))
    out = tmp_path / "policy.json"
    monkeypatch.setattr(sys, "argv", ["bench_policy.py", "--presets", "tiny", "--batch", "3", "--train-repeats", "1",
                                      "--infer-steps", "2", "--out", str(out)])
    bench_policy.main()
    result = json.loads(out.read_text())
    assert result["device"] == "cpu" and result["card"] is None
    rows = {row["policy"]: row for row in result["rows"]}
    assert set(rows) == {"viper", "act"}
    for row in rows.values():
        assert row["preset"] == "tiny" and row["batch"] == 3 and row["image"] == [32, 48] and row["device"] == "cpu"
        assert row["train_step_s"] > 0 and row["params_M"] > 0
    assert rows["viper"]["ms_per_action"] > 0 and rows["viper"]["ms_per_action_no_feature_cache"] > 0
    assert rows["viper"]["mu"] == 1
    assert rows["act"]["ms_per_query"] > 0 and rows["act"]["n_action_steps"] == 10


@pytest.mark.slow  # runs the script's command line
def test_bench_policy_refuses_cuda_without_a_card_and_a_bad_batch(tmp_path):
    """Hidden cards (CUDA_VISIBLE_DEVICES=""): a clear error before any model is built, no result
    file; a batch of 0 is refused the same way."""
    cmd = [sys.executable, ROOT / "benchmarks" / "bench_policy.py", "--device", "cuda", "--presets", "paper",
           "--out", tmp_path / "x.json"]
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, cwd=ROOT, timeout=300,
                          env={**SUBPROCESS_ENV, "CUDA_VISIBLE_DEVICES": ""})
    assert proc.returncode == 2 and "--device cuda: no CUDA device" in proc.stderr
    assert not (tmp_path / "x.json").exists()
    proc = subprocess.run([*map(str, cmd[:2]), "--batch", "0", "--out", str(tmp_path / "x.json")], capture_output=True,
                          text=True, cwd=ROOT, timeout=300, env=SUBPROCESS_ENV)
    assert proc.returncode == 2 and "--batch must be a positive integer, got 0" in proc.stderr


def test_pooled_paper_preset_is_the_paper_preset_with_pooled_tokens():
    """`viper_paper_pool2.json` is the documented token-pooling deviation and nothing else, and the
    benchmark's `paper-pool2` row times the same change."""
    paper = json.loads((ROOT / "configs" / "viper_paper.json").read_text())
    pooled = json.loads((ROOT / "configs" / "viper_paper_pool2.json").read_text())
    assert "image_token_pool" not in paper["policy"]
    assert pooled["policy"].pop("image_token_pool") == 2
    assert pooled == paper
    presets = load("bench_policy").PRESETS
    assert presets["paper-pool2"][2] == {"image_token_pool": 2} and presets["paper"][2] == {}
    assert presets["paper-pool2"][:2] == presets["paper"][:2] and presets["paper-pool2"][3] == presets["paper"][3]


@pytest.mark.slow  # runs the script's command line
def test_gpu_paper_preset_exits_clearly_without_a_card(tmp_path):
    """No card: exit code 3 and a message, nothing recorded or trained; an unknown preset is refused first."""
    script = ROOT / "benchmarks" / "gpu_paper_preset.py"
    env = {**SUBPROCESS_ENV, "CUDA_VISIBLE_DEVICES": ""}
    out = tmp_path / "gpu"
    proc = subprocess.run([sys.executable, str(script), "--out", str(out), "--config", "viper_paper_pool2.json"],
                          capture_output=True, text=True, cwd=ROOT, timeout=300, env=env)
    assert proc.returncode == 3 and "no CUDA device" in proc.stderr
    assert not out.exists()
    proc = subprocess.run([sys.executable, str(script), "--out", str(out), "--config", "viper_cpu_state.json"],
                          capture_output=True, text=True, cwd=ROOT, timeout=300, env=env)
    assert proc.returncode == 2 and "viper_cpu_state.json" in proc.stderr


def test_bench_demo_train_measures_the_data_share_against_the_uncontended_update():
    """LeRobot's data_s cannot see workers that slow the step beside it: the share is the part of
    a step with workers that the update without workers does not spend; without workers, data_s
    is the whole data cost."""
    summarise = load("bench_demo_train").summarise
    runs = [{"num_workers": 0, "updt_s": 1.5, "data_s": 0.03, "step_s": 1.53, "wall_s": 100},
            {"num_workers": 2, "updt_s": 1.64, "data_s": 0.01, "step_s": 1.65, "wall_s": 110}]
    rows = summarise(runs)
    assert rows["workers0"]["data_share_pct"] == round(100 * (1 - 1.5 / 1.53), 1)
    assert rows["workers0"]["data_s_share_pct"] == round(100 * 0.03 / 1.53, 1)
    assert rows["workers2"]["data_share_pct"] == round(100 * (1 - 1.5 / 1.65), 1) == 9.1
    assert "data_share_pct" not in summarise(runs[1:])["workers2"]  # no run without workers to measure against


@pytest.mark.parametrize("script, args, message", [
    ("bench_demo_train", ["--data", "nowhere"], "not a LeRobotDataset root"),
    ("bench_camera_step", ["--data", "nowhere"], "not a LeRobotDataset root"),
])
def test_benchmark_scripts_refuse_a_folder_that_is_no_dataset(tmp_path, script, args, message):
    proc = subprocess.run([sys.executable, ROOT / "benchmarks" / f"{script}.py", *args, "--out", str(tmp_path / "o.json")],
                          capture_output=True, text=True, env=SUBPROCESS_ENV, cwd=tmp_path, timeout=300)
    assert proc.returncode != 0 and message in proc.stderr and not (tmp_path / "o.json").exists()


def test_bench_camera_step_refuses_a_recording_without_its_tracks_input(tmp_path):
    """The camera track on a state-only recording: the error names the missing camera key, and no row is written."""
    make_tiny_dataset(tmp_path / "state_only", n_episodes=1, with_images=False)
    proc = subprocess.run([sys.executable, ROOT / "benchmarks" / "bench_camera_step.py", "--data", str(tmp_path / "state_only"),
                           "--out", str(tmp_path / "o.jsonl")], capture_output=True, text=True, env=SUBPROCESS_ENV, timeout=300)
    assert proc.returncode != 0 and "has no 'observation.images.top', which the camera track reads" in proc.stderr
    assert not (tmp_path / "o.jsonl").exists()


def test_bench_camera_step_needs_windows_after_the_first(tiny_dataset_root, tmp_path):
    proc = subprocess.run([sys.executable, ROOT / "benchmarks" / "bench_camera_step.py", "--data", str(tiny_dataset_root),
                           "--steps", "5", "--log-freq", "5", "--out", str(tmp_path / "o.jsonl")],
                          capture_output=True, text=True, env=SUBPROCESS_ENV, timeout=300)
    assert proc.returncode != 0 and "--steps 5 must be at least twice --log-freq 5" in proc.stderr
    assert not (tmp_path / "o.jsonl").exists()
