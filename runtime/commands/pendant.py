"""``rigvid serve | pendant | status | jog | waypoint | estop | reset | speed | job``: the teach pendant and its twins.

``rigvid serve`` owns a robot (runtime/pendant/server.py); ``rigvid pendant`` is the full-screen UI
(it starts a server when none runs); every other command here is a scriptable twin of a pendant
action that talks to the same server over its socket and prints one JSON object with ``--json``.
Motions wait until the arm has stopped (``--no-wait`` returns at once).
"""
from __future__ import annotations

import json
import os
import time

from rigvid.drivers.errors import RigvidError
from rigvid.runtime.commands.robot_args import add_robot_arguments

#: A motion is waited for at most this long (s); a paused job is not a motion.
MOTION_TIMEOUT_S = 120.0


def _client_args(p) -> None:
    p.add_argument("--robot", default="sim-xarm7", help="robot whose server to talk to (default: sim-xarm7)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _wait_args(p) -> None:
    p.add_argument("--no-wait", action="store_true", help="return once the server accepted the command")


def register(sub) -> None:
    s = sub.add_parser("serve", help="own a robot and serve pendants and scripts on a local socket",
                       description="Open the robot, run its executive in real time in manual (teach) mode, and serve "
                       "`rigvid pendant` and the twin commands on a Unix-domain socket under $RIGVID_HOME/run/ "
                       "(docs/pendant.md). Runs until Ctrl-C, SIGTERM or `rigvid serve --stop`.")
    add_robot_arguments(s)
    s.add_argument("--miss-limit", type=int, help="consecutive deadline misses before a protective stop (default: the executive's)")
    s.add_argument("--stop", action="store_true", help="stop the robot's running server instead")
    s.set_defaults(func=serve_command)

    p = sub.add_parser("pendant", help="full-screen teach pendant (jog, waypoints, runs, e-stop)",
                       description="The teach pendant in the terminal (works over SSH). Connects to the robot's server, "
                       "or starts one (stopped again on exit). Esc is the e-stop on every screen; Ctrl+R resets.")
    add_robot_arguments(p)
    p.add_argument("--no-start", action="store_true", help="only connect; fail when no server runs")
    p.set_defaults(func=pendant_command)

    st = sub.add_parser("status", help="the robot's state from its server", description="One status snapshot from the robot's server.")
    _client_args(st)
    st.set_defaults(func=status_command)

    j = sub.add_parser("jog", help="jog one axis at teach speed (a step, or held for a time)",
                       description="Jog joint AXIS (j1..jN, DISTANCE in rad) or a Cartesian AXIS (x y z in m, rx ry rz in rad) "
                       "of the base or tool frame, at teach speed (tool <= 0.25 m/s) scaled by the speed override. "
                       "A step moves DISTANCE; --hold moves continuously for SECONDS (renewing the dead-man lease).")
    j.add_argument("axis", metavar="AXIS")
    j.add_argument("distance", nargs="?", type=float, metavar="DISTANCE", help="step length (rad or m), sign = direction")
    j.add_argument("--frame", choices=("base", "tool"), default="base", help="frame of a Cartesian jog (default base)")
    j.add_argument("--hold", type=float, metavar="SECONDS", help="continuous jog for SECONDS instead of a step")
    j.add_argument("--reverse", action="store_true", help="with --hold: jog in the negative direction")
    _client_args(j)
    j.set_defaults(func=jog_command)

    w = sub.add_parser("waypoint", help="save, list, go to, rename or delete waypoints", description="Waypoints of the robot, "
                       "kept by its server in $RIGVID_HOME/waypoints/ROBOT.json; `goto home` is the home configuration.")
    wsub = w.add_subparsers(dest="waypoint_command", metavar="ACTION", required=True)
    for name, args, help_ in (("save", ("name",), "save the current joints as NAME"), ("list", (), "list the waypoints"),
                              ("goto", ("name",), "joint move to NAME (or home)"), ("rename", ("old", "new"), "rename OLD to NEW"),
                              ("delete", ("name",), "delete NAME")):
        a = wsub.add_parser(name, help=help_, description=help_)
        for arg in args:
            a.add_argument(arg, metavar=arg.upper())
        _client_args(a)
        if name == "goto":
            _wait_args(a)
        a.set_defaults(func=waypoint_command)

    e = sub.add_parser("estop", help="e-stop the robot through its server", description="Category 1 stop: brake within the limits, then drives off.")
    e.add_argument("--reason", default="rigvid estop", help="recorded with the stop")
    _client_args(e)
    e.set_defaults(func=lambda args: _simple(args, "estop", reason=args.reason))

    r = sub.add_parser("reset", help="acknowledge a stop and hold the measured position", description="Reset after an e-stop, protective stop or fault.")
    _client_args(r)
    r.set_defaults(func=lambda args: _simple(args, "reset"))

    sp = sub.add_parser("speed", help="set the speed override (0-100 %%)", description="Speed override in percent for jogs, moves and jobs.")
    sp.add_argument("percent", type=float, metavar="PERCENT")
    _client_args(sp)
    sp.set_defaults(func=lambda args: _simple(args, "speed", percent=args.percent))

    jb = sub.add_parser("job", help="run a plan or the demo skill on the server; pause, resume, step, abort",
                        description="Jobs run on the robot's server at teach speed (manual mode).")
    jsub = jb.add_subparsers(dest="job_command", metavar="ACTION", required=True)
    start = jsub.add_parser("start", help="start PLAN, or the demo skill with --demo")
    start.add_argument("plan", nargs="?", metavar="PLAN")
    start.add_argument("--demo", action="store_true", help="the pour demo: its front end, then its plan")
    start.add_argument("--wait", action="store_true", help="wait until the job ends")
    _client_args(start)
    start.set_defaults(func=job_start_command)
    for name, help_ in (("pause", "pause the running job (or motion)"), ("resume", "resume it"), ("abort", "abort it (controlled stop)"),
                        ("status", "the job's state")):
        a = jsub.add_parser(name, help=help_)
        _client_args(a)
        a.set_defaults(func=lambda args, cmd=name: _simple(args, "job_status" if cmd == "status" else cmd))
    stp = jsub.add_parser("step", help="while paused: run for SECONDS, then pause again")
    stp.add_argument("seconds", nargs="?", type=float, default=0.5)
    _client_args(stp)
    stp.set_defaults(func=lambda args: _simple(args, "step", seconds=args.seconds))


# ---------------------------------------------------------------------- handlers
def serve_command(args) -> int:
    from rigvid.runtime.commands.robot_args import robot_options
    from rigvid.runtime.pendant.launch import connect
    from rigvid.runtime.pendant.server import serve

    if args.stop:
        with connect(args.robot) as client:
            client.request("shutdown")
        print(f"stopped the server for {args.robot}")
        return 0

    def ready(server) -> None:
        print(f"rigvid serve: {args.robot} on {server.socket_path} (pid {os.getpid()}); Ctrl-C stops it", flush=True)

    serve(args.robot, arm=args.arm, miss_limit=args.miss_limit, ready=ready, **robot_options(args))
    return 0


def pendant_command(args) -> int:
    from rigvid.runtime.commands.robot_args import robot_options
    from rigvid.runtime.pendant.app import run_pendant

    return run_pendant(args.robot, start=not args.no_start, serve_args=_serve_args(args, robot_options(args)))


def _serve_args(args, options: dict) -> list[str]:
    out = ["--arm", args.arm] if args.arm else []
    for key, value in options.items():
        out += [f"--{key.replace('_', '-')}", str(value)]
    return out


def status_command(args) -> int:
    from rigvid.runtime.pendant.launch import connect

    with connect(args.robot) as client:
        st = client.request("status")
    if args.json:
        print(json.dumps(st))
        return 0
    print(format_status(st))
    return 0


def format_status(st: dict) -> str:
    """A few lines for people: state, joints, tool, loop, fault."""
    lines = [f"{st['robot']}: {st['state']}" + (f" ({st['activity']})" if st["activity"] else "") + f" - {st['message']}"]
    lines.append("joints (rad): " + " ".join(f"{j['name']}={j['q']:+.4f}" for j in st["joints"]))
    p, rpy = st["tcp"]["position_m"], st["tcp"]["rpy_rad"]
    lines.append(f"tool (base frame): x {p[0]:.4f} y {p[1]:.4f} z {p[2]:.4f} m, rpy {rpy[0]:+.3f} {rpy[1]:+.3f} {rpy[2]:+.3f} rad")
    loop = st.get("loop") or {}
    lines.append(f"speed override {st['pendant_speed_override']:.0%}; loop {loop.get('rate_hz', '?')} Hz, jitter p99 "
                 f"{loop.get('jitter_p99_us', '?')} us, deadline misses {loop.get('deadline_misses', '?')}")
    if st.get("fault"):
        lines.append(f"FAULT: {st['fault']['what']}. Next: {st['fault']['next']}.")
    if st.get("job"):
        job = st["job"]
        lines.append(f"job {job['name']}: {job['state']} - {job['message']}")
    return "\n".join(lines)


def jog_command(args) -> int:
    from rigvid.runtime.pendant.launch import connect

    if (args.distance is None) == (args.hold is None):
        raise RigvidError("jog: give a DISTANCE for a step, or --hold SECONDS for a continuous jog")
    with connect(args.robot) as client:
        client.subscribe()
        if args.hold is None:
            client.request("jog_step", axis=args.axis, distance=args.distance, frame=args.frame)
        else:
            if not 0.0 < args.hold <= 30.0:
                raise RigvidError(f"--hold {args.hold}: give 0 < SECONDS <= 30")
            _hold(client, args)
        st = _wait_motion(client)
    return _motion_report(args, st)


def _hold(client, args) -> None:
    """Renew the dead-man lease every 0.1 s for ``args.hold`` seconds, as a held key would."""
    t_end = time.monotonic() + args.hold
    direction = -1.0 if args.reverse else 1.0
    while time.monotonic() < t_end:
        client.request("jog", axis=args.axis, direction=direction, frame=args.frame, lease_s=0.25)
        time.sleep(0.1)


def waypoint_command(args) -> int:
    from rigvid.runtime.pendant.launch import connect

    action = args.waypoint_command
    with connect(args.robot) as client:
        if action == "goto":
            client.subscribe()
            client.request("waypoint_goto", name=args.name)
            if args.no_wait:
                return _print(args, {"target": args.name, "accepted": True})
            return _motion_report(args, _wait_motion(client), target=args.name)
        if action == "rename":
            result = client.request("waypoint_rename", old=args.old, new=args.new)
        elif action == "list":
            result = client.request("waypoint_list")
        else:
            result = client.request(f"waypoint_{action}", name=args.name)
    if not args.json and action == "list":
        for wp in result["waypoints"]:
            p = [row[3] for row in wp["T_base_tcp"][:3]]
            print(f"{wp['name']:20s} tool at {p[0]:.4f} {p[1]:.4f} {p[2]:.4f} m; q {[round(v, 4) for v in wp['q']]}")
        print(f"({len(result['waypoints'])} waypoints in {result['file']})")
        return 0
    return _print(args, result, f"{action}: {result.get('name', '')}")


def job_start_command(args) -> int:
    from rigvid.runtime.pendant.launch import connect

    if bool(args.plan) == bool(args.demo):
        raise RigvidError("job start: give PLAN or --demo")
    with connect(args.robot) as client:
        client.subscribe()
        result = client.request("job_start", **({"demo": True} if args.demo else {"plan": args.plan}))
        if not args.wait:
            return _print(args, result, f"job {result['name']}: {result['state']}")
        st = client.wait_status(lambda s: s.get("job") and s["job"]["state"] in ("done", "failed", "aborted"), timeout_s=3600.0)
    job = st["job"]
    _print(args, {**job, "robot_state": st["state"]}, f"job {job['name']}: {job['state']} - {job['message']}")
    return 0 if job["state"] == "done" else 1


def _simple(args, cmd: str, **kwargs) -> int:
    from rigvid.runtime.pendant.launch import connect

    with connect(args.robot) as client:
        result = client.request(cmd, **kwargs)
    return _print(args, {"command": cmd, **result}, f"{cmd}: ok" + (f" {result}" if result else ""))


def _wait_motion(client) -> dict:
    time.sleep(0.2)  # let the server's next snapshots reflect the command
    return client.wait_status(lambda s: s["activity"] is None and s["jog"] is None and s["state"] not in ("moving", "executing"),
                              timeout_s=MOTION_TIMEOUT_S)


def _motion_report(args, st: dict, **extra) -> int:
    report = {**extra, "state": st["state"], "message": st["message"], "q": [j["q"] for j in st["joints"]],
              "tcp_position_m": st["tcp"]["position_m"], "fault": st["fault"]}
    _print(args, report, format_status(st))
    return 0 if st["state"] == "idle" else 1


def _print(args, result: dict, text: str | None = None) -> int:
    print(json.dumps(result) if args.json else (text if text is not None else json.dumps(result)))
    return 0
