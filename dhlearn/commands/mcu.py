"""``dhlearn mcu``: talk to a microcontroller (or ``dhlearn mcu-sim``) by hand."""

from __future__ import annotations

import argparse
import math
import sys
import time

from dhlearn.config import ConfigError, load_robot_config
from dhlearn.protocol.messages import FaultFlags, StatusFlags

NAME = "mcu"
HELP = "talk to the microcontroller by hand: status, enable, disable, move, estop, clear, gripper"
DESCRIPTION = """\
Open the MCU link (a device path, a pty path or socket://HOST:PORT), open a session (HELLO:
protocol version, joint count and the robot config's limits hash must match) and run one
action. Motion actions (move, gripper) enable the MCU, stream the target until it is reached and
end the session (the MCU holds and disables the arm); without commands the MCU's session
watchdog trips a few control periods after `enable`. Every number is checked before the port
is opened. `status` does not end another host's session: it only reads the state then.

examples:
  dhlearn mcu status --port /dev/ttyACM0
  dhlearn mcu move 0 -30 -20 0 45 0 --deg --port /dev/pts/3
  dhlearn mcu gripper 0.04 --port socket://127.0.0.1:5760
  dhlearn mcu estop --port /dev/pts/3 ; dhlearn mcu clear --port /dev/pts/3
  dhlearn mcu status --port socket://robot:5760 --key ~/.config/dhlearn/mcu.key
"""

MAX_TIMEOUT_S = 60.0  # s: longer answer timeouts are a typo, not a slow link
MAX_TIME_S = 3600.0  # s: --max-time / --hold
MAX_RATE_HZ = 1000.0  # Hz: --rate (the simulator's servo tick)

ACTIONS = ("status", "enable", "disable", "move", "estop", "clear", "gripper")


def add_arguments(p: argparse.ArgumentParser) -> None:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--port", required=True, metavar="PATH",
                        help="serial device, pty path, or pyserial URL such as socket://127.0.0.1:5760")
    common.add_argument("--robot", default="paper6r", help="robot name or YAML path (default: paper6r)")
    common.add_argument("--timeout", type=float, default=0.5, metavar="S", help="answer timeout (default 0.5 s)")
    common.add_argument("--baud", type=int, default=1_000_000, help="UART baud rate (ignored by USB CDC / pty / socket)")
    common.add_argument("--key", metavar="FILE", help="signing key file, if the MCU requires signed frames")
    sub = p.add_subparsers(dest="action", metavar="<action>", required=True)
    st = sub.add_parser("status", parents=[common], help="INFO, handshake verdict and one JOINT_STATE")
    st.add_argument("--hello", action="store_true",
                    help="send HELLO even if another host's session is open (that ends it: the arm stops)")
    e = sub.add_parser("enable", parents=[common], help="ENABLE (the watchdog trips unless commands follow)")
    e.add_argument("--hold", type=float, default=0.0, metavar="S", help="keep the MCU enabled for S seconds (heartbeats)")
    sub.add_parser("disable", parents=[common], help="DISABLE")
    m = sub.add_parser("move", parents=[common], help="move the joints to Q (rad; --deg for degrees)")
    m.add_argument("q", type=float, nargs="+", metavar="Q", help="one target per joint")
    m.add_argument("--deg", action="store_true", help="targets are in degrees")
    m.add_argument("--tol", type=float, default=1e-3, metavar="RAD", help="arrival tolerance (default 1e-3 rad)")
    m.add_argument("--max-time", type=float, default=15.0, metavar="S", help="give up after S seconds (default 15)")
    m.add_argument("--rate", type=float, default=50.0, metavar="HZ", help="command rate while moving (default 50)")
    sub.add_parser("estop", parents=[common], help="ESTOP (latches until clear)")
    sub.add_parser("clear", parents=[common], help="CLEAR latched faults (watchdog, e-stop)")
    g = sub.add_parser("gripper", parents=[common], help="set the gripper opening (m; --mm for millimetres)")
    g.add_argument("opening", type=float, help="opening")
    g.add_argument("--mm", action="store_true", help="opening in millimetres")
    g.add_argument("--max-time", type=float, default=5.0, metavar="S", help="give up after S seconds (default 5)")


def _flags(value, enum_cls) -> str:  # type: ignore[no-untyped-def]
    names = [f.name for f in enum_cls if f.value and (int(value) & f.value) == f.value]
    return "|".join(n for n in names if n) or "-"


def _print_state(st) -> None:  # type: ignore[no-untyped-def]

    q = ", ".join(f"{v:+.4f}" for v in st.positions)
    qdeg = ", ".join(f"{math.degrees(v):+.2f}" for v in st.positions)
    qd = ", ".join(f"{v:+.3f}" for v in st.velocities)
    print(f"state     {st.state.name}   faults {_flags(st.faults, FaultFlags)}   status {_flags(st.status, StatusFlags)}")
    print(f"q (rad)   [{q}]")
    print(f"q (deg)   [{qdeg}]")
    print(f"qd (rad/s)[{qd}]")
    print(f"gripper   {st.gripper * 1000:.1f} mm   t_mcu {st.t_us / 1e6:.3f} s   "
          f"last target counter {st.last_target_counter}   MCU rx dropped {st.rx_dropped}")


def _heartbeat_for(mcu, seconds: float) -> None:  # type: ignore[no-untyped-def]

    end = time.monotonic() + seconds
    while time.monotonic() < end:
        mcu.heartbeat()
        mcu.poll()
        time.sleep(0.02)


def _finite(name: str, v: float, lo: float, hi: float, *, lo_open: bool = False) -> None:
    if not math.isfinite(v) or v < lo or v > hi or (lo_open and v == lo):
        rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
        raise ValueError(f"{name} must be a finite number in {rng}, got {v!r}")


def check_arguments(args: argparse.Namespace, cfg) -> None:  # type: ignore[no-untyped-def]
    """Every numeric option, before the port is opened (raises ValueError naming the option)."""
    from dhlearn.protocol._generated import GRIPPER_TOLERANCE_M, RANGE_TOLERANCE_RAD

    _finite("--timeout", args.timeout, 0.0, MAX_TIMEOUT_S, lo_open=True)
    if not 1 <= args.baud <= 100_000_000:
        raise ValueError(f"--baud must be 1..100000000, got {args.baud}")
    if args.action == "enable":
        _finite("--hold", args.hold, 0.0, MAX_TIME_S)
    if args.action == "move":
        _finite("--tol", args.tol, 0.0, 1.0, lo_open=True)
        _finite("--max-time", args.max_time, 0.0, MAX_TIME_S, lo_open=True)
        _finite("--rate", args.rate, 1.0, MAX_RATE_HZ)
        if len(args.q) != cfg.n_joints:
            raise ValueError(f"{cfg.name} has {cfg.n_joints} joints, got {len(args.q)} values")
        q = [math.radians(v) if args.deg else v for v in args.q]
        for i, (v, lo, hi, name) in enumerate(zip(q, cfg.lower, cfg.upper, cfg.joint_names)):
            if not math.isfinite(v):
                raise ValueError(f"target {i} ({name}) is not finite: {args.q[i]!r}")
            if v < lo - RANGE_TOLERANCE_RAD or v > hi + RANGE_TOLERANCE_RAD:
                raise ValueError(f"target {i} ({name}) = {v:.4f} rad is outside its limits [{lo:.4f}, {hi:.4f}] rad "
                                 f"by more than the MCU's margin ({RANGE_TOLERANCE_RAD} rad)")
    if args.action == "gripper":
        _finite("--max-time", args.max_time, 0.0, MAX_TIME_S, lo_open=True)
        g = args.opening / 1000.0 if args.mm else args.opening
        _finite("gripper opening (m)", g, -GRIPPER_TOLERANCE_M, cfg.gripper.max_opening + GRIPPER_TOLERANCE_M)


def run(args: argparse.Namespace) -> int:
    # lazy: numpy stays out of `dhlearn --help`
    import numpy as np

    from dhlearn.protocol.client import HandshakeError, McuClient, McuError
    from dhlearn.protocol.messages import ErrorCode, StatusFlags
    from dhlearn.protocol.signing import KeyError_, load_key

    try:
        cfg = load_robot_config(args.robot)
        check_arguments(args, cfg)
        key = load_key(args.key) if args.key is not None else None
    except (ConfigError, KeyError_, ValueError, OSError) as e:
        print(f"dhlearn mcu {args.action}: {e}; nothing was sent", file=sys.stderr)
        return 2
    try:
        with McuClient(args.port, timeout=args.timeout, baudrate=args.baud, key=key) as mcu:
            if args.action == "estop":  # first, before anything that could fail
                ack = mcu.estop()
                print(f"ESTOP acknowledged; state {ack.state}; latched until `dhlearn mcu clear`")
                return 0
            if args.action == "status":
                st = mcu.get_state()
                if st.status & StatusFlags.SESSION and not args.hello:
                    print(f"port      {args.port}")
                    print("session   open (another host); no HELLO sent, which would end it (--hello to send one)")
                    _print_state(st)
                    return 0
                info = mcu.hello(cfg.limits_hash(), cfg.n_joints)
                ok = (info.limits_hash == cfg.limits_hash() and info.n_joints == cfg.n_joints and info.hello_ok)
                print(f"port      {args.port}")
                print(f"firmware  {info.fw_version}   protocol {info.protocol_version}   joints {info.n_joints}   "
                      f"max frame {info.max_frame} B   signing {'required' if info.flags & 1 else 'off'}")
                print(f"rates     servo {info.servo_rate_hz} Hz   state stream {info.state_rate_hz} Hz   "
                      f"watchdog {info.watchdog_ms} ms")
                verdict = "OK" if ok else f"MISMATCH (config {cfg.name}: 0x{cfg.limits_hash():08x}, {cfg.n_joints} joints)"
                print(f"limits    0x{info.limits_hash:08x}   handshake {verdict}")
                _print_state(mcu.get_state())
                return 0 if ok else 1
            info = mcu.handshake(cfg)
            if args.action == "clear":
                mcu.clear()
                print("faults cleared; MCU is DISABLED")
            elif args.action == "disable":
                mcu.disable()
                print("MCU disabled")
            elif args.action == "enable":
                mcu.disable_on_close = False
                mcu.enable()
                print(f"MCU enabled (watchdog {info.watchdog_ms} ms: it holds and faults unless commands follow)")
                if args.hold > 0:
                    _heartbeat_for(mcu, args.hold)
                    _print_state(mcu.get_state())
            elif args.action == "move":
                q = np.radians(args.q) if args.deg else np.asarray(args.q, dtype=np.float64)
                period = 1.0 / args.rate
                if period * 1000 >= info.watchdog_ms:
                    print(f"dhlearn mcu move: --rate {args.rate:g} Hz is slower than the MCU's watchdog "
                          f"({info.watchdog_ms} ms); nothing was enabled", file=sys.stderr)
                    return 2
                goal = np.clip(q, cfg.lower, cfg.upper)  # the MCU clamps (small overshoots) the same way
                mcu.enable()
                end = time.monotonic() + args.max_time
                while True:
                    st = mcu.exchange(q)  # raises McuNackError on NaN / out-of-range
                    if float(np.max(np.abs(st.q - goal))) <= args.tol:
                        break
                    if time.monotonic() > end:
                        print(f"dhlearn mcu move: not there after {args.max_time} s", file=sys.stderr)
                        _print_state(st)
                        return 1
                    time.sleep(period)
                mcu.disable()
                _print_state(mcu.get_state())
            elif args.action == "gripper":
                g = args.opening / 1000.0 if args.mm else args.opening
                mcu.enable()
                mcu.set_gripper(g)
                end = time.monotonic() + args.max_time
                g_goal = min(max(g, 0.0), cfg.gripper.max_opening)
                while True:
                    mcu.heartbeat()
                    st = mcu.get_state()
                    if abs(st.gripper - g_goal) < 1e-5:
                        break
                    if time.monotonic() > end:
                        print(f"dhlearn mcu gripper: not there after {args.max_time} s", file=sys.stderr)
                        return 1
                    time.sleep(0.02)
                mcu.disable()
                _print_state(mcu.get_state())
    except HandshakeError as e:
        print(f"dhlearn mcu: handshake refused, nothing was enabled: {e}", file=sys.stderr)
        return 1
    except ValueError as e:
        print(f"dhlearn mcu: {e}", file=sys.stderr)
        return 2
    except McuError as e:
        hint = ""
        if getattr(e, "code", None) in (ErrorCode.UNSIGNED, ErrorCode.BAD_SIGNATURE):
            hint = "; the MCU requires frames signed with its key: give --key FILE (the same key)"
        elif getattr(e, "code", None) == ErrorCode.SIGNATURE_UNEXPECTED:
            hint = "; the MCU has no key: drop --key"
        print(f"dhlearn mcu: {e}{hint}", file=sys.stderr)
        return 1
    return 0
