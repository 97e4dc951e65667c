"""The C firmware under QEMU next to the Python simulator, same client, same inputs, one run.

1. Round trip over the pty: SET_JOINT_TARGETS out -> the JOINT_STATE that echoes it in
   (``McuClient.exchange``), N exchanges with 2 ms between them, against ``dhlearn mcu-sim``
   (Python, its own process) and ``dhlearn mcu-sim --firmware qemu`` (the C firmware in QEMU
   mps2-an386 behind the relay pty). Median, p99 and their ratio.
2. Session watchdog measured by the host: ENABLE, one accepted target (host clock t0 taken just
   before it is written), then GET_STATE every millisecond until the state reads FAULT (host
   clock t1 at that reply). t1 - t0 over several trials; the MCU's own clock gives the same gap
   from the target's JOINT_STATE reply to the first FAULT state (its t_us).
3. The fuzz of the host build: 1,000,000 frames through the C core (ASan + UBSan), time and
   verdict.

    python benchmarks/bench_firmware.py --results benchmarks/results/firmware.md

QEMU moves UART bytes at about 10 us each way, so a 43-byte command and an 81-byte state cost
about 1.2 ms of emulated wire: the QEMU round trip has that floor, the Python one does not.
Emulated CPU speed is no timing budget for a real board (docs/firmware.md).
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dhlearn.config import load_robot_config  # noqa: E402
from dhlearn.machine import machine_summary  # noqa: E402
from dhlearn.mcu.qemu import build_firmware  # noqa: E402
from dhlearn.protocol.client import McuClient  # noqa: E402
from dhlearn.protocol.messages import McuState  # noqa: E402

CFG = load_robot_config("paper6r")


class McuProc:
    def __init__(self, *extra: str) -> None:
        self.p = subprocess.Popen([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--quiet", *extra],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        self.port = self.p.stdout.readline().strip()  # type: ignore[union-attr]
        assert self.port.startswith("/dev/"), self.p.stderr.read()  # type: ignore[union-attr]

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGINT)
            try:
                self.p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()


def round_trip(port: str, n: int) -> np.ndarray:
    lat = []
    with McuClient(port, timeout=2.0) as c:
        c.handshake(CFG)
        c.enable()
        q = np.asarray(CFG.home, dtype=np.float64)
        for k in range(n):
            q2 = q.copy()
            q2[0] = 0.2 * np.sin(k / 25)
            t = time.perf_counter()
            c.exchange(q2)
            lat.append(time.perf_counter() - t)
            time.sleep(0.002)
    return np.asarray(lat)


def watchdog(port: str, trials: int) -> tuple[np.ndarray, np.ndarray]:
    host, mcu = [], []
    for _ in range(trials):
        with McuClient(port, timeout=2.0, disable_on_close=False) as c:
            c.handshake(CFG)
            c.enable()
            q = np.asarray(CFG.home, dtype=np.float64)
            t0 = time.perf_counter()
            reply = c.exchange(q)
            while True:
                time.sleep(0.001)
                st = c.get_state()
                if st.state == McuState.FAULT:
                    t1 = time.perf_counter()
                    break
                if time.perf_counter() - t0 > 2:
                    raise RuntimeError("no watchdog fault within 2 s")
            host.append(t1 - t0)
            mcu.append(((st.t_us - reply.t_us) & 0xFFFFFFFF) * 1e-6)
            c.handshake(CFG)
            c.clear()
    return np.asarray(host), np.asarray(mcu)


def fuzz(frames: int) -> tuple[float, str]:
    with tempfile.TemporaryDirectory() as d:
        r = subprocess.run(["make", "-s", "-C", str(ROOT / "firmware"), f"O={d}", "host"], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        t = time.perf_counter()
        r = subprocess.run([f"{d}/host/dhl_fuzz", str(frames), "2026"], capture_output=True, text=True)
        el = time.perf_counter() - t
        assert r.returncode == 0, r.stdout + r.stderr
        return el, r.stdout.strip().splitlines()[-1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("-n", type=int, default=1000, help="round trips per implementation (default 1000)")
    ap.add_argument("--trials", type=int, default=10, help="watchdog trials per implementation (default 10)")
    ap.add_argument("--fuzz", type=int, default=1_000_000)
    ap.add_argument("--results", type=Path, help="write the markdown table here")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as d:
        elf = build_firmware(Path(d))
        size = subprocess.run(["arm-none-eabi-size", str(elf)], capture_output=True, text=True).stdout.split("\n")[1].split()
        flash, ram = int(size[0]) + int(size[1]), int(size[1]) + int(size[2])
        rows, wd = {}, {}
        for name, extra in (("Python simulator (mcu-sim)", ()), ("C firmware, QEMU mps2-an386", ("--firmware", "qemu", "--elf", str(elf)))):
            m = McuProc(*extra)
            try:
                rows[name] = round_trip(m.port, args.n) * 1e3
                wd[name] = watchdog(m.port, args.trials)
            finally:
                m.stop()
    fz_s, fz_line = fuzz(args.fuzz)
    load = os.getloadavg()

    lines = [
        "# Firmware benchmarks (bench_firmware.py)", "",
        f"- machine: {machine_summary()}",
        f"- date: {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC; load average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (2 cores shared)",
        f"- firmware image (arm-none-eabi-gcc -Os, Cortex-M4F): flash {flash} B, RAM {ram} B (8 KiB stack included)",
        "- QEMU 7.2 `-M mps2-an386`; the client is `McuClient` (pyserial) in this process for both.", "",
        "## Round trip over the pty (SET_JOINT_TARGETS -> its JOINT_STATE)", "",
        f"{args.n} exchanges each, 2 ms apart.", "",
        "| implementation | p50 (ms) | p99 (ms) | max (ms) |", "|---|---|---|---|",
    ]
    for name, lat in rows.items():
        lines.append(f"| {name} | {np.median(lat):.3f} | {np.quantile(lat, 0.99):.3f} | {lat.max():.3f} |")
    names = list(rows)
    lines += ["", f"Ratio QEMU / Python: p50 {np.median(rows[names[1]]) / np.median(rows[names[0]]):.2f}, "
                  f"p99 {np.quantile(rows[names[1]], 0.99) / np.quantile(rows[names[0]], 0.99):.2f}.", "",
              "## Session watchdog (250 ms), measured by the host", "",
              f"{args.trials} trials each: host clock from writing the last accepted target to the first GET_STATE "
              "reply reading FAULT (polled every 1 ms); MCU clock from that target's JOINT_STATE to the FAULT state.", "",
              "| implementation | host median (ms) | host min..max (ms) | MCU median (ms) | MCU min..max (ms) |",
              "|---|---|---|---|---|"]
    for name, (h, m) in wd.items():
        h, m = h * 1e3, m * 1e3
        lines.append(f"| {name} | {np.median(h):.1f} | {h.min():.1f} .. {h.max():.1f} | {np.median(m):.1f} | {m.min():.1f} .. {m.max():.1f} |")
    lines += ["", "## Host-build fuzz (ASan + UBSan)", "", f"{args.fuzz} frames in {fz_s:.1f} s:", "", f"    {fz_line}", ""]
    text = "\n".join(lines)
    print(text)
    if args.results:
        args.results.write_text(text)


if __name__ == "__main__":
    main()
