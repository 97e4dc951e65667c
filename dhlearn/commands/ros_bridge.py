"""``dhlearn ros-bridge``: the ROS 1 node between ROS topics and the microcontroller."""

from __future__ import annotations

import argparse
import sys
import threading
import time

from dhlearn.config import ConfigError, load_robot_config
from dhlearn.ros import RosUnavailable, require_ros

NAME = "ros-bridge"
HELP = "ROS 1 node: /joint_states from the MCU, joint targets and Cartesian goals to it (docs/ros.md)"
DESCRIPTION = """\
Connect to the microcontroller (handshake on the robot's limits), then publish its joint states
on /joint_states and take JointTrajectory targets (~joint_command), PointStamped / PoseStamped
goals (~goal_point, ~goal_pose; reached by IK or by a policy), e-stop (~estop) and the Trigger
services ~enable ~disable ~estop ~clear. Faults, NACKs and refused messages go to /diagnostics.
Needs ROS 1 (Debian's ros-core, python3-rospy, ...; see docs/ros.md) and a running roscore
(ROS_MASTER_URI). ROS remapping arguments (name:=other, __name:=...) are passed to rospy.

examples:
  dhlearn ros-bridge --port /dev/ttyACM0 --enable
  roslaunch launch/dhlearn.launch                          # sim MCU + robot_state_publisher + bridge
  dhlearn ros-bridge --port socket://127.0.0.1:5760 --goal-mode policy --policy mypkg.policies:make
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", required=True, help="serial device (/dev/ttyACM0), pty path or pyserial URL (socket://HOST:PORT)")
    p.add_argument("--robot", default="paper6r", help="robot name or YAML path (default: paper6r)")
    p.add_argument("--goal-mode", choices=("ik", "policy"), default="ik", help="how Cartesian goals are reached (default: ik)")
    p.add_argument("--policy", metavar="FILE", help="policy for --goal-mode policy: an exported policy file, or module:factory")
    p.add_argument("--enable", nargs="?", const="true", default="false", type=_bool, metavar="true|false",
                   help="enable the MCU after the handshake (default: false, wait for the ~enable service)")
    p.add_argument("--connect-timeout", type=float, default=0.0, metavar="S",
                   help="keep trying to open the port and handshake for up to S seconds (a simulator or board still starting)")
    p.add_argument("--rate", type=float, metavar="HZ", help="control ticks per second (default: the config's control rate)")
    p.add_argument("--baudrate", type=int, default=1_000_000, help="UART baud rate (ignored by USB CDC, ptys, sockets)")
    p.add_argument("--timeout", type=float, default=1.0, help="seconds to wait for MCU answers (default 1.0)")
    p.add_argument("--key", metavar="FILE", help="signing key file, if the MCU requires signed frames")
    p.add_argument("--node-name", default="dhlearn_bridge", help="ROS node name (default dhlearn_bridge)")
    p.add_argument("ros_args", nargs="*", metavar="NAME:=VALUE", help="ROS remapping arguments (roslaunch adds __name:=, __log:=)")


def _bool(text: str) -> bool:
    t = text.strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def run(args: argparse.Namespace) -> int:
    def fail(msg: str, code: int = 1) -> int:
        print(f"dhlearn ros-bridge: {msg}", file=sys.stderr)
        return code

    try:
        require_ros()
    except RosUnavailable as e:
        return fail(str(e))
    try:
        cfg = load_robot_config(args.robot)
    except (ConfigError, OSError) as e:
        return fail(str(e), 2)
    import math

    for name, v, lo in (("--rate", args.rate, 0.0), ("--timeout", args.timeout, 0.0), ("--connect-timeout", args.connect_timeout, -1e-9)):
        if v is not None and not (math.isfinite(v) and v > lo and v <= 3600):
            return fail(f"{name} must be a finite number of {'Hz' if name == '--rate' else 's'} in range, got {v!r}", 2)
    key = None
    if args.key is not None:
        from dhlearn.protocol.signing import KeyError_, load_key

        try:
            key = load_key(args.key)
        except KeyError_ as e:
            return fail(str(e), 2)
    bad = [a for a in args.ros_args if ":=" not in a]
    if bad:
        return fail(f"unexpected arguments {bad} (only ROS remappings NAME:=VALUE may follow the options)", 2)
    if args.goal_mode == "policy" and not args.policy:
        return fail("--goal-mode policy needs --policy FILE", 2)

    # lazy: ROS stays out of `dhlearn --help`
    import rosgraph
    import rospy

    if not rosgraph.is_master_online():
        return fail(f"no ROS master at {rosgraph.get_master_uri()} (start roscore, or set ROS_MASTER_URI)")

    # lazy: numpy stays out of `dhlearn --help`
    from dhlearn.protocol.client import McuClient, McuError
    from dhlearn.ros.bridge import RosBridge
    from dhlearn.ros.goals import IkGoalHandler, PolicyGoalHandler, load_policy

    if args.goal_mode == "policy":
        try:
            handler = PolicyGoalHandler(load_policy(args.policy, cfg))
        except Exception as e:  # noqa: BLE001 - any loader failure is reported, nothing moves
            return fail(f"cannot load policy {args.policy!r}: {e}", 2)
    else:
        # lazy: torch stays out of `dhlearn --help`
        from dhlearn.robot import Robot

        handler = IkGoalHandler(Robot(cfg))

    # lazy: numpy stays out of `dhlearn --help`
    from dhlearn.protocol.client import McuLinkError

    deadline = time.monotonic() + max(args.connect_timeout, 0.0)
    while True:
        try:
            client = McuClient(args.port, timeout=args.timeout, baudrate=args.baudrate, key=key)
            break
        except McuLinkError as e:
            if time.monotonic() >= deadline:
                return fail(str(e))
            time.sleep(0.2)
    try:
        # lazy: numpy stays out of `dhlearn --help`
        from dhlearn.protocol.client import McuTimeoutError

        while True:  # a simulator or a board still booting may miss the first HELLO
            try:
                info = client.handshake(cfg)
                break
            except McuTimeoutError:
                if time.monotonic() >= deadline:
                    raise
        rospy.init_node(args.node_name, argv=[sys.argv[0], *args.ros_args])
        # keep the session alive while ROS starts (the MCU ends an idle session after its watchdog)
        client.heartbeat()
        rospy.loginfo(f"MCU on {args.port}: firmware {info.fw_major}.{info.fw_minor}.{info.fw_patch}, "
                      f"{info.n_joints} joints, state stream {info.state_rate_hz} Hz, watchdog {info.watchdog_ms} ms")
        bridge = RosBridge(client, cfg, handler, rate_hz=args.rate)
        if args.enable:
            def _enable() -> None:
                ok, msg = bridge.core.request("enable", timeout=5.0)
                (rospy.loginfo if ok else rospy.logerr)(f"--enable: {msg}")

            threading.Thread(target=_enable, daemon=True).start()
        return bridge.spin()
    except McuError as e:
        return fail(str(e))
    finally:
        client.close()  # sends DISABLE if this bridge enabled the arm
