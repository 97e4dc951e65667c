"""STAND-IN for the protocol schema's generator (it owns firmware/generated/dhl_robot.h): writes
the robot header the firmware needs from the robot YAML through dhlearn's own config loader, so
the firmware builds before that generator lands. The Makefile uses it only when
firmware/generated/dhl_robot.h does not exist.

usage: python standin_robot_h.py OUT.h [ROBOT]
"""

from __future__ import annotations

import sys


def main(out: str, robot: str = "paper6r") -> None:
    from dhlearn.config import load_robot_config
    from dhlearn.mcu.firmware import FirmwareSettings

    cfg = load_robot_config(robot)
    s = FirmwareSettings()

    def arr(v):  # type: ignore[no-untyped-def]
        return "{" + ", ".join(f"{float(x)!r}f" for x in v) + "}"

    wd_us = round(s.watchdog_periods * cfg.control.dt * 1e6)
    lines = [
        "/* STAND-IN, written by firmware/tools/standin_robot_h.py from the robot YAML */",
        "#ifndef DHL_ROBOT_H", "#define DHL_ROBOT_H",
        f'#define DHL_ROBOT_NAME "{cfg.name}"',
        f"#define DHL_ROBOT_N_JOINTS {cfg.n_joints}",
        f"#define DHL_ROBOT_LOWER {arr(cfg.lower)}",
        f"#define DHL_ROBOT_UPPER {arr(cfg.upper)}",
        f"#define DHL_ROBOT_VELOCITY {arr(cfg.velocity)}",
        f"#define DHL_ROBOT_HOME {arr(cfg.home)}",
        f"#define DHL_ROBOT_LIMITS_HASH 0x{cfg.limits_hash():08X}u",
        f"#define DHL_ROBOT_GRIPPER_MAX_OPENING {cfg.gripper.max_opening!r}f",
        f"#define DHL_ROBOT_GRIPPER_SPEED {cfg.gripper.speed!r}f",
        f"#define DHL_ROBOT_RANGE_TOLERANCE {s.range_tolerance!r}f",
        f"#define DHL_ROBOT_GRIPPER_TOLERANCE {s.gripper_tolerance!r}f",
        f"#define DHL_ROBOT_SERVO_RATE_HZ {s.servo_rate_hz}",
        f"#define DHL_ROBOT_STATE_RATE_HZ {s.state_rate_hz}",
        f"#define DHL_ROBOT_WATCHDOG_US {wd_us}u",
        "#endif",
    ]
    with open(out, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main(*sys.argv[1:])
