"""One definition of the CPU sizes (`bench.sizes`): the presets, viper-bench, the probe, the
benchmark scripts and the examples all build their policies from it."""

import ast
import json

import pytest
from helpers import ROOT, features

from lerobot_policy_viper.bench import grid, probe, sizes


@pytest.mark.parametrize("preset", ["viper_cpu_state.json", "viper_cpu_pixels.json",
                                    "viper_cpu_pixels_2frames.json"])
def test_the_cpu_presets_hold_the_viper_cpu_sizes(preset):
    policy = json.loads((ROOT / "configs" / preset).read_text())["policy"]
    assert {k: policy.get(k) for k in sizes.VIPER} == sizes.VIPER


def test_viper_bench_trains_act_and_dp_at_the_cpu_sizes():
    for name, spec in (("act", sizes.ACT), ("dp", sizes.DP)):
        for track, flags in grid.POLICIES[name].flags.items():
            assert set(sizes.flags(spec)) <= set(flags), (name, track)
    assert set(sizes.flags(sizes.DP_CAMERA)) <= set(grid.POLICIES["dp"].flags["camera"])
    fields = probe._flag_values(grid._ACT)
    assert {k: fields[k] for k in sizes.ACT} == sizes.ACT


def test_flags_parse_back_to_the_values():
    assert sizes.flags({"down_dims": (1, 2), "pretrained_backbone_weights": None, "use_group_norm": True, "n": 4}) == (
        "--policy.down_dims=[1,2]", "--policy.pretrained_backbone_weights=null", "--policy.use_group_norm=true",
        "--policy.n=4")


def test_the_config_builders_give_the_sizes_and_let_overrides_win():
    inputs, outputs = features()
    act = sizes.act_config(inputs, outputs, device="cpu")
    assert (act.dim_model, act.n_encoder_layers, act.chunk_size, act.pretrained_backbone_weights) == (256, 4, 50, None)
    dp = sizes.dp_config(inputs, outputs, camera=True, device="cpu")
    assert tuple(dp.down_dims) == sizes.DP["down_dims"] and tuple(dp.crop_shape) == sizes.DP_CAMERA["crop_shape"]
    viper = sizes.viper_config(inputs, outputs, device="cpu", n_layers=2)
    assert viper.dim_model == 256 and viper.n_layers == 2


SIZE_KEYS = {"dim_model", "n_encoder_layers", "n_layers", "dim_feedforward", "down_dims"}


@pytest.mark.parametrize("path", sorted(p.relative_to(ROOT).as_posix() for p in [
    *ROOT.glob("benchmarks/*.py"), *ROOT.glob("examples/*.py"), *ROOT.glob("src/lerobot_policy_viper/bench/*.py")]))
def test_no_script_writes_its_own_cpu_size(path):
    """A size field given a literal value outside `bench.sizes` is a second definition that can
    drift (keyword arguments, dict entries and `--policy.<size>=` flags)."""
    if path.endswith("bench/sizes.py"):
        return
    tree = ast.parse((ROOT / path).read_text())
    literals = []
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg in SIZE_KEYS and isinstance(node.value, ast.Constant):
            literals.append(f"{node.arg}={node.value.value}")
        if isinstance(node, ast.Dict):
            literals += [k.value for k in node.keys if isinstance(k, ast.Constant) and k.value in SIZE_KEYS]
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            literals += [node.value for key in SIZE_KEYS if node.value.startswith(f"--policy.{key}=")]
    assert not literals, f"{path} defines CPU sizes itself: {literals} (use lerobot_policy_viper.bench.sizes)"
