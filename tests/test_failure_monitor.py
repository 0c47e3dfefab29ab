"""The failure monitor: each signal measures what it says, the policy feeds it at every re-plan,
the combination separates what it was fitted to separate, and the alarm is a flag and a log line."""

import logging

import numpy as np
import pytest
import torch
from helpers import small_config
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE

from lerobot_policy_viper.modeling_viper import ViperPolicy
from lerobot_policy_viper.stability.failure_monitor import (SIGNALS, SIGNALS_V1, Combination, FailureMonitor, Progress,
                                                            action_range, features, fit_combination, reference_states)

S = 14


def config(mu=1):
    return small_config(image=None, env_dim=7, n_action_steps=mu)


def plan_from(states: torch.Tensor, actions: torch.Tensor) -> dict:
    return {"state": states[None], "action": actions[None]}


def test_state_error_is_the_forecast_error_of_the_past_plans():
    cfg = config()
    n, h = cfg.horizon, cfg.proprio_history
    trajectory = torch.randn(40, S)
    monitor = FailureMonitor(cfg, k=3)
    for t in range(10, 20):  # plans that forecast the trajectory exactly
        monitor.update(plan_from(trajectory[t + 1:t + 1 + n], torch.zeros(n, S)), trajectory[None, t - h + 1:t + 1], t)
    assert np.allclose(monitor.episode_signals()[:, SIGNALS.index("state_error")], 0.0, atol=1e-6)
    wrong = FailureMonitor(cfg, k=1)
    for t in range(10, 12):  # off by 0.5 in every dimension
        wrong.update(plan_from(trajectory[t + 1:t + 1 + n] + 0.5, torch.zeros(n, S)), trajectory[None, t - h + 1:t + 1], t)
    assert wrong.episode_signals()[1, SIGNALS.index("state_error")] == pytest.approx(0.5, abs=1e-5)


def test_consistent_plans_do_not_disagree_and_elapsed_counts_steps():
    cfg = config(mu=2)
    n = cfg.horizon
    actions, states = torch.randn(60, S), torch.randn(60, S)
    monitor = FailureMonitor(cfg, episode_steps=100)
    for t in (0, 2, 4):  # plans of one underlying trajectory, each mu steps after the last
        monitor.update(plan_from(states[t:t + n], actions[t:t + n]))
    sig = monitor.episode_signals()
    assert np.allclose(sig[1:, SIGNALS.index("plan_disagreement")], 0.0) and np.allclose(sig[1:, SIGNALS.index("v_n")], 0.0)
    assert list(sig[:, SIGNALS.index("elapsed")]) == pytest.approx([0.0, 0.02, 0.04])
    monitor.update(plan_from(states[6:6 + n], actions[6:6 + n] + 1.0))
    assert monitor.episode_signals()[-1, SIGNALS.index("plan_disagreement")] == pytest.approx(1.0, abs=1e-5)
    assert monitor.episode_signals()[-1, SIGNALS.index("v_n")] > 0


def test_action_excess_measures_the_distance_outside_the_demonstrations_range():
    stats = {"action": {"min": np.full(S, -1.0), "max": np.full(S, 3.0), "mean": np.full(S, 1.0), "std": np.full(S, 2.0)}}
    low, high = action_range(stats)
    assert np.allclose(low, -1.0) and np.allclose(high, 1.0)
    cfg = config()
    monitor = FailureMonitor(cfg, low, high)
    inside = torch.zeros(cfg.horizon, S)
    outside = inside.clone()
    outside[0, 0] = 1.5  # 0.5 beyond the range in one dimension
    monitor.update(plan_from(torch.zeros(cfg.horizon, S), inside))
    monitor.update(plan_from(torch.zeros(cfg.horizon, S), outside))
    assert list(monitor.episode_signals()[:, SIGNALS.index("action_excess")]) == pytest.approx([0.0, 0.5])


@pytest.mark.parametrize("mu", [1, 3])
def test_the_policy_feeds_the_monitor_at_every_replan(mu):
    torch.manual_seed(0)
    policy = ViperPolicy(config(mu)).eval()
    policy.monitor = FailureMonitor(policy.config)
    g = torch.Generator().manual_seed(0)
    for _ in range(12):
        policy.select_action({OBS_STATE: torch.randn(2, S, generator=g), OBS_ENV_STATE: torch.randn(2, 7, generator=g)})
    sig = policy.monitor.episode_signals(1)
    assert sig.shape == (len(range(0, 12, mu)), len(SIGNALS))
    assert list(sig[:, SIGNALS.index("elapsed")] * 400) == pytest.approx(list(range(0, 12, mu)))
    assert (sig[1:, SIGNALS.index("state_error")] > 0).all() and np.isfinite(sig).all()
    policy.reset()
    assert policy.monitor.signals == [] and policy.monitor.alarm is False


def demonstration(length=120, s=S):
    """A smooth proprio trajectory that keeps moving (no two rows alike)."""
    t = np.arange(length)[:, None] / 20.0
    return np.concatenate([np.sin(t + np.arange(s)[None] * 0.3), t / 3], axis=1)[:, :s]


def test_progress_lag_is_zero_on_the_demonstration_and_grows_by_a_step_per_stalled_step():
    demo = demonstration()
    progress = Progress([demo, demo + 0.01])
    lags = [progress.update(torch.tensor(demo[t])[None].float(), t)[0] for t in range(60)]
    assert max(abs(x) for x in lags) <= 1.0  # following the expert at its own pace
    stalled = [progress.update(torch.tensor(demo[59])[None].float(), t)[0] for t in range(60, 90)]
    assert stalled == pytest.approx(list(range(1, 31)), abs=1.0)  # stuck at the demonstration's step 59
    progress.reset()
    slow = [progress.update(torch.tensor(demo[t // 2])[None].float(), t)[0] for t in range(0, 100, 5)]
    assert slow[-1] == pytest.approx(95 - 47, abs=3.0)  # half the expert's speed: lag t / 2


def test_progress_follows_the_closest_demonstrations_and_a_strided_reference():
    near, far = demonstration(), demonstration() + 5.0
    progress = Progress([far, near[::2]], stride=2, k=1)  # the near one only every 2nd step
    lags = [progress.update(torch.tensor(near[t])[None].float(), t)[0] for t in range(0, 80, 4)]
    assert max(abs(x) for x in lags) <= 2.0
    with pytest.raises(ValueError, match="at least one"):
        Progress([])


def test_reference_states_are_the_demonstrations_in_the_policys_units():
    stats = {"mean": np.full(S, 1.0), "std": np.full(S, 2.0)}
    demos = [np.full((10, S), 3.0), np.full((6, S), 1.0), np.zeros((4, S))]
    ref = reference_states(demos, stats, stride=2, limit=2)
    assert len(ref) == 2 and np.asarray(ref[0]).shape == (5, S) and np.allclose(ref[0], 1.0) and np.allclose(ref[1], 0.0)


def test_the_monitor_records_progress_lag_and_a_combination_carries_its_reference(tmp_path):
    cfg = config()
    demo = demonstration(length=60)
    monitor = FailureMonitor(cfg, progress=Progress([demo]), episode_steps=100)
    h = cfg.proprio_history
    for t in range(0, 40):  # stalls at the demonstration's step 10
        x = torch.tensor(demo[max(0, min(t, 10) - h + 1):min(t, 10) + 1]).float()
        window = torch.cat([x[:1].expand(h - len(x), -1), x])[None]
        monitor.update(plan_from(torch.zeros(cfg.horizon, S), torch.zeros(cfg.horizon, S)), window, t)
    lag = monitor.episode_signals()[:, SIGNALS.index("progress_lag")]
    assert lag[10] == pytest.approx(0.0, abs=0.011) and lag[-1] == pytest.approx(0.29, abs=0.011)
    rng = np.random.default_rng(0)
    combo = fit_combination(synthetic_episodes(20, rng), 0.1)
    combo.save(tmp_path / "no_ref.json")
    with pytest.raises(ValueError, match="progress_lag but holds no demonstration reference"):
        Combination.load(tmp_path / "no_ref.json")
    combo.reference, combo.reference_stride = [demo.tolist()], 1
    combo.save(tmp_path / "m.json")
    loaded = FailureMonitor(cfg, combination=Combination.load(tmp_path / "m.json"))
    assert loaded.progress is not None and loaded.progress.ref.shape == (1, 60, S)


def test_a_combination_fitted_before_progress_lag_scores_its_own_columns(tmp_path):
    rng = np.random.default_rng(0)
    old = [{"signals": e["signals"][:, :len(SIGNALS_V1)], "failed": e["failed"]} for e in synthetic_episodes(40, rng)]
    combo = fit_combination(old, 0.1, signals=SIGNALS_V1)
    combo.save(tmp_path / "v1.json")
    monitor = FailureMonitor(config(), combination=Combination.load(tmp_path / "v1.json"))
    failing = synthetic_episodes(2, rng)[0]["signals"]  # rows of all of today's signals
    for row in failing:
        monitor.signals.append(row[None])
        monitor.step += 1
        monitor._score(1)
    expected = combo.score(features(failing[:, :len(SIGNALS_V1)]))[-1]
    assert monitor.scores[-1][0] == pytest.approx(expected)


def synthetic_episodes(n, rng):
    """Failures whose forecast error grows, successes whose does not (other signals noise)."""
    out = []
    for i in range(n):
        failed = i % 2 == 0
        r = 40
        sig = rng.normal(0.1, 0.02, (r, len(SIGNALS)))
        if failed:
            sig[:, 0] += np.linspace(0, 1.0, r)
        out.append({"signals": sig, "failed": failed})
    return out


def test_the_combination_separates_what_it_was_fitted_on_and_alarms_once(tmp_path, caplog):
    rng = np.random.default_rng(0)
    combo = fit_combination(synthetic_episodes(40, rng), false_alarm_target=0.1)
    assert combo.weights[0] > 0 or combo.weights[len(SIGNALS)] > 0  # forecast error's mean or max raises the score
    held_out = synthetic_episodes(40, rng)
    peaks = [(combo.score(features(e["signals"])).max() > combo.threshold, e["failed"]) for e in held_out]
    assert sum(a for a, f in peaks if f) >= 18 and sum(a for a, f in peaks if not f) <= 6
    combo.reference = [demonstration(length=30).tolist()]  # what progress_lag follows
    combo.save(tmp_path / "m.json")
    assert Combination.load(tmp_path / "m.json") == combo
    cfg = config()
    monitor = FailureMonitor(cfg, combination=combo)
    failing = held_out[0]["signals"]
    with caplog.at_level(logging.WARNING):
        for row in failing:  # replay the signals through the scoring path
            monitor.signals.append(row[None])
            monitor.step += 1
            monitor._score(1)
    assert bool(monitor.alarm[0]) and sum("failure monitor: alarm" in r.message for r in caplog.records) == 1
    with pytest.raises(ValueError, match="failed and successful"):
        fit_combination([e for e in held_out if e["failed"]])


# ------------------------------------------------------------------------------ evaluation
def test_the_threshold_by_step_follows_how_high_successes_score_by_then(tmp_path):
    from lerobot_policy_viper.stability.failure_monitor import threshold_by_step

    steps = np.arange(200)
    # every success's score rises with time; one ends early; a failure that jumps early stays below
    # their end scores (where one constant sits) but above what successes score at that step
    successes = [(steps, 0.2 + 0.6 * steps / 200 + 0.01 * i) for i in range(10)]
    successes.append((steps[:80], 0.2 + 0.6 * steps[:80] / 200))
    curve = threshold_by_step(successes, 0.1, stride=25)
    assert len(curve) == 8 and all(a <= b for a, b in zip(curve, curve[1:]))  # one per bin, non-decreasing
    alarms = [(sc > np.asarray(curve)[np.minimum(st // 25, 7)]).any() for st, sc in successes]
    assert sum(alarms) <= 1  # at most 10% of the 11 successes
    assert curve[0] < 0.4 < curve[-1]  # a score of 0.5 at step 10 is over the curve, not over the end
    combo = Combination([0.0], [0.0], [1.0], threshold=float(curve[-1]), false_alarm_target=0.1, signals=(),
                        threshold_curve=curve)
    assert combo.threshold_at(10) == curve[0] and combo.threshold_at(10_000) == curve[-1]
    assert list(combo.threshold_at(np.array([0, 30]))) == curve[:2]
    combo.save(tmp_path / "c.json")
    assert Combination.load(tmp_path / "c.json").threshold_curve == curve
    assert Combination([0.0], [0.0], [1.0], threshold=0.3, false_alarm_target=0.1).threshold_at(5) == 0.3


from lerobot_policy_viper.stability.failure_eval import (  # noqa: E402
    auroc, elapsed_threshold, evaluate, failure_step, search_certain_step)


def test_failure_step_is_where_the_stage_reward_stopped_rising():
    assert failure_step([0, 1, 1, 2, 2, 2, 1, 2], success=False) == 4  # last rise at step 3
    assert failure_step([0, 0, 0], success=False) == 0
    assert failure_step([0, 1, 4], success=True) is None


def test_failure_becomes_certain_after_the_last_restart_that_still_succeeds():
    def restarts_succeed_until(last):
        tried = []

        def rescues(t):
            tried.append(t)
            return t <= last
        return rescues, tried

    rescues, tried = restarts_succeed_until(260)  # recoverable past the failure step: walk forward
    assert search_certain_step(160, 600, 50, rescues) == 310 and tried == [160, 210, 260, 310]
    rescues, tried = restarts_succeed_until(70)  # certain before the stage reward's last rise: walk back
    assert search_certain_step(170, 600, 50, rescues) == 120 and tried == [170, 120, 70]
    rescues, tried = restarts_succeed_until(-1)  # no restart rescues it: certain from the start
    assert search_certain_step(170, 600, 50, rescues) == 0 and tried == [170, 120, 70, 20]
    rescues, tried = restarts_succeed_until(10_000)  # every restart succeeds: the step limit
    assert search_certain_step(450, 600, 50, rescues) == 600 and tried == [450, 500, 550]
    rescues, tried = restarts_succeed_until(-1)  # pushed at step 120: certain from the push, not before it
    assert search_certain_step(170, 600, 50, rescues, floor=120) == 120 and tried == [170, 120]
    rescues, tried = restarts_succeed_until(150)  # a drift from step 120: the restart at its onset still succeeds
    assert search_certain_step(170, 600, 50, rescues, floor=120) == 170 and tried == [170, 120]
    rescues, tried = restarts_succeed_until(560)  # the last rise at the final step: nothing left to restart there
    assert search_certain_step(600, 600, 50, rescues) == 600 and tried == [550]


def test_auroc_is_the_rank_statistic():
    assert auroc([0.9, 0.8, 0.1, 0.2], [True, True, False, False]) == 1.0
    assert auroc([0.1, 0.2, 0.9, 0.8], [True, True, False, False]) == 0.0
    assert auroc([0.5, 0.5], [True, False]) == 0.5
    assert auroc([0.3, 0.4], [True, True]) is None


def synthetic_rows(rng, seeds):
    """Episodes of 400 steps (failures) or 150-250 (successes); failures' forecast error rises after step 100."""
    rows = []
    for seed in seeds:
        failed = seed % 3 == 0
        steps = 400 if failed else int(rng.integers(150, 250))
        plan_steps = list(range(steps))
        sig = rng.normal(0.1, 0.02, (steps, len(SIGNALS)))
        sig[:, SIGNALS.index("elapsed")] = np.arange(steps) / 400
        if failed:
            sig[100:, 0] += 0.5
        rows.append({"task": "T", "label": "x", "kind": "none", "seed": seed, "success": not failed, "steps": steps,
                     "failure_step": 160 if failed else None, "plan_steps": plan_steps, "signals": sig.tolist(),
                     "signal_names": list(SIGNALS)})
    return rows


def test_evaluate_scores_held_out_seeds_against_the_elapsed_and_random_rules():
    rng = np.random.default_rng(0)
    rows = synthetic_rows(rng, range(60))
    result = evaluate(rows, train_seeds=set(range(30)), target=0.1, grid=range(0, 400, 50))
    assert result["train_episodes"] == 30 and result["test_episodes"] == 30
    curve = result["auroc_by_step"]["combination"]
    assert curve[0] is not None and curve[0] < 0.8 and curve[150] > 0.95  # nothing to see before step 100
    assert result["auroc_by_step"]["plan_disagreement"][150] < 0.8  # noise alone does not separate
    rules = result["rules"]
    assert rules["combination"]["recall"] >= 0.9 and rules["combination"]["false_alarm_rate"] <= 0.25
    assert rules["combination"]["median_lead_steps"] > 0  # warned before the failure step (160)
    elapsed = next(v for k, v in rules.items() if k.startswith("elapsed"))
    assert elapsed["median_lead_steps"] < 0 or elapsed["median_lead_steps"] < rules["combination"]["median_lead_steps"]
    assert elapsed_threshold(rows, 0.1) <= 250 and rules["random"]["failures"] == 10


def test_evaluate_reads_the_signals_each_row_names():
    rng = np.random.default_rng(2)
    rows = synthetic_rows(rng, range(20))
    old = [{**{k: v for k, v in r.items() if k != "signal_names"},
            "signals": [s[:len(SIGNALS_V1)] for s in r["signals"]]} for r in rows]  # recorded before progress_lag
    result = evaluate(old, train_seeds=set(range(10)), grid=range(0, 400, 100))
    assert result["combination"].signals == SIGNALS_V1 and "progress_lag" not in result["auroc_by_step"]
    with pytest.raises(ValueError, match="different signals"):
        evaluate(rows[:10] + old[10:], train_seeds=set(range(10)))
    with pytest.raises(ValueError, match="6 signals per re-plan, its names say 5"):
        evaluate([{k: v for k, v in r.items() if k != "signal_names"} for r in rows], train_seeds=set(range(10)))


def test_evaluate_scores_up_to_the_longest_episode_by_default():
    rng = np.random.default_rng(1)
    rows = synthetic_rows(rng, range(20))
    for r in rows:  # episodes of an environment run past the default 400 steps
        if not r["success"]:
            r["steps"], r["plan_steps"] = 600, list(range(600))
            r["signals"] = r["signals"] + r["signals"][:200]
    curve = evaluate(rows, train_seeds=set(range(10)))["auroc_by_step"]["combination"]
    assert max(curve) == 575


def test_lead_is_also_measured_against_the_step_failure_became_certain():
    from lerobot_policy_viper.stability.failure_eval import _rule_summary

    rows = [{"success": False, "failure_step": 100, "certain_failure_step": 250},  # recoverable until 250
            {"success": False, "failure_step": 100, "certain_failure_step": 100},
            {"success": False, "failure_step": 80},  # not labelled
            {"success": True, "failure_step": None}]
    s = _rule_summary(rows, [150, 150, 50, None])
    assert s["recall"] == 1.0 and s["false_alarm_rate"] == 0.0
    assert s["recall_before_failure_step"] == pytest.approx(1 / 3, abs=1e-3) and s["median_lead_steps"] == -50
    assert s["labelled_failures"] == 2 and s["recall_before_certain"] == 0.5 and s["median_lead_certain_steps"] == 25


def test_warnable_failures_are_those_certain_late_enough_to_warn_of():
    from lerobot_policy_viper.stability.failure_eval import _rule_summary

    rows = [{"success": False, "failure_step": 0, "certain_failure_step": 0},  # doomed from the start
            {"success": False, "failure_step": 200, "certain_failure_step": 200, "perturb_step": 120},
            {"success": False, "failure_step": 300, "certain_failure_step": 300},
            {"success": False, "failure_step": 150, "certain_failure_step": 120, "perturb_step": 120}]  # at the push
    s = _rule_summary(rows, [25, 150, None, 130])
    assert s["labelled_failures"] == 4 and s["warnable_failures"] == 2
    assert s["recall_before_certain_warnable"] == 0.5 and s["median_lead_certain_warnable_steps"] == 50


def test_the_report_opens_with_every_task_against_the_goal():
    from lerobot_policy_viper.stability.failure_eval import summary_table, task_summary

    rng = np.random.default_rng(0)
    rows = synthetic_rows(rng, range(60))
    for r in rows:
        if not r["success"]:
            r["certain_failure_step"] = 160
    result = evaluate(rows, train_seeds=set(range(30)), target=0.1, grid=range(0, 400, 50))
    s = task_summary("T", result)
    assert s["held_out"] == 30 and s["failures"] == 10 and s["warnable"] == 10
    curve = result["auroc_by_step"]["combination"]
    assert s["auroc_min"] == min(v for t, v in curve.items() if t >= 50 and v is not None)
    assert s["goal_met"]["auroc"] is False  # nothing separates before step 100 in these episodes
    weak = {**s, "task": "U", "held_out": 40}
    table = summary_table([s, weak])
    assert table[0] == "## Against the goal" and any(line.startswith("| T | 30 (10) |") for line in table)
    assert any("no: auroc" in line for line in table) and "Held-out episodes in all: 70." in table


def test_a_pushed_failure_is_never_certain_before_its_push():
    from lerobot_policy_viper.stability.failure_eval import certain_step

    # the stage reward never rose (failure step 0), then the push at 120: nothing was wrong before it
    assert certain_step({"failure_step": 0, "perturb_step": 120, "certain_failure_step": 0}) == 120
    assert certain_step({"failure_step": 0, "perturb_step": None, "certain_failure_step": 0}) == 0
    assert certain_step({"failure_step": 300, "perturb_step": 120, "certain_failure_step": 250}) == 250


def test_a_report_is_rebuilt_from_the_gzipped_episodes_and_reference_committed_beside_it(tmp_path):
    import gzip
    import json

    from lerobot_policy_viper.stability.failure_eval import read_episodes, record, write_report

    rows = synthetic_rows(np.random.default_rng(0), range(40))
    text = "".join(json.dumps(r) + "\n" for r in rows)
    (tmp_path / "episodes.jsonl").write_text(text)
    (tmp_path / "episodes.jsonl.gz").write_bytes(gzip.compress(text.encode()))
    assert read_episodes(tmp_path / "episodes.jsonl") == rows == read_episodes(tmp_path / "episodes.jsonl.gz")
    with pytest.raises(FileNotFoundError, match="reference_T.json: the progress_lag reference of T"):
        write_report(tmp_path / "episodes.jsonl.gz", tmp_path / "report", command="c", machine="m")
    reference = {"stride": 2, "states": [[0.0] * S, [1.0] * S]}
    (tmp_path / "reference_T.json.gz").write_bytes(gzip.compress(json.dumps(reference).encode()))
    write_report(tmp_path / "episodes.jsonl.gz", tmp_path / "report", command="c", machine="m")
    assert "| T | 20 (" in (tmp_path / "report" / "README.md").read_text()
    assert Combination.load(tmp_path / "report" / "failure_monitor_T.json").reference == reference["states"]
    with pytest.raises(ValueError, match=r"episodes\.jsonl\.gz: episodes are recorded into a plain \.jsonl"):
        record("no-checkpoint", "TransferCube-v0", "no-data", [0], ["none"], 120, tmp_path / "episodes.jsonl.gz", "x")


def test_a_drift_is_labelled_by_repairs_and_the_other_perturbations_by_restarts():
    from lerobot_policy_viper.stability.failure_eval import _hooks, _repair

    action = np.zeros(14)
    _, drift = _hooks("drift", 120)
    repaired_at_200 = _repair("drift", 120)(200)
    np.testing.assert_array_equal(repaired_at_200(199, action), drift(199, action))  # the episode until the repair
    assert np.abs(drift(300, action)[7:13]).min() > 0  # the episode's arm drifts on
    np.testing.assert_array_equal(repaired_at_200(300, action), action)  # the repaired one does not
    assert _repair("push", 120) is None and _repair("gripper", 120) is None
