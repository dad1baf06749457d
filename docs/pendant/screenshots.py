"""Regenerate the pendant screenshots in this folder: ``python docs/pendant/screenshots.py``.

Starts a server for sim-xarm7 in a temporary RIGVID_HOME, drives the pendant headless with
Textual's pilot (jog, two waypoints, a run, an e-stop) and saves one SVG per main screen.
"""
from __future__ import annotations

import asyncio
import os
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent


async def _drive(client) -> None:
    from rigvid.runtime.pendant.app import PendantApp

    app = PendantApp(client, "sim-xarm7")
    async with app.run_test(size=(130, 40)) as pilot:
        await pilot.pause(0.5)
        for _ in range(6):  # hold the jog key on joint 1
            await pilot.press("right")
            await pilot.pause(0.1)
        await pilot.pause(1.0)
        app.save_screenshot("jog.svg", str(HERE))
        for name, joint in (("above_cup", "j2"), ("above_plate", "j1")):
            client.request("jog_step", axis=joint, distance=0.1)
            await pilot.pause(1.5)
            client.request("waypoint_save", name=name)
        await pilot.press("f2")
        await pilot.pause(1.0)
        app.save_screenshot("waypoints.svg", str(HERE))
        await pilot.press("f3")
        await pilot.pause(0.5)
        await pilot.press("escape")
        await pilot.pause(1.0)
        app.save_screenshot("estop.svg", str(HERE))
        await pilot.press("ctrl+r")
        await pilot.pause(0.5)


def main() -> int:
    os.environ["RIGVID_HOME"] = tempfile.mkdtemp(prefix="rigvid-shots-")
    from rigvid.runtime.pendant.launch import connect, start_server

    proc = start_server("sim-xarm7", ["--miss-limit", "25"])
    client = connect("sim-xarm7")
    try:
        client.subscribe()
        asyncio.run(_drive(client))
    finally:
        client.request("shutdown")
        client.close()
        proc.wait(15)
    print(f"wrote {', '.join(p.name for p in sorted(HERE.glob('*.svg')))} in {HERE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
