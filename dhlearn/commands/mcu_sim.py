"""``dhlearn mcu-sim``: the simulated microcontroller on a pty or a TCP port."""

from __future__ import annotations

import argparse
import ipaddress
import signal
import sys
import time
from typing import Any, Callable

from dhlearn.config import ConfigError, load_robot_config
from dhlearn.protocol._generated import TEST_WATCHDOG_PERIODS, WATCHDOG_PERIODS
from dhlearn.protocol.signing import KeyError_, load_key

NAME = "mcu-sim"
HELP = "run the simulated microcontroller on a pty (path printed on line 1) or a TCP port"
DESCRIPTION = """\
Run the simulated MCU firmware (docs/protocol.md, version 2) on a new pty, or on a TCP port,
until SIGINT or SIGTERM. Line 1 of stdout is the port to give the client: the pty path
(/dev/pts/N) or socket://HOST:PORT. It boots DISABLED at the config's home pose, with no session.

TCP binds to 127.0.0.1 by default; binding to any other address needs --key (a shared signing
key: then every frame but ESTOP must be signed with it). One session at a time: a second TCP
client is refused while a session is open.

examples:
  dhlearn mcu-sim                       # pty; then: dhlearn mcu status --port /dev/pts/N
  dhlearn mcu-sim --tcp 5760            # then: dhlearn mcu status --port socket://127.0.0.1:5760
  dhlearn mcu-sim --tcp 5760 --host 0.0.0.0 --key ~/.config/dhlearn/mcu.key
  dhlearn mcu-sim --firmware qemu       # the C firmware (firmware/) under QEMU mps2-an386, on a pty
  dhlearn mcu-sim --true-robot true.yaml  # line 2: a simulated laser tracker measuring the built arm
                                          # (dhlearn calibrate measure poses.csv --port L1 --device L2 ...)
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default="paper6r", help="robot name or YAML path (default: paper6r)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--pty", action="store_true", help="serve on a new pty (the default)")
    g.add_argument("--tcp", type=int, metavar="PORT", help="serve on TCP PORT (0: any free port)")
    p.add_argument("--host", default="127.0.0.1", help="TCP address to bind (default: 127.0.0.1; others need --key)")
    p.add_argument("--key", metavar="FILE", help="signing key file (hex digits; keep it out of the repository)")
    p.add_argument("--rate", type=int, default=100, metavar="HZ", help="JOINT_STATE stream rate (default 100; 0 = off)")
    p.add_argument("--servo-rate", type=int, default=1000, metavar="HZ", help="joint servo tick (default 1000)")
    p.add_argument("--watchdog-periods", type=int, default=WATCHDOG_PERIODS, metavar="N",
                   help=f"session watchdog: N control periods without a valid command (default {WATCHDOG_PERIODS}, "
                        f"as shipped; tests that are not about the watchdog use {TEST_WATCHDOG_PERIODS}, the "
                        f"schema's test_watchdog_periods; with --firmware qemu only these two, the second a test "
                        f"build: make -C firmware WATCHDOG=test)")
    p.add_argument("--quiet", action="store_true", help="no summary on stderr at exit")
    p.add_argument("--firmware", choices=("python", "qemu"), default="python",
                   help="python: the simulator dhlearn.mcu.firmware (default); qemu: the C firmware under QEMU "
                        "(pty only; built with make -C firmware if --elf is not given; the robot and rates are "
                        "those compiled in)")
    p.add_argument("--elf", metavar="PATH", help="with --firmware qemu: the firmware image to run")
    p.add_argument("--policy", metavar="ONNX",
                   help="with --firmware python: an exported policy.onnx (policy.json beside it) run on the simulated "
                        "MCU in goals-only mode (SET_GOAL; ONNX Runtime); its limits hash must be the robot's. For "
                        "the C firmware: --elf of a build with make -C firmware POLICY=dir")
    p.add_argument("--true-robot", metavar="TRUE.yaml",
                   help="the arm as built (its real geometry; same joints and limits as --robot): also start a "
                        "simulated laser tracker measuring it, on a second pty printed on line 2 "
                        "(the instrument line protocol of docs/calibration.md; for `dhlearn calibrate measure --device`)")
    p.add_argument("--device-noise", type=float, default=0.05e-3, metavar="M",
                   help="with --true-robot: the tracker's noise per axis (m, default 5e-05)")
    p.add_argument("--device-seed", type=int, default=0,
                   help="with --true-robot: sets the tracker's frame and noise stream (default 0)")


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and 'localhost'."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def make_firmware(args: argparse.Namespace, cfg, key: bytes | None):  # type: ignore[no-untyped-def]
    """The firmware the simulator runs (one place to extend: other settings, another true robot)."""
    # lazy: the simulator loads numpy; `dhlearn --help` must not
    from dhlearn.mcu.firmware import Firmware, FirmwareSettings

    settings = FirmwareSettings(
        servo_rate_hz=args.servo_rate, state_rate_hz=args.rate, watchdog_periods=args.watchdog_periods,
    )
    policy: Callable[[Any, Any, Any], Any] | None = None
    if getattr(args, "policy", None):
        # lazy: ONNX Runtime only when a policy is asked for
        from dhlearn.policy.runtime import PolicyRuntime

        rt = PolicyRuntime(args.policy)
        if rt.goal_input_names:
            # lazy: with the runtime above
            from dhlearn.policy.goal_inputs import NOT_ON_MCU

            raise ValueError(f"{args.policy}: {NOT_ON_MCU}; run mcu-sim without --policy")
        if rt.meta.limits_hash() != cfg.limits_hash() or rt.n != cfg.n_joints:
            raise ValueError(f"{args.policy}: the policy's limits hash 0x{rt.meta.limits_hash():08x} ({rt.n} joints) is not "
                             f"{cfg.source}'s 0x{cfg.limits_hash():08x} ({cfg.n_joints} joints): refused")

        def step(q, q_target, goal):  # type: ignore[no-untyped-def]
            return rt.step(q, q_target, goal).q_target_next
        policy = step
    return Firmware(cfg, settings, now=time.monotonic(), key=key, policy=policy)


def run(args: argparse.Namespace) -> int:
    # lazy: the transport loads the simulator (numpy); `dhlearn --help` must not
    from dhlearn.mcu.transport import serve_pty, serve_tcp

    def fail(msg: str, code: int = 2) -> int:
        print(f"dhlearn mcu-sim: {msg}", file=sys.stderr)
        return code

    if args.tcp is not None and not 0 <= args.tcp <= 65535:
        return fail(f"--tcp PORT must be 0..65535, got {args.tcp}")
    if args.firmware == "qemu" and args.true_robot is not None:
        return fail("--true-robot needs --firmware python: the tracker reads the simulator's joints in its process")
    if args.firmware == "qemu":
        if args.policy:
            return fail("--policy runs on the Python simulator; for the C firmware give --elf of a "
                        "make -C firmware POLICY=dir build (dhlearn export --target c)")
        # lazy: dhlearn.mcu loads numpy; `dhlearn --help` must not
        from dhlearn.mcu.qemu import run_cli

        return run_cli(args)
    if args.tcp is not None and not is_loopback(args.host) and args.key is None:
        return fail(f"--host {args.host} is not a loopback address: others could reach the arm; "
                    "give --key FILE (a shared signing key) or bind to 127.0.0.1")
    try:
        key = load_key(args.key) if args.key is not None else None
        cfg = load_robot_config(args.robot)
        fw = make_firmware(args, cfg, key)
        tracker = None
        if args.true_robot is not None:
            from dhlearn.calibrate.tracker import start_tracker  # lazy: numpy, torch later (the tracker's FK)

            tracker = start_tracker(fw, cfg, args.true_robot, noise_m=args.device_noise, seed=args.device_seed,
                                    tcp=args.tcp is not None)
    except (KeyError_, ConfigError, OSError, ValueError) as e:
        return fail(str(e))
    stop = {"flag": False}

    def _stop(signum, frame):  # type: ignore[no-untyped-def]
        stop["flag"] = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)

    def ready(url: str) -> None:
        print(url, flush=True)
        if tracker is not None:
            print(tracker.url, flush=True)  # line 2: the simulated instrument
        if not args.quiet:
            print(f"mcu-sim: {cfg.name}, {cfg.n_joints} joints, limits hash 0x{fw.limits_hash:08x}, "
                  f"state stream {fw.settings.state_rate_hz} Hz, watchdog {fw.watchdog_timeout * 1000:.0f} ms, "
                  f"signing {'on' if key else 'off'}", file=sys.stderr, flush=True)

    try:
        if args.tcp is not None:
            counters = serve_tcp(fw, args.host, args.tcp, on_ready=ready, should_stop=lambda: stop["flag"])
        else:
            counters = serve_pty(fw, on_ready=ready, should_stop=lambda: stop["flag"])
    except OSError as e:
        return fail(str(e), 1)
    if tracker is not None:
        tracker.stop()
    if not args.quiet:
        print(f"mcu-sim: stopped; firmware {fw.counters.as_dict()}; decoder {fw.decoder.stats.as_dict()}; "
              f"transport {counters}", file=sys.stderr)
    return 0
