"""Stability analysis: hand-checked Lyapunov quantities, the monitor, references, the CLI."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import small_config

from lerobot_policy_viper.modeling_viper import ViperPolicy
from lerobot_policy_viper.stability.analysis import Perturbation, analyse
from lerobot_policy_viper.stability.lyapunov import (
    alpha_estimates,
    decrease_holds,
    stage_cost_sequence,
    value_function,
)
from lerobot_policy_viper.stability.monitor import StabilityMonitor
from lerobot_policy_viper.stability.reference import Demonstrations, build_reference, resample

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}


def test_linear_system_tracked_by_an_exact_predictor_matches_hand_computation():
    """e(n+1) = a e(n), reference 0; the predictor knows the dynamics: x_hat(k) = a^(k+1) e(n),
    u(k) = -c a^k e(n). Then V_N(n) = |e(n)| * C with C = sum_k (w1 a^(k+1) + lambda c a^k),
    l(n) = |e(n)| (w1 a + lambda c) and alpha(n) = C (1 - a) / (w1 a + lambda c)."""
    cfg = small_config(image=None, env_dim=7, image_target_steps=())
    a, c, e0, n_steps = 0.8, 0.5, 2.0, 6
    w1, lam, horizon = cfg.state_loss_weight, cfg.action_loss_weight, cfg.horizon
    k = np.arange(horizon)
    costs = []
    for n in range(n_steps):
        e = e0 * a**n
        pred = {"state": torch.full((1, horizon, 14), 0.0) + torch.tensor(e * a ** (k + 1)).float()[None, :, None],
                "action": torch.tensor(-c * e * a**k).float()[None, :, None].expand(1, horizon, 14)}
        ref = {"state": torch.zeros(1, horizon, 14), "action": torch.zeros(1, horizon, 14)}
        costs.append(stage_cost_sequence(pred, ref, cfg)[0])
    costs = np.stack(costs)
    C = np.sum(w1 * a ** (k + 1) + lam * c * a**k)
    e = e0 * a ** np.arange(n_steps)
    np.testing.assert_allclose(value_function(costs), e * C, rtol=1e-5)
    np.testing.assert_allclose(costs[:, 0], e * (w1 * a + lam * c), rtol=1e-5)
    np.testing.assert_allclose(alpha_estimates(value_function(costs), costs[:, 0]),
                               np.full(n_steps - 1, C * (1 - a) / (w1 * a + lam * c)), rtol=1e-5)
    alpha_star = C * (1 - a) / (w1 * a + lam * c)
    assert decrease_holds(value_function(costs), costs[:, 0], min(1.0, 0.99 * alpha_star)).all()


def test_non_decreasing_value_function_is_flagged():
    v = np.array([1.0, 0.8, 0.9, 1.2, 1.1])
    l0 = np.array([0.1, 0.1, 0.1, 0.1, 0.1])
    np.testing.assert_array_equal(decrease_holds(v, l0, alpha=0.5), [True, False, False, True])
    np.testing.assert_allclose(alpha_estimates(v, l0), [2.0, -1.0, -3.0, 1.0])
    with pytest.raises(ValueError, match="alpha"):
        decrease_holds(v, l0, alpha=1.5)


def _plans(cfg, drift):
    """Plans whose predictions jump by a growing amount each re-plan (drift) or not (0)."""
    for i in range(8):
        shift = drift * i**2
        yield {"action": torch.full((1, cfg.horizon, 14), shift), "state": torch.full((1, cfg.horizon, 14), shift)}


def test_monitor_flags_growing_v_n_and_stays_quiet_otherwise():
    cfg = small_config(n_action_steps=1)
    growing, steady = StabilityMonitor(cfg, patience=3), StabilityMonitor(cfg, patience=3)
    for plan in _plans(cfg, 0.1):
        growing.update(plan)
    for plan in _plans(cfg, 0.0):
        steady.update(plan)
    assert growing.alarm and not steady.alarm
    growing.reset()
    assert not growing.alarm and growing.values == []


def test_monitor_is_off_by_default_and_runs_inside_select_action():
    torch.manual_seed(0)
    policy = ViperPolicy(small_config())
    assert policy.monitor is None
    obs = {"observation.state": torch.zeros(1, 14), "observation.images.top": torch.zeros(1, 3, 64, 96)}
    policy.select_action(obs)
    policy.monitor = StabilityMonitor(policy.config, patience=2)
    for _ in range(4):
        policy.select_action(obs)
    assert len(policy.monitor.values) == 3  # the first plan has no predecessor to compare with


def test_reference_blends_nearest_demonstrations_with_normalised_weights():
    rng = np.random.default_rng(0)
    starts = [np.array([0.0, 0.5, 0.05, 1, 0, 0, 0]), np.array([0.1, 0.5, 0.05, 1, 0, 0, 0]),
              np.array([0.2, 0.6, 0.05, 1, 0, 0, 0])]
    demos = Demonstrations(states=[rng.normal(size=(40 + 10 * i, 14)) for i in range(3)],
                           actions=[rng.normal(size=(40 + 10 * i, 14)) for i in range(3)],
                           env_states=[np.tile(s, (40 + 10 * i, 1)) for i, s in enumerate(starts)])
    ref = build_reference(demos, np.array([0.01, 0.5, 0.05, 1, 0, 0, 0]), k=2)
    assert ref.neighbours == [0, 1] and abs(sum(ref.weights) - 1) < 1e-9 and ref.weights[0] > ref.weights[1]
    assert len(ref.states) == round(ref.weights[0] * 40 + ref.weights[1] * 50)
    np.testing.assert_allclose(resample(np.arange(5.0)[:, None], 9)[:, 0], np.arange(9) / 2)
    np.testing.assert_array_equal(ref.window("states", len(ref.states) - 1, 3)[-1], ref.states[-1])


def test_bad_perturbations_are_rejected():
    with pytest.raises(ValueError, match="Unknown perturbation kind 'shake'"):
        Perturbation.parse("shake:10:0:1")
    with pytest.raises(ValueError, match="'left' or 'right'"):
        Perturbation.parse("gripper:10:middle:5")


# ------------------------------------------------------------------------------ on a real checkpoint
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny Viper trained with lerobot-train on two recorded state-only Transfer Cube demos."""
    tmp = tmp_path_factory.mktemp("stab")
    data, out = tmp / "data", tmp / "train"
    for cmd in (
        [BIN / "viper-record", "--task", "TransferCube-v0", "--episodes", "2", "--root", data, "--image-size", "none"],
        [BIN / "lerobot-train", "--dataset.repo_id=local/viper_aloha", f"--dataset.root={data}", "--policy.type=viper",
         "--policy.push_to_hub=false", "--policy.device=cpu", "--policy.dim_model=32", "--policy.n_heads=4",
         "--policy.dim_feedforward=64", "--policy.n_layers=2", "--steps=3", "--batch_size=4", "--num_workers=0",
         "--save_freq=3", f"--output_dir={out}", "--wandb.enable=false"],
    ):
        proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=ENV, timeout=600)
        assert proc.returncode == 0, proc.stderr[-3000:]
    return out / "checkpoints" / "last" / "pretrained_model", data


def test_cli_writes_a_valid_report_and_plots(trained, tmp_path):
    ckpt, data = trained
    out = tmp_path / "stab"
    proc = subprocess.run(
        [str(BIN / "viper-stability"), "rollout", "--checkpoint", str(ckpt), "--checkpoint", str(ckpt),
         "--task", "TransferCube-v0", "--dataset", str(data), "--perturb", "push:20:0:0.03,0,0",
         "--perturb", "gripper:40:right:10", "--steps", "60", "--out", str(out)],
        capture_output=True, text=True, env=ENV, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    reports = json.loads((out / "report.json").read_text())
    assert len(reports) == 2
    rep = reports[0]
    assert len(rep["steps"]) == rep["summary"]["replans"] and 1 <= len(rep["steps"]) <= 60
    assert not rep["summary"]["success"] or len(rep["steps"]) < 60
    step = rep["steps"][10]
    assert step["V_N"] > 0 and step["l"] > 0 and isinstance(step["eq10"], bool)
    assert step["alpha"] == pytest.approx((rep["steps"][10]["V_N"] - rep["steps"][11]["V_N"]) / step["l"], rel=1e-6)
    assert step["eq10"] == (step["V_N"] - rep["steps"][11]["V_N"] >= rep["alpha"] * step["l"])
    assert [p["kind"] for p in rep["summary"]["perturbations"]] == ["push", "gripper"]
    assert 0.0 <= rep["summary"]["fraction_eq10"] <= 1.0
    assert set(rep["summary"]["alpha_percentiles"]) == {"5", "25", "50", "75", "95"}
    png = (out / "stability.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    proc = subprocess.run([str(BIN / "viper-stability"), "layers", "--checkpoint", str(ckpt), "--dataset", str(data),
                           "--index", "100", "--out", str(out / "fig4.png")],
                          capture_output=True, text=True, env=ENV, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / "fig4.png").read_bytes()[:4] == b"\x89PNG"


def test_perturbations_act_on_the_simulation():
    from lerobot_policy_viper.tasks.env import AlohaTaskEnv

    env = AlohaTaskEnv("StackCube-v0", obs_type="state")
    env.reset(seed=3)
    before = env.sim.object_qpos.copy()
    Perturbation("push", 5, 1, (0.05, -0.02, 0.0)).apply(env)
    np.testing.assert_allclose(env.sim.object_qpos[7:10] - before[7:10], [0.05, -0.02, 0.0])
    np.testing.assert_array_equal(env.sim.object_qpos[:7], before[:7])
    arm = env.sim.agent_pos.copy()
    Perturbation("joints", 5, "right", (0.1,)).apply(env)
    np.testing.assert_allclose(env.sim.agent_pos[7:13] - arm[7:13], 0.1)
    hold = Perturbation("gripper", 5, "left", duration=3)
    action = np.zeros(14)
    assert hold.override(6, action)[6] == 1.0 and hold.override(8, action)[6] == 0.0
    with pytest.raises(ValueError, match="object index < 2"):
        Perturbation("push", 5, 4).apply(env)


def test_clear_errors(trained, tmp_path):
    ckpt, data = trained
    with pytest.raises(ValueError, match="past the episode's end"):
        analyse(ckpt, "TransferCube-v0", data, [Perturbation("push", 500)], max_steps=400)
    with pytest.raises(ValueError, match="Unknown task 'Nope'"):
        analyse(ckpt, "Nope", data, [])
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    act = ACTPolicy(ACTConfig(device="cpu", pretrained_backbone_weights=None, dim_model=32, n_heads=4,
                              dim_feedforward=64, n_encoder_layers=1, n_vae_encoder_layers=1,
                              input_features={"observation.state": PolicyFeature(FeatureType.STATE, (14,)),
                                              "observation.environment_state": PolicyFeature(FeatureType.ENV, (7,))},
                              output_features={"action": PolicyFeature(FeatureType.ACTION, (14,))}))
    act.save_pretrained(tmp_path / "act")
    with pytest.raises(ValueError, match="'act' checkpoint"):
        analyse(tmp_path / "act", "TransferCube-v0", data, [])
