"""A plan runs end to end through the real xArm7 driver against the emulated controller: ``--robot xarm7 --ip HOST``."""
from __future__ import annotations

import json
import subprocess
import sys

from rigvid.runtime.cli import main
from rigvid.sim_backends.demo_rollout import record


def test_rigvid_run_on_xarm7_against_the_emulated_controller(tmp_path):
    from rigvid.sim_backends.robots import xarm7_scene
    from rigvid.sim_backends.world import SimWorld
    from rigvid.sim_backends.xarm_hil import start_emulator
    from rigvid.sim_backends.xarm_sim_plant import SimWorldXArmPlant

    record(tmp_path)
    assert main(["plan", str(tmp_path / "rollout.json"), "--calib", str(tmp_path / "calib.yaml"), "--grasp",
                 str(tmp_path / "grasp.json"), "--robot", "xarm7", "--out", str(tmp_path / "plan.json")]) == 0
    world = SimWorld(xarm7_scene(), realtime=True)
    emulator = start_emulator(SimWorldXArmPlant(world, "arm"))
    try:
        host = emulator.address[0]
        result = subprocess.run(
            # the emulator shares this machine's cores with the driver: tolerate a longer run of misses (still counted)
            [sys.executable, "-m", "rigvid.runtime.cli", "run", str(tmp_path / "plan.json"), "--robot", "xarm7", "--ip", host,
             "--miss-limit", "25", "--json", "--log", str(tmp_path / "run.mcap")],
            capture_output=True, text=True, timeout=120,
        )
    finally:
        emulator.stop()
    assert result.returncode == 0, (result.stdout[-1500:], result.stderr[-1500:])
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["ok"] and report["state"] == "idle"
    assert report["tracking"]["rms_pos_err_mm"] < 5.0, report["tracking"]
    assert emulator.controller.stats.servo_commands > 1000
