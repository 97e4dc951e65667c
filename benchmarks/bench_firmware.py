"""The C firmware under QEMU next to the Python simulator, same client, same inputs, one run.

1. Round trip over the pty: SET_JOINT_TARGETS out -> the JOINT_STATE that echoes it in
   (``McuClient.exchange``), N exchanges with 2 ms between them, against ``dhlearn mcu-sim``
   (Python, its own process) and ``dhlearn mcu-sim --firmware qemu`` (the C firmware in QEMU
   mps2-an386 behind the relay pty). Median, p99 and their ratio.
2. Session watchdog measured by the host: ENABLE, one accepted target (host clock t0 taken just
   before it is written), then GET_STATE every millisecond until the state reads FAULT (host
   clock t1 at that reply). t1 - t0 over several trials; the MCU's own clock gives the same gap
   from the target's JOINT_STATE reply to the first FAULT state (its t_us).
3. The deploy loop (the shipped reach policy, ``dhlearn.deploy.deploy`` at the robot's control
   rate, 20 Hz for paper6r) against each: outcome, final error, and the loop's latency (state in
   -> targets out, p50/p99) and cycle (GET_STATE + step + SET_JOINT_TARGETS, p50/p99).
4. The policy on the MCU: the exported step as C (``dhlearn export --target c``): parity with
   ONNX Runtime on 1,000 states, flash/RAM of the image with it, instructions per step under
   QEMU ``-icount shift=0`` (1 ns of virtual time per instruction, read on the 25 MHz counter
   around one call with gdb: an instruction count, not cycles), and host mode vs on-MCU mode in
   closed loop on the 1,000 held-out goals (env actuator model).
5. The fuzz of the host build: 1,000,000 frames through the C core (ASan + UBSan), time and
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
sys.path.insert(0, str(ROOT / "tests"))

from dhlearn.config import load_robot_config  # noqa: E402
from dhlearn.machine import machine_summary  # noqa: E402
from dhlearn.mcu.qemu import build_firmware  # noqa: E402
from dhlearn.protocol.client import McuClient  # noqa: E402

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
    """A host written from the spec on the raw pty (tests/conformance/spec_codec.py), so that the
    reference is the target's own JOINT_STATE reply (the first one echoing its counter)."""
    import select as sel
    import tty

    from conformance import spec_codec as spec

    host, mcu = [], []
    fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    tty.setraw(fd)
    stream = spec.Stream()
    seq = 0

    def send(t: int, payload: bytes = b"") -> None:
        nonlocal seq
        os.write(fd, spec.frame(t, seq, payload))
        seq += 1

    def wait(pred, timeout: float = 2.0):  # type: ignore[no-untyped-def]
        end = time.perf_counter() + timeout
        while time.perf_counter() < end:
            if sel.select([fd], [], [], 0.005)[0]:
                for r in stream.feed(os.read(fd, 65536)):
                    if pred(r):
                        return r
        raise RuntimeError("no answer")

    try:
        os.write(fd, b"\x00")
        for _ in range(trials):
            send(spec.HELLO, spec.p_hello(CFG.limits_hash(), CFG.n_joints))
            sid = wait(lambda r: r.msg_type == spec.INFO).fields["session_id"]
            send(spec.CLEAR, spec.p_session(sid, 1))
            send(spec.ENABLE, spec.p_session(sid, 2))
            wait(lambda r: r.msg_type == spec.ACK and r.fields["counter"] == 2)
            t0 = time.perf_counter()
            send(spec.SET_JOINT_TARGETS, spec.p_targets(sid, 3, CFG.home))
            fed = wait(lambda r: r.msg_type == spec.JOINT_STATE and r.fields["last_target_counter"] == 3)
            while True:
                time.sleep(0.001)
                k = seq
                send(spec.GET_STATE)
                st = wait(lambda r: r.msg_type == spec.JOINT_STATE and r.fields["last_rx_seq"] == k)
                if st.fields["state"] == spec.FAULT:
                    t1 = time.perf_counter()
                    break
                if time.perf_counter() - t0 > 2:
                    raise RuntimeError("no watchdog fault within 2 s")
            host.append(t1 - t0)
            mcu.append(((st.fields["t_us"] - fed.fields["t_us"]) & 0xFFFFFFFF) * 1e-6)
    finally:
        os.close(fd)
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


def deploy_loop(onnx_path: Path, port: str, goal: np.ndarray) -> dict:
    from dhlearn.deploy import deploy

    res = deploy(onnx_path, port, goal, timeout_s=8.0)
    lat, cyc = res.latency_s * 1e3, res.cycle_s * 1e3
    return {"outcome": res.outcome, "error_mm": res.error_m * 1e3, "steps": res.steps,
            "lat": (np.median(lat), np.quantile(lat, 0.99)), "cyc": (np.median(cyc), np.quantile(cyc, 0.99))}


def policy_figures(onnx_path: Path, work: Path) -> dict:
    import onnxruntime as ort
    import torch

    from dhlearn.evaluate import DEFAULT_GOALS, EVAL_SEED
    from dhlearn.policy.export import load_run, random_states
    from dhlearn.policy.export_c import CStep, check_c_parity, closed_loop, export_c

    run = ROOT / "runs" / "reach_ppo"
    export_c(onnx_path, onnx_path.with_name("policy.json"), work / "c")
    task = load_run(run)["task"]
    parity = check_c_parity(onnx_path, work / "c", tuple(t.numpy() for t in random_states(task, 1000, seed=5)))
    r = subprocess.run(["make", "-s", "-C", str(ROOT / "firmware"), f"O={work / 'fw'}", f"POLICY={work / 'c'}", "all"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    m = re.search(r"flash (\d+) B \(text\+data\), RAM (\d+) B", r.stdout)
    elf = work / "fw" / "mps2_an386" / "dhl_fw.elf"
    q = subprocess.Popen(["qemu-system-arm", "-M", "mps2-an386", "-display", "none", "-monitor", "none", "-serial", "null",
                          "-icount", "shift=0", "-kernel", str(elf), "-gdb", "tcp::3391", "-S"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(0.5)
        g = subprocess.run(["gdb-multiarch", "-q", "-batch", str(elf), "-ex", "target remote :3391",
                            "-ex", "break dhl_policy_step", "-ex", "continue",
                            "-ex", "set $c0 = *(unsigned int *)0x40028018", "-ex", "finish",
                            "-ex", "set $c1 = *(unsigned int *)0x40028018", "-ex", "print ($c1 - $c0) * 40",
                            "-ex", "kill"], capture_output=True, text=True, timeout=120)
    finally:
        q.kill()
        q.wait()
    insns = int(re.findall(r"^\$\d+ = (\S+)", g.stdout, re.M)[0])
    u = torch.from_numpy(np.random.default_rng(EVAL_SEED).random((DEFAULT_GOALS, task.n_draw)))
    q0, qt0, goal = (t.numpy() for t in task.reset_from_uniform(u))
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    common = dict(v_max=np.asarray(CFG.velocity), dt=CFG.control.dt, steps=100, tol_m=0.005)
    t = time.perf_counter()
    host = closed_loop(lambda a, b, c: sess.run(None, {"q": a, "q_target": b, "goal": c}), q0, qt0, goal, **common)
    t_host = time.perf_counter() - t
    with CStep(work / "c", sanitize=False) as step:
        t = time.perf_counter()
        mcu = closed_loop(step, q0, qt0, goal, **common)
        t_c = time.perf_counter() - t
    return {"parity": parity, "flash": int(m.group(1)), "ram": int(m.group(2)), "insns": insns,
            "host": host, "mcu": mcu, "t_host": t_host, "t_c": t_c, "c_bytes": (work / "c" / "dhl_policy.c").stat().st_size}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("-n", type=int, default=1000, help="round trips per implementation (default 1000)")
    ap.add_argument("--trials", type=int, default=10, help="watchdog trials per implementation (default 10)")
    ap.add_argument("--fuzz", type=int, default=1_000_000)
    ap.add_argument("--results", type=Path, help="write the markdown table here")
    args = ap.parse_args()

    from dhlearn.policy.export import export_policy
    from test_deploy import _goal  # the deploy test's goal (tests/ is on the path below)

    with tempfile.TemporaryDirectory() as d:
        onnx_path = export_policy(ROOT / "runs" / "reach_ppo", Path(d) / "policy", check_states=100)[0]
        goal = _goal(7)
        elf = build_firmware(Path(d))
        size = subprocess.run(["arm-none-eabi-size", str(elf)], capture_output=True, text=True).stdout.split("\n")[1].split()
        flash, ram = int(size[0]) + int(size[1]), int(size[1]) + int(size[2])
        rows, wd, dep = {}, {}, {}
        for name, extra in (("Python simulator (mcu-sim)", ()), ("C firmware, QEMU mps2-an386", ("--firmware", "qemu", "--elf", str(elf)))):
            m = McuProc(*extra)
            try:
                rows[name] = round_trip(m.port, args.n) * 1e3
                dep[name] = deploy_loop(onnx_path, m.port, goal)
                wd[name] = watchdog(m.port, args.trials)  # last: it leaves the MCU in FAULT
            finally:
                m.stop()
        pol = policy_figures(onnx_path, Path(d))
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
              "reply reading FAULT (polled every 1 ms, so up to one round trip late); MCU clock from that target's own "
              "JOINT_STATE reply to the GET_STATE reply that first reads FAULT (the same lateness).", "",
              "| implementation | host median (ms) | host min..max (ms) | MCU median (ms) | MCU min..max (ms) |",
              "|---|---|---|---|---|"]
    for name, (h, m) in wd.items():
        h, m = h * 1e3, m * 1e3
        lines.append(f"| {name} | {np.median(h):.1f} | {h.min():.1f} .. {h.max():.1f} | {np.median(m):.1f} | {m.min():.1f} .. {m.max():.1f} |")
    lines += ["", "## Deploy loop (shipped reach_ppo, the deploy test's goal, 20 Hz control rate of paper6r)", "",
              "| implementation | outcome | final error (mm) | steps | latency p50 / p99 (ms) | cycle p50 / p99 (ms) |",
              "|---|---|---|---|---|---|"]
    for name, r in dep.items():
        lines.append(f"| {name} | {r['outcome']} | {r['error_mm']:.2f} | {r['steps']} | {r['lat'][0]:.2f} / {r['lat'][1]:.2f} | "
                     f"{r['cyc'][0]:.2f} / {r['cyc'][1]:.2f} |")
    h, c = pol["host"], pol["mcu"]
    dq = np.abs(h["q"] - c["q"])
    lines += ["", "Latency: state in -> targets out (the ONNX step on the host); cycle: GET_STATE request -> "
              "SET_JOINT_TARGETS written (two pty round trips' worth of link).", "",
              "## The policy on the MCU (`dhlearn export --target c`)", "",
              f"- generated C: {pol['c_bytes'] / 1024:.0f} KiB of source; image with it: flash {pol['flash']} B, RAM {pol['ram']} B",
              f"- parity with ONNX Runtime on 1,000 states: max |dq_target| {pol['parity']['q_target_next']:.1e} rad, "
              f"|dp| {pol['parity']['tool_position']:.1e} m",
              f"- one step on the emulated Cortex-M4F: {pol['insns']:,} instructions (QEMU -icount shift=0, read with "
              "gdb on the 25 MHz counter, +-40; an instruction count, not cycles: at 168 MHz and 1-1.5 cycles per "
              f"instruction that would be about {pol['insns'] / 168e6 * 1e3:.1f}-{pol['insns'] * 1.5 / 168e6 * 1e3:.1f} ms, "
              "an estimate, not a measurement)",
              "- host mode vs on-MCU-policy mode on 1,000 held-out goals: a closed loop of the exported C step (the code "
              "compiled into the firmware, here built for the host) against ONNX Runtime on the host, both with the env's "
              "actuator model and no link (1,000 goals over the QEMU link would take about 20 min; goals-only mode over "
              "the link on a few goals is bench_goal_mode.py, results/goal_mode.md)",
              f"- closed loop on the 1,000 held-out goals (env actuator model, 100 steps): reach success host (ONNX Runtime) "
              f"{h['success'].mean():.1%}, C step {c['success'].mean():.1%}; within 5 mm after 100 steps "
              f"{(h['final_distance'] < 0.005).mean():.1%} / {(c['final_distance'] < 0.005).mean():.1%}; final |dq| median "
              f"{np.median(dq):.1e} rad (max {dq.max():.2f} rad, on the wrist rolls j4/j6, which do not move the tool point)", ""]
    lines += ["", "## Host-build fuzz (ASan + UBSan)", "", f"{args.fuzz} frames in {fz_s:.1f} s:", "", f"    {fz_line}", ""]
    text = "\n".join(lines)
    print(text)
    if args.results:
        args.results.write_text(text)


if __name__ == "__main__":
    main()
