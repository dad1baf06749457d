"""``rigvid pendant``: the teach pendant in the terminal (Textual), a client of the robot's server.

The UI never waits for the robot: requests are sent without blocking (errors come back as
notifications) and the live panel redraws from the newest status the server pushed. Keys:

* everywhere: Esc e-stop (priority: it works whatever has focus), Ctrl+R reset, F1-F4 screens, Ctrl+Q quit;
* jog screen: up/down choose the axis, left/right (or -/+) jog it, m joint/base/tool mode, s step size
  (continuous = hold the key: each auto-repeat renews the server's dead-man lease), [ and ] speed
  override, h home, f freedrive. Losing focus (another screen, the terminal window) stops a jog.
"""
from __future__ import annotations

import shlex
import subprocess
import sys
import threading

import numpy as np
from textual import events, work
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal
from textual.css.query import NoMatches
from textual.widget import Widget
from textual.widgets import Button, DataTable, Footer, Input, Log, Static, TabbedContent, TabPane

from rigvid.runtime.pendant.jog import CARTESIAN_AXES

MODES = ("joint", "base", "tool")
#: Step sizes: None = continuous (hold to run); else (m for translations, rad for joints and rotations).
STEPS = (None, (0.01, np.radians(5.0)), (0.001, np.radians(1.0)), (0.0001, np.radians(0.1)))
#: First press of a held key: long enough to bridge the keyboard's auto-repeat delay (typically 0.25-0.5 s).
FIRST_LEASE_S = 0.5
#: Each auto-repeat renews for this long; a released key stops the arm within it.
REPEAT_LEASE_S = 0.25
_STATE_STYLE = {"idle": "green", "moving": "cyan", "executing": "cyan", "backtracking": "cyan", "paused": "yellow", "holding": "yellow",
                "protective_stop": "bold red", "fault": "bold red", "estop": "bold white on red"}


def _step_text(step) -> str:
    return "continuous (hold key)" if step is None else f"{step[0] * 1e3:g} mm / {np.degrees(step[1]):g} deg"


class JogPad(Widget, can_focus=True):
    """Takes the jog keys while focused; losing focus stops any jog."""

    BINDINGS = [
        Binding("up", "axis(-1)", "axis up"), Binding("down", "axis(1)", "axis down"),
        Binding("left", "jog(-1)", "jog -"), Binding("right", "jog(1)", "jog +"),
        Binding("minus", "jog(-1)", "jog -", show=False), Binding("plus,equals_sign", "jog(1)", "jog +", show=False),
        Binding("m", "mode", "mode"), Binding("s", "step_size", "step"),
        Binding("left_square_bracket", "speed(-10)", "speed -"), Binding("right_square_bracket", "speed(10)", "speed +"),
        Binding("h", "home", "home"), Binding("f", "freedrive", "freedrive"),
    ]

    def action_axis(self, delta: int) -> None:
        self.app.select_axis(delta)

    def action_jog(self, direction: int) -> None:
        self.app.jog(direction)

    def action_mode(self) -> None:
        self.app.cycle_mode()

    def action_step_size(self) -> None:
        self.app.cycle_step()

    def action_speed(self, delta: int) -> None:
        self.app.change_speed(delta)

    def action_home(self) -> None:
        self.app.send("home")

    def action_freedrive(self) -> None:
        self.app.send("freedrive", on=True)

    def on_blur(self, event: events.Blur) -> None:
        self.app.stop_jog()

    def render(self) -> str:
        return self.app.jog_text()


class PendantApp(App):
    TITLE = "rigvid pendant"
    CSS = """
    #banner { width: 1fr; height: 3; padding: 0 1; border: round $accent; }
    #fault { height: auto; padding: 0 1; color: $text; }
    #fault.active { background: $error 40%; border: heavy $error; }
    #estop-button { width: 16; }
    JogPad { height: 8; border: round $secondary; padding: 0 1; }
    JogPad:focus { border: heavy $success; }
    #joints { height: auto; }
    #wp-table { height: 10; }
    .row { height: auto; }
    .row Button { margin: 0 1 0 0; }
    #job { height: auto; padding: 1 0; }
    #calib-log { height: 12; }
    """
    BINDINGS = [
        Binding("escape", "estop", "E-STOP", priority=True),
        Binding("ctrl+r", "reset", "reset", priority=True),
        Binding("f1", "show('jog')", "jog"), Binding("f2", "show('waypoints')", "waypoints"),
        Binding("f3", "show('run')", "run"), Binding("f4", "show('calibration')", "calibration"),
    ]

    def __init__(self, client, robot: str):
        super().__init__()
        self.client, self.robot = client, robot
        self.mode = "joint"
        self.axis = 0
        self.step_index = 0
        self.last_error = ""
        self._jog_key = None  # (axis, direction, mode) of the jog being held, for lease renewal
        self._status: dict | None = None
        self._wp_names: list[str] = []

    # ------------------------------------------------------------------ layout
    def compose(self) -> ComposeResult:
        with Horizontal(classes="row"):
            yield Static("connecting ...", id="banner")
            yield Button("E-STOP (Esc)", id="estop-button", variant="error")
        yield Static("", id="fault")
        with TabbedContent(initial="jog", id="tabs"):
            with TabPane("Jog [F1]", id="jog"):
                yield Static("", id="joints")
                yield JogPad(id="jogpad")
            with TabPane("Waypoints [F2]", id="waypoints"):
                yield DataTable(id="wp-table", cursor_type="row")
                yield Input(placeholder="waypoint name (save, or new name for rename)", id="wp-name")
                with Horizontal(classes="row"):
                    yield Button("Save here", id="wp-save", variant="primary")
                    yield Button("Go to", id="wp-goto")
                    yield Button("Rename to", id="wp-rename")
                    yield Button("Delete", id="wp-delete", variant="warning")
                    yield Button("Home", id="wp-home")
            with TabPane("Run [F3]", id="run"):
                yield Input(placeholder="plan file (plan.json)", id="plan-path")
                with Horizontal(classes="row"):
                    yield Button("Start plan", id="job-plan", variant="primary")
                    yield Button("Demo skill", id="job-demo")
                    yield Button("Pause", id="job-pause")
                    yield Button("Resume", id="job-resume")
                    yield Button("Step 0.5 s", id="job-step")
                    yield Button("Abort", id="job-abort", variant="warning")
                yield Static("no job", id="job")
            with TabPane("Calibration [F4]", id="calibration"):
                yield Static("Runs the calibration commands as child processes. They open the robot themselves: on a "
                             "simulated robot a calibration scene of its own, on hardware stop this server first.", id="calib-help")
                yield Input(value="calib-samples", placeholder="sample folder", id="calib-dir")
                with Horizontal(classes="row"):
                    yield Button("Collect", id="calib-collect", variant="primary")
                    yield Button("Solve (hand-eye)", id="calib-solve")
                    yield Button("Verify", id="calib-verify")
                yield Log(id="calib-log")
        yield Footer()

    def on_mount(self) -> None:
        self._ui_thread = threading.get_ident()
        self.query_one(DataTable).add_columns("waypoint", "tool x, y, z (mm)")
        self.query_one(JogPad).focus()
        self.set_interval(0.1, self.refresh_status)

    # ------------------------------------------------------------------ talking to the server
    def send(self, cmd: str, **args) -> None:
        """Fire and forget: a refused command comes back as a notification, the UI never waits."""
        try:
            fut = self.client.send(cmd, **args)
        except Exception as exc:  # noqa: BLE001 - the server is gone: say so, keep the UI alive
            self._error(str(exc))
            return
        fut.add_done_callback(self._on_reply)

    def _on_reply(self, fut) -> None:
        exc = fut.exception()
        if exc is None:
            return
        if threading.get_ident() == self._ui_thread:  # answered before the callback was attached
            self._error(str(exc))
        else:
            self.call_from_thread(self._error, str(exc))

    def _error(self, message: str) -> None:
        self.last_error = message
        self.notify(message, severity="error", timeout=6)

    def action_estop(self) -> None:
        self.send("estop", reason="pendant e-stop key")
        self._jog_key = None

    def action_reset(self) -> None:
        self.send("reset")

    def action_show(self, tab: str) -> None:
        self.query_one(TabbedContent).active = tab
        if tab == "jog":
            self.query_one(JogPad).focus()

    def on_tabbed_content_tab_activated(self, event: TabbedContent.TabActivated) -> None:
        if event.pane.id != "jog":
            self.stop_jog()

    def on_app_blur(self, event: events.AppBlur) -> None:
        self.stop_jog()  # the terminal lost focus: nobody is holding the key any more

    # ------------------------------------------------------------------ jog
    def axes(self) -> tuple[str, ...]:
        if self.mode == "joint":
            n = len(self._status["joints"]) if self._status else 7
            return tuple(f"j{i + 1}" for i in range(n))
        return CARTESIAN_AXES

    def select_axis(self, delta: int) -> None:
        self.stop_jog()
        self.axis = (self.axis + delta) % len(self.axes())
        self.query_one(JogPad).refresh()

    def cycle_mode(self) -> None:
        self.stop_jog()
        self.mode = MODES[(MODES.index(self.mode) + 1) % len(MODES)]
        self.axis = min(self.axis, len(self.axes()) - 1)
        self.query_one(JogPad).refresh()

    def cycle_step(self) -> None:
        self.stop_jog()
        self.step_index = (self.step_index + 1) % len(STEPS)
        self.query_one(JogPad).refresh()

    def change_speed(self, delta: int) -> None:
        current = round((self._status or {}).get("pendant_speed_override", 0.25) * 100)
        self.send("speed", percent=float(min(100, max(0, current + delta))))

    def jog(self, direction: int) -> None:
        axis = self.axes()[self.axis]
        frame = "base" if self.mode == "joint" else self.mode
        step = STEPS[self.step_index]
        if step is not None:
            distance = step[1] if axis.startswith("j") or axis.startswith("r") else step[0]
            self.send("jog_step", axis=axis, distance=direction * distance, frame=frame)
            return
        key = (axis, direction, frame)
        lease = REPEAT_LEASE_S if key == self._jog_key else FIRST_LEASE_S
        self._jog_key = key
        self.send("jog", axis=axis, direction=direction, frame=frame, lease_s=lease)

    def stop_jog(self) -> None:
        if self._jog_key is not None:
            self._jog_key = None
            self.send("jog_stop")

    def jog_text(self) -> str:
        axes = self.axes()
        st = self._status or {}
        speed = st.get("pendant_speed_override", 0.25)
        teach = (st.get("safety") or {}).get("teach_speed_m_s", 0.25)
        fd = st.get("freedrive") or {}
        return (f"mode [b]{self.mode}[/b] (m)   axis [b]{axes[self.axis]}[/b] (up/down)   step [b]{_step_text(STEPS[self.step_index])}[/b] (s)\n"
                f"jog with left/right; speed override [b]{speed:.0%}[/b] ([ ]) of the teach speed {teach * 1e3:.0f} mm/s\n"
                f"h home   f freedrive ({'available' if fd.get('available') else 'unavailable: ' + fd.get('why', '')})\n"
                "Esc E-STOP   Ctrl+R reset   releasing the key stops the arm")

    # ------------------------------------------------------------------ buttons
    def on_button_pressed(self, event: Button.Pressed) -> None:
        bid = event.button.id
        name = self.query_one("#wp-name", Input).value.strip()
        selected = self._selected_waypoint()
        actions = {
            "estop-button": lambda: self.action_estop(),
            "wp-save": lambda: self.send("waypoint_save", name=name),
            "wp-goto": lambda: self.send("waypoint_goto", name=selected or name),
            "wp-rename": lambda: self.send("waypoint_rename", old=selected, new=name),
            "wp-delete": lambda: self.send("waypoint_delete", name=selected or name),
            "wp-home": lambda: self.send("home"),
            "job-plan": lambda: self.send("job_start", plan=self.query_one("#plan-path", Input).value.strip()),
            "job-demo": lambda: self.send("job_start", demo=True),
            "job-pause": lambda: self.send("pause"),
            "job-resume": lambda: self.send("resume"),
            "job-step": lambda: self.send("step", seconds=0.5),
            "job-abort": lambda: self.send("abort"),
            "calib-collect": lambda: self.calibrate("collect"),
            "calib-solve": lambda: self.calibrate("handeye"),
            "calib-verify": lambda: self.calibrate("verify"),
        }
        if bid in actions:
            actions[bid]()

    def _selected_waypoint(self) -> str | None:
        table = self.query_one(DataTable)
        if table.row_count == 0 or not self._wp_names:
            return None
        return self._wp_names[min(table.cursor_row, len(self._wp_names) - 1)]

    def calibration_argv(self, action: str) -> list[str]:
        folder = self.query_one("#calib-dir", Input).value.strip() or "calib-samples"
        base = [sys.executable, "-m", "rigvid.runtime.cli", "calibrate", action]
        robot = ["--robot", self.robot, "--camera", "side"]
        if action == "collect":
            return base + robot + ["--out", folder]
        if action == "handeye":
            return base + [folder, "--mode", "eye-to-hand", "--out", f"{folder}/calib.yaml"]
        return base + robot + ["--calib", f"{folder}/calib.yaml"]

    @work(thread=True, exclusive=True, group="calibration")
    def calibrate(self, action: str) -> None:
        argv = self.calibration_argv(action)
        log = self.query_one(Log)
        self.call_from_thread(log.write_line, "$ " + shlex.join(argv[1:]))
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for line in proc.stdout:
            self.call_from_thread(log.write_line, line.rstrip())
        self.call_from_thread(log.write_line, f"[exit code {proc.wait()}]")

    # ------------------------------------------------------------------ live panel
    def refresh_status(self) -> None:
        try:
            self._refresh_status()
        except NoMatches:  # the app is closing: its widgets are gone
            pass

    def _refresh_status(self) -> None:
        st = self.client.status
        if self.client.closed:
            self.query_one("#banner", Static).update("[bold white on red] SERVER UNREACHABLE [/] use the robot's hardware e-stop; "
                                                     "restart `rigvid serve`")
            return
        if st is None:
            return
        self._status = st
        self.query_one("#banner", Static).update(self.banner_text(st))
        fault = self.query_one("#fault", Static)
        if st.get("fault"):
            f = st["fault"]
            fault.update(f"[b]{f['what']}[/b]\nnext: {f['next']}\n[dim]{f['detail']}[/dim]")
            fault.add_class("active")
        else:
            last = (st.get("safety") or {}).get("last")
            fault.update(f"[dim]{st['message']}[/dim]" + (f"   [dim]last safety check: {last['message']}[/dim]" if last else ""))
            fault.remove_class("active")
        self.query_one("#joints", Static).update(self.joints_text(st))
        self.query_one(JogPad).refresh()
        self._refresh_waypoints(st)
        self.query_one("#job", Static).update(self.job_text(st))

    def banner_text(self, st: dict) -> str:
        style = _STATE_STYLE.get(st["state"], "white")
        loop = st.get("loop") or {}
        activity = f" ({st['activity']})" if st.get("activity") else ""
        safety = st.get("safety") or {}
        return (f"[b]{st['robot']}[/b]  [{style}] {st['state'].upper()}{activity} [/]  speed {st['pendant_speed_override']:.0%}  "
                f"loop {loop.get('rate_hz', '?')} Hz, jitter p99 {loop.get('jitter_p99_us', '?')} us, misses {loop.get('deadline_misses', '?')}  "
                f"safety {safety.get('mode', '?')} <= {safety.get('tcp_speed_limit_m_s', 0) * 1e3:.0f} mm/s")

    def joints_text(self, st: dict) -> str:
        rows = []
        for i, j in enumerate(st["joints"]):
            lo, hi, q = j["q_min"], j["q_max"], j["q"]
            frac = 0.5 if lo is None or hi is None else (q - lo) / (hi - lo)
            n = 24
            k = int(np.clip(frac, 0, 1) * (n - 1))
            bar = "-" * k + "|" + "-" * (n - 1 - k)
            near = lo is not None and hi is not None and min(q - lo, hi - q) < np.radians(10)
            mark = ">" if self.mode == "joint" and i == self.axis else " "
            rng = "" if lo is None else f"[{np.degrees(lo):7.1f} {bar} {np.degrees(hi):6.1f}]"
            rows.append(f"{mark} {j['name']:8s} {np.degrees(q):+8.2f} deg {rng}" + (" [yellow]near limit[/]" if near else ""))
        p, rpy = st["tcp"]["position_m"], st["tcp"]["rpy_rad"]
        g = st.get("gripper")
        grip = "none" if g is None else (g.get("error") or f"{g['width_m'] * 1e3:.1f} mm" + (" holding" if g["grasped"] else ""))
        rows.append(f"tool in base: x {p[0] * 1e3:8.1f}  y {p[1] * 1e3:8.1f}  z {p[2] * 1e3:8.1f} mm   "
                    f"roll {np.degrees(rpy[0]):+7.1f}  pitch {np.degrees(rpy[1]):+7.1f}  yaw {np.degrees(rpy[2]):+7.1f} deg   gripper {grip}")
        return "\n".join(rows)

    def _refresh_waypoints(self, st: dict) -> None:
        names = st.get("waypoints", [])
        if names == self._wp_names:
            return
        self._wp_names = list(names)
        table = self.query_one(DataTable)
        table.clear()
        for name in names:
            table.add_row(name, "")
        self._fill_waypoint_poses()

    @work(thread=True, exclusive=True, group="waypoints")
    def _fill_waypoint_poses(self) -> None:
        try:
            listing = self.client.request("waypoint_list")
        except Exception:  # noqa: BLE001 - the names are shown anyway
            return
        poses = {wp["name"]: [row[3] * 1e3 for row in wp["T_base_tcp"][:3]] for wp in listing["waypoints"]}
        self.call_from_thread(self._show_poses, poses)

    def _show_poses(self, poses: dict) -> None:
        table = self.query_one(DataTable)
        table.clear()
        for name in self._wp_names:
            p = poses.get(name)
            table.add_row(name, "" if p is None else f"{p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}")

    def job_text(self, st: dict) -> str:
        job = st.get("job")
        if not job:
            return "no job: enter a plan file and Start plan, or Demo skill"
        frac = st["plan_time_s"] / st["plan_duration_s"] if st.get("plan_duration_s") else 0.0
        n = 30
        bar = "#" * int(n * min(max(frac, 0.0), 1.0))
        return (f"job [b]{job['name']}[/b]: {job['state']}  step {job['step_index']}/{job['steps']} {job['step']}\n"
                f"[{bar:<{n}}] {st['plan_time_s']:.1f} / {st['plan_duration_s']:.1f} s  at {job['speed']:.0%} speed (teach-speed capped)\n"
                f"{job['message']}")


def run_pendant(robot: str, start: bool = True, serve_args: list[str] = ()) -> int:
    """Connect to (or start) the robot's server and run the pendant; a server it started is stopped on exit."""
    from rigvid.runtime.pendant.launch import connect, start_server
    from rigvid.runtime.pendant.protocol import ServerUnavailable

    started = None
    try:
        client = connect(robot)
    except ServerUnavailable:
        if not start:
            raise
        print(f"starting a server for {robot} ...", file=sys.stderr, flush=True)
        started = start_server(robot, list(serve_args))
        client = connect(robot)
    try:
        client.subscribe()
        PendantApp(client, robot).run()
    finally:
        if started is not None and not client.closed:
            client.request("shutdown")
        client.close()
        if started is not None:
            started.wait(10)
    return 0
