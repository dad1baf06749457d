"""The task library's registry and commands: rigvid tasks, rigvid demo --task, rigvid eval (summaries and errors)."""
from __future__ import annotations

import contextlib
import io
import json

import pytest

from rigvid.runtime.cli import main
from rigvid.skills.evaluation import markdown_table, summarize
from rigvid.skills.tasks import TASKS, make_task


def _run(argv):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(argv)
    return code, out.getvalue()


def test_tasks_lists_every_task_with_its_robots_and_targets():
    code, text = _run(["tasks", "--json"])
    rows = {r["task"]: r for r in json.loads(text)["tasks"]}
    assert code == 0 and set(rows) == set(TASKS)
    assert rows["pour"]["robots"][0] == "sim-xarm7"
    for name, entry in TASKS.items():
        assert rows[name]["targets"] == entry.targets
        task = make_task(name, seed=0)  # every factory builds its default robot's task
        assert task.robot == entry.default_robot


def test_unknown_tasks_and_robots_are_refused_with_the_choices(capsys):
    assert main(["demo", "--task", "juggle"]) != 0
    assert "unknown task 'juggle'" in capsys.readouterr().err
    assert main(["eval", "--task", "pour", "--robot", "sim-aloha-bimanual", "--seeds", "1"]) != 0
    assert "runs on" in capsys.readouterr().err
    assert main(["demo", "--task", "lift_lid", "--robot", "sim-aloha"]) != 0
    assert "runs on sim-xarm7, not on 'sim-aloha'" in capsys.readouterr().err
    assert main(["demo", "--task", "shoes", "--perturb", "push"]) != 0
    assert "bimanual and runs open loop" in capsys.readouterr().err
    assert main(["eval", "--all", "--robot", "sim-xarm7"]) != 0
    assert main(["eval", "--task", "pour", "--seeds", "0"]) != 0


def test_summary_counts_failures_by_stage_in_pipeline_order():
    trials = [{"seed": 0, "success": True, "failed_stage": None, "duration_s": 30.0, "message": ""},
              {"seed": 1, "success": False, "failed_stage": "check", "duration_s": 32.0, "message": "spout off"},
              {"seed": 2, "success": False, "failed_stage": "grasp", "duration_s": 10.0, "message": "no grasp"},
              {"seed": 3, "success": False, "failed_stage": "check", "duration_s": 31.0, "message": "spout off"}]
    s = summarize("pour", "sim-xarm7", trials, target=9)
    assert (s["trials"], s["successes"], s["success_rate"]) == (4, 1, 0.25)
    assert list(s["failures"].items()) == [("grasp", 1), ("check", 2)]
    assert s["mean_duration_s"] == pytest.approx(25.75)
    assert s["meets_target"] is False and s["target"] == "9/10"
    table = markdown_table([s])
    assert "| pour | sim-xarm7 | 1/4 (below target) | 9/10 |" in table and "grasp 1, check 2" in table


@pytest.mark.slow
def test_eval_of_the_bimanual_task_prints_one_json_object_and_keeps_the_arms_apart(tmp_path):
    """One seeded trial of the shoes task (~1 min): both arms' front ends, the coordinated run, the check."""
    code, text = _run(["eval", "--task", "shoes", "--seeds", "1", "--json", "--out", str(tmp_path)])
    result = json.loads(text)
    for key in ("trials", "successes", "success_rate", "failures", "mean_duration_s"):
        assert key in result
    assert result["trials"] == 1 and result["seeds"][0]["seed"] == 0
    assert result["successes"] == 1, result["seeds"][0]["message"]
    summary = json.loads((tmp_path / "shoes-sim-aloha-bimanual" / "seed0" / "summary.json").read_text())
    assert summary["timing"]["simultaneous_min_clearance_m"] < 0.02  # together the arms would come too close ...
    assert max(summary["timing"]["delays_s"].values()) > 0  # ... so one waits
    assert summary["measured_min_clearance_m"] > 0.0  # and, as they moved, the arms never overlapped
    for arm in ("left", "right"):
        assert (tmp_path / "shoes-sim-aloha-bimanual" / "seed0" / arm / "plan.json").is_file()


def test_a_trial_succeeds_only_when_the_run_ended_idle_and_the_check_passed():
    from rigvid.skills.demo import verdict

    class Check:
        def __init__(self, ok):
            self.success = ok

        def summary(self):
            return "measured"

    assert verdict({"ok": True, "message": "plan done"}, Check(True), "sim-xarm7")["success"] is True
    v = verdict({"ok": False, "message": "protective stop"}, Check(True), "sim-xarm7")
    assert v["success"] is False and v["failed_stage"] == "execute" and v["message"] == "protective stop"
    v = verdict({"ok": True, "message": "plan done"}, Check(False), "sim-xarm7")
    assert v["success"] is False and v["failed_stage"] == "check" and v["message"] == "measured"
