"""``dhlearn mcu-sim``: the simulated microcontroller on a pty or a TCP port."""

from __future__ import annotations

import argparse
import signal
import sys

NAME = "mcu-sim"
HELP = "run the simulated microcontroller on a pty (path printed on line 1) or a TCP port"
DESCRIPTION = """\
Run the simulated MCU firmware (docs/protocol.md) on a new pty, or on a TCP port, until
SIGINT or SIGTERM. Line 1 of stdout is the port to give the client: the pty path
(/dev/pts/N) or socket://HOST:PORT. It boots DISABLED at the config's home pose.

examples:
  dhlearn mcu-sim                       # pty; then: dhlearn mcu status --port /dev/pts/N
  dhlearn mcu-sim --tcp 5760            # then: dhlearn mcu status --port socket://127.0.0.1:5760
  dhlearn mcu-sim --firmware qemu       # the C firmware (firmware/) under QEMU mps2-an386, on a pty
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default="paper6r", help="robot name or YAML path (default: paper6r)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--pty", action="store_true", help="serve on a new pty (the default)")
    g.add_argument("--tcp", type=int, metavar="PORT", help="serve on TCP PORT (0: any free port)")
    p.add_argument("--host", default="127.0.0.1", help="TCP address to bind (default: 127.0.0.1)")
    p.add_argument("--rate", type=int, default=100, metavar="HZ", help="JOINT_STATE stream rate (default 100; 0 = off)")
    p.add_argument("--servo-rate", type=int, default=1000, metavar="HZ", help="joint servo tick (default 1000)")
    p.add_argument("--watchdog-periods", type=int, default=5, metavar="N",
                   help="watchdog: N control periods without a valid command (default 5)")
    p.add_argument("--quiet", action="store_true", help="no summary on stderr at exit")
    p.add_argument("--firmware", choices=("python", "qemu"), default="python",
                   help="python: the simulator dhlearn.mcu.firmware (default); qemu: the C firmware under QEMU "
                        "(pty only; built with make -C firmware if --elf is not given; the robot and rates are "
                        "those compiled in)")
    p.add_argument("--elf", metavar="PATH", help="with --firmware qemu: the firmware image to run")


def run(args: argparse.Namespace) -> int:
    import time

    from dhlearn.config import load_robot_config
    from dhlearn.mcu.firmware import Firmware, FirmwareSettings
    from dhlearn.mcu.transport import serve_pty, serve_tcp

    if args.firmware == "qemu":
        from dhlearn.mcu.qemu import run_cli

        return run_cli(args)
    cfg = load_robot_config(args.robot)
    try:
        settings = FirmwareSettings(
            servo_rate_hz=args.servo_rate, state_rate_hz=args.rate, watchdog_periods=args.watchdog_periods,
        )
    except ValueError as e:
        print(f"dhlearn mcu-sim: {e}", file=sys.stderr)
        return 2
    fw = Firmware(cfg, settings, now=time.monotonic())
    stop = {"flag": False}

    def _stop(signum, frame):  # type: ignore[no-untyped-def]
        stop["flag"] = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)

    def ready(url: str) -> None:
        print(url, flush=True)
        if not args.quiet:
            print(f"mcu-sim: {cfg.name}, {cfg.n_joints} joints, limits hash 0x{fw.limits_hash:08x}, "
                  f"state stream {settings.state_rate_hz} Hz, watchdog {fw.watchdog_timeout * 1000:.0f} ms",
                  file=sys.stderr, flush=True)

    try:
        if args.tcp is not None:
            counters = serve_tcp(fw, args.host, args.tcp, on_ready=ready, should_stop=lambda: stop["flag"])
        else:
            counters = serve_pty(fw, on_ready=ready, should_stop=lambda: stop["flag"])
    except OSError as e:
        print(f"dhlearn mcu-sim: {e}", file=sys.stderr)
        return 1
    if not args.quiet:
        print(f"mcu-sim: stopped; firmware {fw.counters.as_dict()}; decoder {fw.decoder.stats.as_dict()}; "
              f"transport {counters}", file=sys.stderr)
    return 0
