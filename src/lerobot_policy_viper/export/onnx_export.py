"""`viper-export`: a trained Viper checkpoint as ONNX graphs beside its LeRobot files.

    viper-export --checkpoint outputs/train/.../checkpoints/last/pretrained_model --out outputs/viper_onnx

The exported folder is the checkpoint folder (config, weights, pre/post-processors, train config)
plus `encoder.onnx` (camera inputs only), `planner.onnx` and `export_info.json` (opset, package
versions, inputs and outputs, and the largest difference from PyTorch on random inputs), with
`runtime: "onnx"` in its config: `lerobot-eval --policy.path=<out>` then plans with ONNX Runtime,
`--policy.runtime=torch` with PyTorch. The batch axis is dynamic; image sizes and the camera set
are the checkpoint's. The folder is written next to `--out` and renamed into place when every check
passed: a failed export leaves nothing behind.
"""

import argparse
import json
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

import torch

from ..configuration_viper import ViperConfig
from ..modeling_viper import ViperPolicy
from .graphs import EncoderGraph, PlannerGraph, plan_outputs
from .onnx_runtime import ENCODER_FILE, INSTALL_HINT, PLANNER_FILE, OnnxViperModel

EXAMPLE_BATCH = 2  # traced at batch 2 so that the batch axis stays symbolic (1 would be specialised)
TOLERANCE = 1e-4  # the largest |ONNX - PyTorch| on random inputs an export may show


def _import_onnx():
    try:
        import onnx
        import onnxscript  # noqa: F401  (torch's ONNX exporter needs it)
    except ImportError as err:
        raise ImportError(f"viper-export needs onnx and onnxscript: {INSTALL_HINT}") from err
    return onnx


def default_opset(onnx) -> int:
    """The newest opset that both the installed onnx defines and torch's exporter writes natively
    (a newer one goes through onnx's version converter, which lacks adapters for some operators)."""
    return min(onnx.defs.onnx_opset_version(), torch.onnx._constants.ONNX_MAX_OPSET)


def load_checkpoint(checkpoint: Path) -> ViperPolicy:
    """The checkpoint's policy in PyTorch, eval mode, whatever runtime its config names."""
    config_file = Path(checkpoint) / "config.json"
    if not config_file.is_file():
        raise FileNotFoundError(f"--checkpoint {checkpoint}: no config.json (pass a `pretrained_model` folder).")
    kind = json.loads(config_file.read_text()).get("type")
    if kind != "viper":
        raise ValueError(f"--checkpoint {checkpoint}: a {kind!r} policy; viper-export exports Viper checkpoints.")
    config = ViperConfig.from_pretrained(checkpoint)
    config.runtime, config.device = "torch", "cpu"
    return ViperPolicy.from_pretrained(checkpoint, config=config).eval()


def example_inputs(policy: ViperPolicy, batch: int, seed: int = 0) -> tuple[list[torch.Tensor], tuple]:
    """Random (camera frames, (state_history, extero)) of the checkpoint's shapes."""
    cfg, model = policy.config, policy.model
    g = torch.Generator().manual_seed(seed)
    states = torch.randn(batch, cfg.proprio_history, model.state_dim, generator=g)
    if not cfg.uses_images:
        return [], (states, torch.randn(batch, cfg.image_history_frames, model.extero_channels, generator=g))
    frames = [torch.rand(batch, *ft.shape, generator=g) for ft in cfg.image_features.values()]
    with torch.no_grad():
        per_frame = [model.camera_features([torch.rand(batch, *ft.shape, generator=g) for ft in cfg.image_features.values()])
                     for _ in range(cfg.image_history_frames)]
    return frames, (states, torch.stack(per_frame, dim=1))


def _export(module, args, path: Path, input_names, output_names, opset: int) -> None:
    """torch.onnx.export with a symbolic batch axis on every input (EncoderGraph's inputs are its
    one variadic parameter, PlannerGraph's two positional ones)."""
    batch = torch.export.Dim("batch", min=1, max=4096)
    per_input = tuple({0: batch} for _ in args)
    dynamic_shapes = (per_input,) if isinstance(module, EncoderGraph) else per_input
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the exporter's own deprecation and renaming notes
        torch.onnx.export(module.eval(), tuple(args), str(path), dynamo=True, opset_version=opset,
                          input_names=input_names, output_names=output_names,
                          dynamic_shapes=dynamic_shapes, optimize=True, verbose=False)


def _max_diff(policy: ViperPolicy, folder: Path, batch: int) -> dict[str, float]:
    """Largest |ONNX Runtime - PyTorch| per output on fresh random inputs at `batch`."""
    frames, (states, extero) = example_inputs(policy, batch, seed=1)
    runtime = OnnxViperModel(folder, policy.config)
    diffs = {}
    with torch.no_grad():
        if frames:
            keys = list(policy.config.image_features)
            ours = runtime.frame_features(dict(zip(keys, frames, strict=True)))
            for key, f in zip(keys, frames, strict=True):
                diffs[f"{key} features"] = (ours[key] - policy.model.frame_features(f)).abs().max().item()
        ref, ours = policy.model(states, extero), runtime(states, extero)
        for name in plan_outputs(policy.model):
            diffs[name] = (ours[name] - ref[name]).abs().max().item()
    return diffs


def export_onnx(checkpoint: Path, out: Path, opset: int | None = None, overwrite: bool = False) -> dict:
    """Export `checkpoint` to `out` (see the module docstring); returns export_info."""
    onnx = _import_onnx()
    checkpoint, out = Path(checkpoint), Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"--out {out} exists and is not empty (pass --overwrite to replace it).")
    policy = load_checkpoint(checkpoint)
    opset = opset or default_opset(onnx)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        shutil.copytree(checkpoint, tmp, dirs_exist_ok=True)
        frames, plan_args = example_inputs(policy, EXAMPLE_BATCH)
        graphs = {PLANNER_FILE: {"inputs": ["state_history", "extero_history"], "outputs": plan_outputs(policy.model)}}
        if frames:
            keys = list(policy.config.image_features)
            graphs[ENCODER_FILE] = {"inputs": keys, "outputs": [f"{key}.features" for key in keys]}
            _export(EncoderGraph(policy.model), frames, tmp / ENCODER_FILE, keys, graphs[ENCODER_FILE]["outputs"], opset)
        _export(PlannerGraph(policy.model), plan_args, tmp / PLANNER_FILE, graphs[PLANNER_FILE]["inputs"],
                graphs[PLANNER_FILE]["outputs"], opset)
        for name in graphs:
            onnx.checker.check_model(str(tmp / name), full_check=True)
            written = {o.domain or "ai.onnx": o.version for o in onnx.load(str(tmp / name)).opset_import}["ai.onnx"]
            if written != opset:
                raise ValueError(f"--opset {opset}: the exporter wrote opset {written} for {name} "
                                 f"(the newest it writes natively is {default_opset(onnx)}).")
        diffs = {f"batch {b}": _max_diff(policy, tmp, b) for b in (1, EXAMPLE_BATCH + 1)}
        worst = max(d for per_batch in diffs.values() for d in per_batch.values())
        if worst > TOLERANCE:
            raise RuntimeError(f"ONNX Runtime differs from PyTorch by {worst:.3g} (> {TOLERANCE}) on random inputs: {diffs}")
        info = {"checkpoint": str(checkpoint), "opset": opset, "torch": torch.__version__, "onnx": onnx.__version__,
                "onnxruntime": __import__("onnxruntime").__version__, "graphs": graphs,
                "max_abs_diff_vs_torch": diffs, "normalisation": "in the LeRobot processors kept in this folder"}
        (tmp / "export_info.json").write_text(json.dumps(info, indent=1))
        policy.config.runtime = "onnx"
        policy.config._save_pretrained(tmp)
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return info


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="viper-export", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", type=Path, required=True, help="a Viper `pretrained_model` folder")
    ap.add_argument("--out", type=Path, required=True, help="the folder to write (the checkpoint's files + graphs)")
    ap.add_argument("--opset", type=int, default=None,
                    help="ONNX opset (default: the newest both the installed onnx and torch's exporter support)")
    ap.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    args = ap.parse_args(argv)
    try:
        info = export_onnx(args.checkpoint, args.out, args.opset, args.overwrite)
    except (FileNotFoundError, FileExistsError, ValueError, ImportError, RuntimeError) as err:
        sys.exit(f"viper-export: {err}")
    worst = max(d for per_batch in info["max_abs_diff_vs_torch"].values() for d in per_batch.values())
    print(f"wrote {args.out}: {', '.join(info['graphs'])} (opset {info['opset']}), "
          f"largest difference from PyTorch {worst:.2g}")


if __name__ == "__main__":
    main()
