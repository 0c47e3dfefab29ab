"""viper-bench: the grid and its plan, statistics, resume bookkeeping, the report, and one real
cell end to end (viper-record -> lerobot-train -> lerobot-eval) at toy scale."""

import json
from pathlib import Path

import pytest
from helpers import SMALL
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_policy_viper.bench import grid as grid_mod
from lerobot_policy_viper.bench import probe as probe_mod
from lerobot_policy_viper.bench.cli import main, timing
from lerobot_policy_viper.bench.grid import _ACT, POLICIES, Cell, PolicySpec, Track, grid
from lerobot_policy_viper.bench.machine import ISA_FLAGS, cpu_key, machine, machine_info
from lerobot_policy_viper.bench import report as report_mod
from lerobot_policy_viper.bench.report import write_report
from lerobot_policy_viper.bench.runner import (Training, best_lrs, checkpoint_curve, evaluate, finished_cells,
                                               measured_eval_min, read_jsonl, record, run_cell, script_version,
                                               stage_counts)
from lerobot_policy_viper.bench.stats import overlap, wilson
from lerobot_policy_viper.demos.scripted import SCRIPT_VERSIONS
from lerobot_policy_viper.tasks.recording import RECORDING_INFO


def test_wilson_interval_matches_known_values():
    assert wilson(44, 50) == (76.2, 94.4)  # 88%: the demo's result
    assert wilson(0, 50) == (0.0, 7.1) and wilson(50, 50) == (92.9, 100.0)
    assert overlap((10, 30), (25, 50)) and not overlap((10, 20), (25, 50))
    with pytest.raises(ValueError, match="n=0"):
        wilson(0, 0)


def test_the_wall_clock_budget_not_the_step_calibration_ends_training(tmp_path):
    """--steps leaves 1.5x headroom over the budget's calibrated steps (a policy faster than its
    s_per_step still trains the whole budget; before, the calibrated count cut it short), except
    for the cosine variant, whose schedule anneals over --steps."""
    viper = Training(tmp_path, Cell("TransferCube-v0", "viper", "state"))
    assert viper.save_every == round(2.5 * 60 / 0.9) == 167
    assert viper.total_steps == 167 * 12 and viper.total_steps * 0.9 >= 1.5 * 20 * 60
    cosine = Training(tmp_path, Cell("TransferCube-v0", "viper-cosine", "state"))  # calibrated at 1.0 s/step
    assert cosine.save_every == 150 and cosine.total_steps == 150 * 8 == 20 * 60 / 1.0
    viper.dir.mkdir(parents=True)
    viper.times_file.write_text(json.dumps({"167": 100.0, "1336": 900.0}))
    assert not viper.done()  # the calibrated step count reached at 15 min: the budget is not spent
    viper.times_file.write_text(json.dumps({"167": 100.0, "1503": 1201.0}))
    assert viper.done()
    # A policy far faster than its calibration runs out of --steps before the budget: said, not hidden.
    log = tmp_path / "cell.log"
    with open(log, "ab") as f:
        viper._warn_if_out_of_steps(f)  # the budget was spent: nothing to say
        viper.times_file.write_text(json.dumps({"167": 100.0, str(viper.total_steps): 780.0}))
        viper._warn_if_out_of_steps(f)
    assert log.read_text().splitlines() == [
        f"warning: TransferCube-v0/state/viper/seed0 ran out of its {viper.total_steps} steps after 13.0 of its 20 min: "
        "its s_per_step (0.9) is too high for this machine; the last checkpoint stands for the budget's marks"]


def test_grids_cover_the_issue_and_share_cells_once():
    state = grid("state")
    assert {(c.task, c.policy) for c in state} == {(t, p) for t in grid_mod.TASKS for p in ("viper", "act", "dp")}
    assert all(c.budget == 20 and c.marks == (10, 20) for c in state)
    camera = grid("camera")
    assert {c.task for c in camera} == {"TransferCube-v0", "Insertion-v0"} and all(c.marks == (30, 60) for c in camera)
    lr = grid("lr-search")
    assert {c.lr for c in lr} == set(grid_mod.LR_VALUES) and all(c.budget == 10 and len(c.eval_modes) == 1 for c in lr)
    assert set(POLICIES["act"].eval_modes) == {"chunk", "mu1", "ensemble"}
    everything = grid("all")
    assert len(everything) == len({c.key for c in everything})
    assert len(grid("state", seeds=3)) == 3 * len(state)
    chunked = Cell("TransferCube-v0", "viper-chunked", "state")
    assert chunked.train_key == Cell("TransferCube-v0", "viper", "state").key and chunked.estimated_min() < 10
    attribution = {c.policy for c in grid("attribution")}
    assert attribution == {"viper-actions-only", "viper-one-extero-frame", "viper-proprio-1", "viper-chunked",
                           "viper-cosine", "act-no-vae"}
    no_vae = Cell("TransferCube-v0", "act-no-vae", "state")
    assert "--policy.use_vae=false" in no_vae.train_flags() and set(no_vae.eval_modes) == {"chunk", "ensemble"}
    assert Training(Path("unused"), no_vae).total_steps * 0.21 > 1.4 * 20 * 60  # its own step time, not ACT's
    assert "--policy.proprio_input_steps=1" in Cell("TransferCube-v0", "viper-proprio-1", "state").train_flags()
    replanning = grid("replanning")  # inference-only: evaluates each task's trained Viper at mu = 5 and 50
    assert {(c.task, c.policy) for c in replanning} == {(t, p) for t in grid_mod.TASKS
                                                        for p in ("viper-mu5", "viper-chunked", "viper-ensemble")}
    assert all(c.train_key == Cell(c.task, "viper", "state").key for c in replanning)
    assert POLICIES["viper-mu5"].eval_modes == {"mu5": ("--policy.n_action_steps=5",)}
    assert POLICIES["viper-ensemble"].eval_modes == {"ensemble": ("--policy.n_action_steps=1",
                                                                  "--policy.temporal_ensemble_coeff=0.01")}
    pooled = grid("camera-ablations")  # image-token pooling, ablated for success
    assert {(c.task, c.policy) for c in pooled} == {(t, "viper-pool2") for t in ("TransferCube-v0", "Insertion-v0")}
    assert set(pooled) <= set(everything) and all(c.marks == (30, 60) for c in pooled)
    viper_camera = POLICIES["viper"].flags["camera"]
    assert pooled[0].train_flags()[: len(viper_camera) + 1] == [*viper_camera, "--policy.image_token_pool=2"]
    for policy in ("viper", "viper-actions-only", "viper-cosine"):  # the paper's mode, whatever the preset's default
        for track in POLICIES[policy].flags:
            assert set(grid_mod.PAPER_MODE) <= set(Cell("TransferCube-v0", policy, track).train_flags())
    with pytest.raises(ValueError, match="Unknown grid 'nope'"):
        grid("nope")


def test_the_paper_mode_flags_override_a_presets_default_mode(tmp_path):
    """lerobot-train's own config parser reads viper-bench's flags over a preset that ensembles: mu = 1, none."""
    import draccus
    from lerobot.configs.train import TrainPipelineConfig

    preset = json.loads((grid_mod.CONFIGS / "viper_cpu_state.json").read_text())
    preset["policy"].update(n_action_steps=1, temporal_ensemble_coeff=0.01)
    (tmp_path / "ensembling.json").write_text(json.dumps(preset))
    plain = draccus.parse(TrainPipelineConfig, config_path=tmp_path / "ensembling.json", args=[])
    assert plain.policy.temporal_ensemble_coeff == 0.01
    pinned = draccus.parse(TrainPipelineConfig, config_path=tmp_path / "ensembling.json", args=list(grid_mod.PAPER_MODE))
    assert pinned.policy.n_action_steps == 1 and pinned.policy.temporal_ensemble_coeff is None


@pytest.mark.parametrize("track", ["state", "camera"])
def test_every_viper_cell_trains_at_a_constant_learning_rate_over_its_preset(track):
    """The camera preset anneals by a cosine over `--steps`; a bench cell's checkpoint at a mark must be what that
    much training at the preset's learning rate gives, so lerobot-train parses the cell's flags to a constant rate."""
    import draccus
    from lerobot.configs.train import TrainPipelineConfig

    flags = POLICIES["viper"].flags[track]
    preset = next(f.split("=", 1)[1] for f in flags if f.startswith("--config_path="))
    parsed = draccus.parse(TrainPipelineConfig, config_path=preset, args=[f for f in flags if not f.startswith("--config_path=")])
    assert parsed.policy.scheduler == "constant_with_warmup"
    assert parsed.policy.optimizer_lr == json.loads(Path(preset).read_text())["policy"]["optimizer_lr"]


def test_the_longer_grid_evaluates_one_viper_model_per_seed_at_three_marks_and_two_seeds_on_stack():
    longer = grid("longer")
    assert all(c.budget == 120 and c.marks == (20, 60, 120) for c in longer) and set(longer) <= set(grid("all"))
    assert {(c.task, c.seed) for c in longer} == {("StackCube-v0", 0), ("StackCube-v0", 1), ("CubeStorage-v0", 0),
                                                  ("Insertion-v0", 0)}
    cells = {c.key: c for c in longer}
    mu5 = cells["StackCube-v0/state/viper-mu5/seed1/120min"]
    assert mu5.train_key == "StackCube-v0/state/viper/seed1/120min" and mu5.estimated_min() < 10
    assert {c.policy for c in longer} == {"viper", "viper-mu5", "viper-chunked", "viper-ensemble", "act"}
    act = Training(Path("unused"), cells["CubeStorage-v0/state/act/seed0/120min"])
    assert act.total_steps * POLICIES["act"].s_per_step["state"] >= 1.5 * 120 * 60  # the budget ends it
    assert "--seed=1001" in mu5.train_flags()  # the second training seed


def test_dry_run_prints_the_plan_and_runs_nothing(tmp_path, capsys):
    assert main(["run", "--grid", "all", "--dry-run", "--out", str(tmp_path), "--results", str(tmp_path / "results.jsonl")]) == 0
    out = capsys.readouterr().out
    assert f"{len(grid('all'))} cells, 0 done; estimated" in out and "TransferCube-v0/camera/act/seed0" in out
    assert not (tmp_path / "results.jsonl").exists()


def test_the_plan_times_each_evaluation_as_the_finished_cells_measured_it(tmp_path, capsys):
    """A camera evaluation took 14-22 min here, not the track's first guess: the plan takes each
    (policy, track, mode)'s mean from the results file, the track's estimate where none ran."""
    results = tmp_path / "results.jsonl"
    row = _row("TransferCube-v0", "viper", 50.0, track="camera")
    for e, minutes in zip(row["evals"], (18, 22), strict=True):
        e["eval_wall_s"] = minutes * 60
    results.write_text(json.dumps(row) + "\n")
    assert measured_eval_min(results) == {("viper", "camera", "default"): 20.0}
    insertion = Cell("Insertion-v0", "viper", "camera")
    assert insertion.estimated_min(measured_eval_min(results)) == 60 + 2 * 20
    dp = Cell("Insertion-v0", "dp", "camera")  # no DP evaluation measured: the track's estimate
    assert dp.estimated_min(measured_eval_min(results)) == 60 + 2 * grid_mod.TRACKS["camera"].eval_min
    assert main(["run", "--grid", "camera", "--only", "Insertion-v0/camera/viper/", "--dry-run", "--out",
                 str(tmp_path), "--results", str(results)]) == 0
    assert "Insertion-v0/camera/viper/seed0" in (out := capsys.readouterr().out) and ": ~100 min" in out


def _row(task, policy, pct, track="state", lr=None, mode="default", seed=0, stages=True, cpu="CPU A [1/1] avx2"):
    k = round(pct / 2)
    evals = [{"mode": mode, "mark_min": m, "step": 100 * m, "train_min": m, "successes": k // (1 + (m == 10)),
              "episodes": 50, "success_pct": 2.0 * (k // (1 + (m == 10))), "wilson95_pct": wilson(k // (1 + (m == 10)), 50),
              "avg_max_reward": 2.0, "eval_wall_s": 1} for m in (10, 20)]
    for e in evals if stages else ():  # failures: 2 reached nothing, 2 stage 1, one each stage 2 and 3
        e["stage_counts"] = [50 - e["successes"] - 4, 2, 1, 1, e["successes"]]
    return {"cell": Cell(task, policy, track, seed, lr, 10 if lr else None).key, "task": task, "policy": policy,
            "track": track, "seed": seed, "lr": lr, "lr_from_search": None, "budget_min": 20, "train_steps": 2000,
            "train_s": 1200, "s_per_step": 0.6, "samples_per_s": 53.3, "policy_type": policy, "evals": evals,
            "eval_seed": 100000, "note": "test", **({"cpu": cpu} if cpu else {})}


def test_report_from_the_results_file_alone(tmp_path):
    rows = [_row("TransferCube-v0", "viper", 88), _row("TransferCube-v0", "act", 20, mode="chunk"),
            _row("TransferCube-v0", "act", 84, mode="ensemble"), _row("TransferCube-v0", "dp", 10, stages=False),
            _row("TransferCube-v0", "viper-actions-only", 70), _row("TransferCube-v0", "viper-mu5", 40, mode="mu5"),
            _row("TransferCube-v0", "viper", 40, lr=3e-4), _row("TransferCube-v0", "viper", 60, lr=1e-4),
            _row("TransferCube-v0", "act-no-vae", 2, mode="chunk"), _row("TransferCube-v0", "act-no-vae", 70, mode="ensemble"),
            _row("TransferCube-v0", "viper", 42, track="camera"), _row("TransferCube-v0", "viper-pool2", 10, track="camera")]
    rows[0]["lr_from_search"] = 3e-4
    results = tmp_path / "results.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert finished_cells(results) == {r["cell"] for r in rows}
    assert best_lrs(results) == {"viper": 1e-4}
    report = write_report(results, tmp_path / "out").read_text()
    assert "| viper (default) | 88% [76, 94] | - | - |" in report and "ms/action: not measured yet" in report
    # ms/action and parameters come from `viper-bench timing`'s file beside the results.
    (tmp_path / "timing.json").write_text(json.dumps({
        "machine": "x86_64, 2 CPU cores, no GPU", "commit": "abc1234", "note": "nothing else running", "steps": 200,
        "ms_per_action": {"viper/default/state": {"ms_per_action_mean": 7.8, "params": 3_300_000},
                          "act/chunk/state": {"ms_per_action_mean": 0.3, "params": 3_900_000}}}))
    report = write_report(results, tmp_path / "out").read_text()
    line = {ln.split(" | ")[0]: ln for ln in report.split("## Table I layout")[1].split("###")[0].splitlines() if ln.startswith("| ")}
    assert line["| viper (default)"] == "| viper (default) | 88% [76, 94] | 7.8 | 3.30M | 0.60 | 53.30 |"
    assert line["| act (chunk)"].endswith("| 0.3 | 3.90M | 0.60 | 53.30 |")
    assert line["| act (ensemble)"].endswith("| - | - | 0.60 | 53.30 |")  # not measured
    assert "mean over 200 closed-loop steps" in report and "commit abc1234; nothing else running." in report
    # A track timed on its own (`viper-bench timing --track camera`) fills that track's table.
    (tmp_path / "timing_camera.json").write_text(json.dumps({
        "machine": "x86_64, 2 CPU cores, no GPU", "commit": "def5678", "note": "quiet", "steps": 100, "track": "camera",
        "ms_per_action": {"viper/default/camera": {"ms_per_action_mean": 25.1, "params": 12_000_000}}}))
    report = write_report(results, tmp_path / "out").read_text()
    assert "| viper (default) | 42% [29, 56] | 25.1 | 12.00M | 0.60 | 53.30 |" in report
    assert "| viper (default) | 88% [76, 94] | 7.8 | 3.30M | 0.60 | 53.30 |" in report  # the state track's file
    assert ("ms/action (camera track): `viper-bench timing`, every policy and mode of the track in one process, "
            "mean over 100") in report and "commit def5678; quiet." in report
    assert "Viper 88% vs act (chunk) 20%: Viper better." in report  # one CPU model: nothing to add
    assert "Viper 88% vs act (ensemble) 84%: no measurable difference" in report
    assert "Table II layout" in report and "viper-actions-only (default) | 70%" in report
    table2 = report.split("## Table II layout")[1].split("\n## ")[0]  # with its verdicts and stage table
    assert "Viper 88% vs viper-actions-only (default) 70%: no measurable difference." in table2
    assert "| viper-actions-only (default) | 78% | 74% | 72% | 70% |" in table2 and "act (" not in table2
    assert "| viper | 0.0003 | 40%" in report
    # Viper's variants are compared with it in their own sections, not with the baselines.
    table1 = report.split("## Table II")[0]
    assert "viper-actions-only" not in table1 and "viper-mu5" not in table1
    # An ACT variant is measured against ACT in the same mode, with ACT's rows beside it.
    attribution = report.split("## Attribution")[1].split("\n## ")[0]
    assert "act (chunk) 20% vs act-no-vae (chunk) 2%: act (chunk) better." in attribution
    assert "act (ensemble) 84% vs act-no-vae (ensemble) 70%: no measurable difference." in attribution
    assert "| act (chunk) | 20% [11, 33]" in attribution and "Viper 88% vs act-no-vae" not in report
    replanning = report.split("## Re-planning interval, state track")[1].split("\n## ")[0]
    assert "| viper-mu5 (mu5) | 40% [28, 54]" in replanning and "| viper (default) | 88%" in replanning
    assert "Viper 88% vs viper-mu5 (mu5) 40%: Viper better" in replanning and "act (" not in replanning
    # A camera-track variant is measured against the camera-track Viper, in its own section.
    pooling = report.split("## Camera-track variants")[1].split("\n## ")[0]
    assert "| viper (default) | 42% [29, 56]" in pooling and "| viper-pool2 (default) | 10% [4, 21]" in pooling
    assert "Viper 42% vs viper-pool2 (default) 10%: Viper better." in pooling and "88%" not in pooling
    assert "viper-pool2" not in report.split("## Table I layout, camera track")[1].split("\n## ")[0]
    # How far the episodes got: the share reaching each reward stage, named by the task.
    assert "| policy (mode) | 1: right gripper on the cube | 2: cube lifted by the right arm |" in report
    assert "| viper (default) | 96% | 92% | 90% | 88% |" in report and "| act (ensemble) | 92% | 88% | 86% | 84% |" in report
    assert "| dp (default) | " not in report.split("How far the episodes got")[1].split("##")[0]  # no stage counts
    # The configurations, relative to the project, and where the cells ran.
    assert "- **act**, state: `--policy.type=act --policy.pretrained_backbone_weights=null" in report
    assert "--config_path=configs/viper_cpu_state.json" in report and str(grid_mod.CONFIGS) not in report
    assert "`; evaluated default: as trained. Learning rate from the search: 0.0003." in report
    assert "evaluated chunk: as trained; mu1: --policy.n_action_steps=1; ensemble:" in report
    assert f"| {len(rows)}: TransferCube-v0/state/viper/seed0, " in report and "| not recorded | not recorded | test |" in report
    png = (tmp_path / "out" / "curve_TransferCube-v0_state.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def _longer(task, policy, pcts, mode="default", seed=0, cpu="CPU A [1/1] avx2"):
    row = _row(task, policy, 0, mode=mode, seed=seed, cpu=cpu)
    row["evals"] = [{**row["evals"][1], "mark_min": m, "train_min": m + 0.4, "step": 50 * m, "successes": round(p / 2),
                     "success_pct": p, "wilson95_pct": wilson(round(p / 2), 50)} for m, p in zip((20, 60, 120), pcts)]
    row.update(cell=Cell(task, policy, "state", seed, budget_min=120).key, budget_min=120)
    return row


def test_report_puts_the_longer_budget_in_its_own_section(tmp_path):
    """120-minute cells stay out of Table I (its columns are the track's 20 minutes) and get a section
    of their own: every mode at each mark, Viper's best mode against ACT's best at each mark, a plot."""
    rows = [_row("StackCube-v0", "viper", 22), _row("StackCube-v0", "act", 0, mode="chunk"),
            _longer("StackCube-v0", "viper", (20, 50, 70)), _longer("StackCube-v0", "viper-mu5", (80, 90, 96), "mu5"),
            _longer("StackCube-v0", "act", (0, 30, 96), "chunk"), _longer("StackCube-v0", "act", (0, 60, 70), "ensemble"),
            _longer("StackCube-v0", "viper", (10, 20, 30), seed=1, cpu="CPU B [2/2] avx512f"),
            _longer("StackCube-v0", "act", (0, 94, 100), "chunk", seed=1)]
    for r in rows:
        r["script_version"] = SCRIPT_VERSIONS["StackCube-v0"]
    results = tmp_path / "results.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in rows))
    report = write_report(results, tmp_path / "out").read_text()
    table1 = report.split("## Table I layout, state track")[1].split("\n## ")[0]
    assert "| viper (default) | 22% [13, 35] | " in table1 and "70%" not in table1 and "96%" not in table1
    longer = report.split("## Longer budget, state track")[1].split("\n## ")[0]
    assert "Cells trained for 120 minutes" in longer and "| task | seed | policy (mode) | CPU | 20 min | 60 min | 120 min |" in longer
    assert ("| StackCube-v0 | 0 | viper-mu5 (mu5) | CPU A [1/1] avx2 | 80% [67, 89] (20.4 min, step 1000) | "
            "90% [79, 96] (60.4 min, step 3000) | 96% [86, 99] (120.4 min, step 6000) |") in longer
    assert ("- StackCube-v0, seed 0, 20 min: Viper's best mode (viper-mu5, mu5) 80% vs ACT's best (chunk) 0%: "
            "Viper better.") in longer
    assert ("- StackCube-v0, seed 0, 60 min: Viper's best mode (viper-mu5, mu5) 90% vs ACT's best (ensemble) 60%: "
            "Viper better.") in longer
    assert "seed 0, 120 min: Viper's best mode (viper-mu5, mu5) 96% vs ACT's best (chunk) 96%: no measurable" in longer
    assert ("- StackCube-v0, seed 1, 120 min: Viper's best mode (viper, default) 30% vs ACT's best (chunk) 100%: "
            "Viper worse (different CPUs: CPU B [2/2] avx512f / CPU A [1/1] avx2).") in longer
    assert (tmp_path / "out" / "longer_StackCube-v0.png").read_bytes()[:4] == b"\x89PNG"
    assert "![longer_StackCube-v0](longer_StackCube-v0.png)" in longer


def test_the_goal_section_judges_the_presets_default_mode_against_acts_best(tmp_path):
    """Per task, the preset's mode (here the pinned paper mode, `viper`) at its first mark >= 90% within
    120 minutes of the longest run, against ACT's best mode at that mark of the same budget."""
    rows = [_row("TransferCube-v0", "viper", 100), _row("TransferCube-v0", "act", 26, mode="ensemble"),
            _row("StackCube-v0", "viper", 78), _longer("StackCube-v0", "viper", (88, 100, 98)),
            _longer("StackCube-v0", "act", (0, 0, 10), "ensemble"), _longer("StackCube-v0", "viper-chunked", (96, 96, 96), "mu50"),
            _longer("CubeStorage-v0", "viper", (8, 68, 92)), _longer("CubeStorage-v0", "act", (2, 2, 90), "chunk"),
            _row("Insertion-v0", "viper", 32), _longer("Insertion-v0", "viper", (40, 92, 96))]
    for r in rows:
        r["script_version"] = SCRIPT_VERSIONS[r["task"]]
    results = tmp_path / "results.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in rows))
    goal = write_report(results, tmp_path / "out").read_text().split("## Goal: Viper at the CPU preset's default mode")[1]
    assert "`configs/viper_cpu_state.json` executes the mode of viper-bench's viper (default) cells." in goal
    assert ("- TransferCube-v0, seed 0 (20-minute run): met, viper (default) 100% [93, 100] at 20 min against ACT's "
            "best (ensemble) 26% [16, 40]: Viper better.") in goal
    assert "- StackCube-v0, seed 0 (120-minute run): not met, viper (default) 88% [76, 94] at 20 min" not in goal
    assert "- StackCube-v0, seed 0 (120-minute run): met, viper (default) 100% [93, 100] at 60 min" in goal
    assert ("- CubeStorage-v0, seed 0 (120-minute run): not met, viper (default) 92% [81, 97] at 120 min against "
            "ACT's best (chunk) 90% [79, 96]: no measurable difference.") in goal
    assert "- Insertion-v0, seed 0 (120-minute run): open, viper (default) 92% [81, 97] at 60 min; no ACT cell" in goal
    # Another default mode in the preset picks that mode's cells; a mode viper-bench never evaluates is refused.
    preset = tmp_path / "preset.json"
    preset.write_text(json.dumps({"policy": {"n_action_steps": 50}}))
    assert report_mod.preset_mode(preset) == ("viper-chunked", "mu50")
    assert "- StackCube-v0, seed 0 (120-minute run): met, viper-chunked (mu50) 96% [86, 99] at 20 min" in "\n".join(
        report_mod.goal_section([r for r in rows], preset))
    preset.write_text(json.dumps({"policy": {"n_action_steps": 1, "temporal_ensemble_coeff": 0.01}}))
    assert report_mod.preset_mode(preset) == ("viper-ensemble", "ensemble")
    assert "- TransferCube-v0: open, no viper-ensemble cell." in report_mod.goal_section(rows, preset)
    preset.write_text(json.dumps({"policy": {"n_action_steps": 7}}))
    with pytest.raises(ValueError, match="n_action_steps=7, temporal_ensemble_coeff=None is no mode"):
        report_mod.preset_mode(preset)


def test_report_shows_the_camera_curves_with_each_runs_cpu_and_probe(tmp_path):
    results = tmp_path / "results.jsonl"
    results.write_text(json.dumps(_row("TransferCube-v0", "viper", 88)) + "\n")
    curves = tmp_path / "camera_curve"
    (curves / "cpu_b").mkdir(parents=True)
    (curves / "cpu_b" / "README.md").write_text("# runs on CPU B\n")
    probe = {"resnet18_s": 0.2075, "viper_camera_step_s": 1.2552, "act_camera_step_s": 0.4066}
    points = [{"policy": "viper_cos", "seed": 1000, "run": 1, "mark_min": m, "train_min": t, "success_pct": 2.0 * k,
               "wilson95_pct": list(wilson(k, 50)), "train_cpu": "CPU B [2/2] avx512f", "train_probe_s": probe}
              for m, t, k in ((10, 8.5, 15), (20, 20.9, 46))]
    points.append({"policy": "act", "mark_min": 20, "train_min": 19.1, "success_pct": 66.0, "wilson95_pct": [52.2, 77.6]})
    (curves / "cpu_b" / "results.jsonl").write_text("".join(json.dumps(p) + "\n" for p in points))
    report = write_report(results, tmp_path / "out", curves).read_text()
    section = report.split("## Camera curves, Transfer Cube")[1].split("\n## ")[0]
    assert "### [cpu_b](../camera_curve/cpu_b/README.md)" in section
    assert "| policy | seed | run | CPU | probe s | 10 min | 20 min |" in section
    assert ("| viper_cos | 1000 | 1 | CPU B [2/2] avx512f | 0.207 / 1.255 / 0.407 | 30% [19, 44] (8.5) | "
            "92% [81, 97] (20.9) |") in section
    assert "| act | - | 1 | not recorded | - | - | 66% [52, 78] (19.1) |" in section
    assert "## Camera curves" not in write_report(results, tmp_path / "out").read_text()  # only when given
    (curves / "insertion_cpu_b").mkdir()
    (curves / "insertion_cpu_b" / "results.jsonl").write_text(json.dumps({**points[0], "task": "Insertion-v0"}) + "\n")
    report = write_report(results, tmp_path / "out", curves).read_text()
    transfer = report.split("## Camera curves, Transfer Cube")[1].split("\n## ")[0]
    insertion = report.split("## Camera curves, Insertion")[1].split("\n## ")[0]
    assert "### insertion_cpu_b" in insertion and "insertion_cpu_b" not in transfer and "### [cpu_b]" in transfer


def test_a_comparison_says_when_its_cells_trained_on_different_cpus(tmp_path):
    results = tmp_path / "results.jsonl"
    viper = _row("TransferCube-v0", "viper", 88, cpu=None)
    viper.update(cpu_likely="CPU B [2/2] avx2", cpu_likely_why="its s/step matches that CPU's")
    rows = [viper, _row("TransferCube-v0", "act", 20, mode="chunk"), _row("TransferCube-v0", "dp", 10, cpu=None)]
    results.write_text("".join(json.dumps(r) + "\n" for r in rows))
    report = write_report(results, tmp_path / "out").read_text()
    assert ("Viper 88% vs act (chunk) 20%: Viper better (different CPUs: CPU B [2/2] avx2 / CPU A [1/1] avx2, "
            "inferred).") in report
    assert "Viper 88% vs dp (default) 10%: Viper better (a CPU model not recorded)." in report
    assert "CPU B [2/2] avx2 (inferred: its s/step matches that CPU's)" in report


def test_a_longer_budget_verdict_names_a_days_speed_on_the_same_cpu_model(tmp_path):
    """Same CPU model, probes 1.66x apart: the verdict says whose day was faster; probes within
    `PROBE_SPREAD` of each other stay unmentioned."""
    viper, act = _longer("StackCube-v0", "viper", (88, 100, 98)), _longer("StackCube-v0", "act", (0, 0, 10), "ensemble")
    viper["probe_s"], act["probe_s"] = 0.309, 0.186
    viper2, act2 = _longer("StackCube-v0", "viper", (88, 100, 98), seed=1), _longer("StackCube-v0", "act", (0, 0, 10), "chunk", seed=1)
    viper2["probe_s"], act2["probe_s"] = 0.300, 0.280
    for r in (viper, act, viper2, act2):
        r["script_version"] = SCRIPT_VERSIONS["StackCube-v0"]
    results = tmp_path / "results.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in (viper, act, viper2, act2)))
    longer = write_report(results, tmp_path / "out").read_text().split("## Longer budget, state track")[1]
    assert ("- StackCube-v0, seed 0, 120 min: Viper's best mode (viper, default) 98% vs ACT's best (ensemble) 10%: "
            "Viper better (same CPU model, probes 0.309 / 0.186 s: act's day 1.66x faster).") in longer
    assert ("- StackCube-v0, seed 1, 120 min: Viper's best mode (viper, default) 98% vs ACT's best (chunk) 10%: "
            "Viper better.") in longer


def test_a_days_speed_reads_every_probe_workload_both_rows_recorded():
    """One workload caught at a slow instant (the ResNet-18 step here) does not make a day: where both rows
    recorded several, their geometric mean compares the days."""
    viper, dp = _row("CubeStorage-v0", "viper", 0), _row("CubeStorage-v0", "dp", 2)
    viper["probe_s"], dp["probe_s"] = 0.268, 0.677
    assert "viper's day 2.53x faster" in report_mod.same_cpu_note(viper, dp)  # ResNet-18 alone
    viper["probe_steps"] = {"resnet18_s": 0.268, "viper_camera_step_s": 1.40, "act_camera_step_s": 0.42}
    dp["probe_steps"] = {"resnet18_s": 0.677, "viper_camera_step_s": 1.00, "act_camera_step_s": 0.30}
    assert report_mod.same_cpu_note(viper, dp) == ""  # 1.09x apart: within PROBE_SPREAD
    dp["probe_steps"]["act_camera_step_s"] = 0.60
    assert report_mod.same_cpu_note(viper, dp) == (" (same CPU model, probes 0.540 / 0.741 s, geometric mean of 3 "
                                                   "workloads: viper's day 1.37x faster)")


def test_a_probe_marked_contended_names_no_days_speed(tmp_path):
    """A probe timed beside other work reads the load: the verdicts ignore it and the speed table says why."""
    viper, pooled = _row("Insertion-v0", "viper", 4, track="camera"), _row("Insertion-v0", "viper-pool2", 10, track="camera")
    viper["probe_s"], pooled["probe_s"] = 0.289, 1.418
    assert "viper's day 4.91x faster" in report_mod.same_cpu_note(viper, pooled)
    pooled["probe_contended"] = "timed beside a report regeneration; a standalone probe just before read 0.371 s"
    assert report_mod.same_cpu_note(viper, pooled) == ""
    results = tmp_path / "results.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in (viper, pooled)))
    report = write_report(results, tmp_path / "out").read_text()
    assert "Viper 4% vs viper-pool2 (default) 10%: no measurable difference." in report
    assert "| Insertion-v0/camera/viper-pool2/seed0 | CPU A [1/1] avx2 | 1.418 (contended*) | 0.60 |" in report
    assert "*: Insertion-v0/camera/viper-pool2/seed0: timed beside a report regeneration; a standalone" in report


def test_timing_refuses_results_whose_models_are_not_on_disk(tmp_path, capsys):
    results = tmp_path / "results.jsonl"
    results.write_text(json.dumps(_row("TransferCube-v0", "viper", 88)) + "\n")
    with pytest.raises(FileNotFoundError, match=r"1 final checkpoints .* TransferCube-v0/state/viper/seed0: "):
        timing(tmp_path, results, "test")
    assert main(["timing", "--out", str(tmp_path), "--results", str(results)]) == 2
    assert "a fresh clone keeps the results, not the models" in capsys.readouterr().err
    assert not (tmp_path / "timing.json").exists()  # the last run's ratios stay
    with pytest.raises(ValueError, match="unknown track 'cam'; known: state, camera"):
        timing(tmp_path, results, "test", track="cam")
    with pytest.raises(ValueError, match="no finished cell of track 'camera' in "):
        timing(tmp_path, results, "test", track="camera")


def test_report_shows_every_checkpoint_of_a_cell_and_its_spread(tmp_path):
    results = tmp_path / "results.jsonl"
    results.write_text(json.dumps(_row("Insertion-v0", "viper-no-soft-constraints", 2)) + "\n")
    cell = "Insertion-v0/state/viper-no-soft-constraints/seed0"
    pts = [(2.5, 0), (5.0, 10), (7.5, 30), (10.0, 44), (12.5, 20), (15.0, 36), (17.5, 8), (20.0, 2)]
    (tmp_path / "checkpoints.jsonl").write_text("".join(
        json.dumps({"cell": cell, "mode": "default", "step": 100 * i, "train_min": m, "success_pct": pct,
                    "wilson95_pct": wilson(pct // 2, 50)}) + "\n" for i, (m, pct) in enumerate(pts, 1)))
    report = write_report(results, tmp_path / "out").read_text()
    section = report.split("## Checkpoint to checkpoint")[1]
    assert f"| {cell} (default) | 2.5: 0, 5.0: 10, 7.5: 30, 10.0: 44, 12.5: 20, 15.0: 36, 17.5: 8, 20.0: 2 | 2 - 44 |" in section
    assert "![checkpoints_Insertion-v0_state](checkpoints_Insertion-v0_state.png)" in section
    assert (tmp_path / "out" / "checkpoints_Insertion-v0_state.png").read_bytes()[:4] == b"\x89PNG"
    # A longer-budget cell's checkpoints get a figure of their own, each mode a series.
    longer = "Insertion-v0/state/act/seed0/120min"
    with open(tmp_path / "checkpoints.jsonl", "a") as f:
        for mode, pct in (("chunk", 40), ("ensemble", 60)):
            f.write(json.dumps({"cell": longer, "mode": mode, "step": 1800, "train_min": 14.0, "success_pct": pct,
                                "wilson95_pct": wilson(pct // 2, 50)}) + "\n")
    section = write_report(results, tmp_path / "out").read_text().split("## Checkpoint to checkpoint")[1]
    assert f"| {longer} (chunk) | 14.0: 40 | 40 - 40 |" in section and f"| {longer} (ensemble) | 14.0: 60 |" in section
    assert "![checkpoints_Insertion-v0_state_120min](checkpoints_Insertion-v0_state_120min.png)" in section
    assert (tmp_path / "out" / "checkpoints_Insertion-v0_state_120min.png").read_bytes()[:4] == b"\x89PNG"
    # Without the file, no section.
    (tmp_path / "checkpoints.jsonl").unlink()
    assert "## Checkpoint to checkpoint" not in write_report(results, tmp_path / "out").read_text()


def test_checkpoints_command_names_a_selection_that_matches_no_finished_cell(tmp_path, capsys):
    results = tmp_path / "results.jsonl"
    results.write_text(json.dumps(_row("TransferCube-v0", "viper-horizon1", 38)) + "\n")
    assert main(["checkpoints", "--grid", "ablations", "--only", "Insertion", "--out", str(tmp_path),
                 "--results", str(results)]) == 2
    assert "no finished cell of grid 'ablations' matches --only 'Insertion'" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="no trained checkpoints for TransferCube-v0/state/viper-horizon1"):
        checkpoint_curve(tmp_path, Cell("TransferCube-v0", "viper-horizon1", "state"), tmp_path / "c.jsonl", "test")
    # --steps names checkpoints the cell never saved before anything is evaluated.
    cell = Cell("TransferCube-v0", "viper-horizon1", "state")
    training = Training(tmp_path, cell)
    training.dir.mkdir(parents=True)
    training.times_file.write_text(json.dumps({"100": 60.0, "200": 120.0}))
    with pytest.raises(ValueError, match=r"has no saved checkpoint at step\(s\) \[150\]; it saved every .* 100..200"):
        checkpoint_curve(tmp_path, cell, tmp_path / "c.jsonl", "test", steps=[100, 150])
    assert not (tmp_path / "c.jsonl").exists()


def test_probe_times_a_fixed_workload_and_the_report_shows_the_days_speed(tmp_path, capsys):
    results = tmp_path / "results.jsonl"
    results.write_text(json.dumps(_row("TransferCube-v0", "viper", 88)) + "\n")  # a cell from before the probe
    assert "## Machine speed" not in write_report(results, tmp_path / "out").read_text()
    assert main(["probe", "--note", "test", "--results", str(results)]) == 0
    out = capsys.readouterr().out
    assert "ResNet-18 step" in out and "Viper camera step" in out and "ACT camera step" in out
    (line,) = read_jsonl(tmp_path / "probes.jsonl")
    assert 0 < line["probe_s"] == line["resnet18_s"] < 60 and line["note"] == "test"
    assert 0 < line["act_camera_step_s"] < 60 and 0 < line["viper_camera_step_s"] < 120
    assert line["cpu"] == cpu_key(machine_info()) and line["cpu"] in line["machine"]
    row = _row("TransferCube-v0", "act", 20, mode="chunk")
    row["probe_s"] = 0.25
    results.write_text(json.dumps(row) + "\n")
    section = write_report(results, tmp_path / "out").read_text().split("## Machine speed")[1].split("\n## ")[0]
    assert "| TransferCube-v0/state/act/seed0 | CPU A [1/1] avx2 | 0.250 | 0.60 | 2.4 | - |" in section
    steps = f"{line['viper_camera_step_s']:.2f} / {line['act_camera_step_s']:.2f}"
    assert f"| {line['time']} | {line['cpu']} | {line['probe_s']:.3f} | {steps} | test |" in section


def test_cells_on_superseded_demonstrations_rerun_and_leave_the_tables(tmp_path):
    old = _row("StackCube-v0", "viper", 22)  # no script_version: recorded before it was (version 1)
    new = {**_row("StackCube-v0", "viper", 90), "script_version": 2}
    transfer = _row("TransferCube-v0", "viper", 88)  # Transfer Cube's demonstrations never changed
    results = tmp_path / "results.jsonl"
    results.write_text(json.dumps(old) + "\n" + json.dumps(transfer) + "\n")
    assert finished_cells(results) == {transfer["cell"]}  # the Stack Cube cell runs again
    report = write_report(results, tmp_path / "out").read_text()
    main_part, superseded = report.split("## Cells on superseded demonstrations")
    assert "StackCube-v0" not in main_part.split("## Success versus")[0] and "| viper (default) | 22% [" in superseded
    results.write_text("".join(json.dumps(r) + "\n" for r in (old, transfer, new)))
    assert finished_cells(results) == {transfer["cell"], new["cell"]}
    main_part = write_report(results, tmp_path / "out").read_text().split("## Cells on superseded")[0]
    assert "| viper (default) | 88% [76, 94] | 90% [" in main_part and "22% [" not in main_part


@pytest.mark.slow
def test_data_of_older_demonstrations_is_recorded_again_and_its_models_dropped(tmp_path):
    cell = Cell("StackCube-v0", "viper", "state")
    root = tmp_path / "data" / "StackCube-v0_state"
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text("{}")
    (root / RECORDING_INFO).write_text(json.dumps({"task": "StackCube-v0", "render_profile": "fast"}))  # version 1
    stale = tmp_path / "runs" / "StackCube-v0" / "state" / "act" / "seed0" / "checkpoint_times.json"
    stale.parent.mkdir(parents=True)
    stale.write_text("{}")
    with open(tmp_path / "record.log", "wb") as log:
        assert record(tmp_path, cell, log, demos=1) == root
    assert script_version(root) == 2 and not stale.parent.parent.parent.exists()
    assert LeRobotDataset("local/viper_aloha", root=root).num_episodes == 1


def test_machine_names_the_cpu_model_and_its_vector_instruction_sets():
    info = machine_info()
    assert info["cpu_model"] and info["cpu_model"] != "unknown" and info["cores"] >= 1
    assert set(info["isa"]) <= set(ISA_FLAGS)
    flags = set(Path("/proc/cpuinfo").read_text().split("\n\n")[0].split("flags")[1].split("\n")[0].split())
    assert ("avx2" in info["isa"]) == ("avx2" in flags) and ("amx_tile" in info["isa"]) == ("amx_tile" in flags)
    assert cpu_key(info) in machine() and f"{info['cores']} cores" in machine()
    other = {**info, "isa": [*info["isa"], "amx_tile"] if "amx_tile" not in info["isa"] else []}
    assert cpu_key(other) != cpu_key(info)  # the same name with other instruction sets is another machine


def test_the_probe_trains_the_camera_tracks_own_policies():
    viper, act = probe_mod.viper_camera_policy(), probe_mod.act_camera_policy()
    preset = json.loads((grid_mod.CONFIGS / "viper_cpu_pixels.json").read_text())["policy"]
    assert viper.config.dim_model == preset["dim_model"] and viper.config.n_layers == preset["n_layers"]
    flags = probe_mod._flag_values(_ACT)
    assert act.config.dim_model == flags["dim_model"] == 256 and act.config.n_encoder_layers == flags["n_encoder_layers"]
    assert act.config.pretrained_backbone_weights is None and act.config.chunk_size == 50
    for policy in (viper, act):
        assert tuple(policy.config.image_features["observation.images.top"].shape[1:]) == probe_mod.PROBE_IMAGE
        assert probe_mod.training_step_s(policy, batch_size=2, repeats=1) > 0


def test_stage_counts_read_lerobot_evals_per_episode_max_rewards():
    info = {"per_task": [{"metrics": {"max_rewards": [4.0, 2.0, 0.0, 4.0]}}, {"metrics": {"max_rewards": [3.0]}}]}
    assert stage_counts(info) == [1, 0, 1, 1, 2]


@pytest.mark.slow
def test_one_cell_end_to_end_resumes_and_is_not_run_twice(tmp_path, monkeypatch):
    small = tuple(f"--policy.{k}={v}" for k, v in {**SMALL, "image_target_steps": "[4,8]"}.items())
    spec = PolicySpec("tiny", {"tiny": ("--policy.type=viper", *small, "--batch_size=4", "--num_workers=0")},
                      # 60-step episodes: the harness is under test here, not the policy
                      eval_modes={"mu1": ("--env.episode_length=60",),
                                  "mu4": ("--policy.n_action_steps=4", "--env.episode_length=60")},
                      s_per_step={"tiny": 0.5})
    monkeypatch.setitem(POLICIES, "tiny", spec)
    monkeypatch.setitem(grid_mod.TRACKS, "tiny", Track("tiny", None, budget_min=0.3, marks_min=(0.15, 0.3),
                                                       save_min=0.1, eval_min=0.5))
    cell = Cell("TransferCube-v0", "tiny", "tiny")
    results = tmp_path / "results.jsonl"
    row = run_cell(tmp_path, cell, results, "test", demos=2, episodes=2, eval_batch=2)
    assert [(e["mode"], e["mark_min"]) for e in row["evals"]] == [("mu1", 0.15), ("mu4", 0.15), ("mu1", 0.3), ("mu4", 0.3)]
    assert all(e["episodes"] == 2 and 0 <= e["success_pct"] <= 100 for e in row["evals"])
    assert all(sum(e["stage_counts"]) == 2 and e["stage_counts"][-1] == e["successes"] for e in row["evals"])
    assert row["train_s"] >= 0.3 * 60 * 0.5 and row["s_per_step"] > 0 and row["policy_type"] == "viper"
    assert row["cpu"] in row["machine"] and row["note"] == "test" and row["probe_s"] > 0
    assert row["probe_steps"]["resnet18_s"] == row["probe_s"] and row["probe_steps"]["cpu"] == row["cpu"]
    assert row["probe_steps"]["viper_camera_step_s"] > 0 and row["probe_steps"]["act_camera_step_s"] > 0
    assert finished_cells(results) == {cell.key}
    # Resuming: the finished training is not run again, nor are the evaluations already on disk.
    commands = (tmp_path / "runs" / cell.key / "command.txt").read_text()
    training = Training(tmp_path, cell)
    assert training.done() and training.times  # how many checkpoints fit the budget depends on the machine's load
    training.run(tmp_path / "data" / "TransferCube-v0_state", log=None)
    assert (tmp_path / "runs" / cell.key / "command.txt").read_text() == commands
    # The speed probe is the one taken as the training started, not re-measured by a later start.
    monkeypatch.setattr(probe_mod, "step_probe", lambda: pytest.fail("a resumed cell measured the probe again"))
    assert training.probe() == row["probe_steps"] == json.loads((tmp_path / "runs" / cell.key / "probe_s.json").read_text())
    again = evaluate(tmp_path, cell, training, tmp_path / "data" / "TransferCube-v0_state", log=None, episodes=2)
    assert [e["success_pct"] for e in again] == [e["success_pct"] for e in row["evals"]]
    assert [e["eval_wall_s"] for e in again] == [e["eval_wall_s"] for e in row["evals"]]  # what it took then
    assert all(e["eval_wall_s"] > 0 for e in again)
    # Every saved checkpoint in the first mode; the marks' evaluations on disk are reused, and a
    # second call (resuming) evaluates nothing.
    curves = tmp_path / "checkpoints.jsonl"
    lines = checkpoint_curve(tmp_path, cell, curves, "test", episodes=2, batch_size=2)
    assert [p["step"] for p in lines] == sorted(map(int, training.times)) and {p["mode"] for p in lines} == {"mu1"}
    marks = {e["step"]: e for e in row["evals"] if e["mode"] == "mu1"}
    for p in lines:
        assert p["cell"] == cell.key and p["episodes"] == 2 and p["note"] == "test" and p["cpu"] in p["machine"]
        if p["step"] in marks:
            assert p["eval_wall_s"] == marks[p["step"]]["eval_wall_s"] and p["success_pct"] == marks[p["step"]]["success_pct"]
    assert checkpoint_curve(tmp_path, cell, curves, "test", episodes=2, batch_size=2) == []
    assert len(curves.read_text().splitlines()) == len(lines)
    # Chosen steps in every mode: only the evaluations not in the file yet, here the mark's other mode (from disk).
    mark = row["evals"][0]["step"]
    other = checkpoint_curve(tmp_path, cell, curves, "test", episodes=2, batch_size=2, steps=[mark], all_modes=True)
    assert [(p["step"], p["mode"]) for p in other] == [(mark, "mu4")]
    assert other[0]["success_pct"] == next(e["success_pct"] for e in row["evals"] if e["step"] == mark and e["mode"] == "mu4")
    assert len(curves.read_text().splitlines()) == len(lines) + 1
    # ms per action of the final checkpoint, every mode, in this process, written beside the results.
    measured = json.loads(timing(tmp_path, results, "test", steps=8, track="tiny").read_text())
    assert measured["note"] == "test" and measured["steps"] == 8 and measured["cpu"] in measured["machine"]
    assert measured["track"] == "tiny" and (tmp_path / "timing_tiny.json").is_file()
    assert set(measured["ms_per_action"]) == {"tiny/mu1/tiny", "tiny/mu4/tiny"}
    for t in measured["ms_per_action"].values():
        assert t["ms_per_action_mean"] > 0 and t["ms_per_action_p95"] > 0 and t["params"] > 0 and t["task"] == cell.task
