"""The teach pendant: one server process owns a robot's executive; the TUI and the CLI twins are its clients.

``rigvid serve --robot R`` (server.py) opens the robot, runs its executive in real time and listens on
a Unix-domain socket (paths.py) for JSON-lines requests (protocol.py). ``rigvid pendant`` (app.py) and
``rigvid status | jog | waypoint | estop | reset | speed | job`` (runtime/commands/pendant.py) connect to it,
so a slow terminal or a crashed UI never touches the control loop. docs/pendant.md has the whole picture.
"""
