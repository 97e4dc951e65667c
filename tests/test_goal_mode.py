"""Goals-only mode: the policy on the MCU (SET_GOAL, docs/protocol.md 6.9).

The Python simulator runs the shipped policy through ONNX Runtime; the C firmware built with
``make POLICY=dir`` runs the exported C step, under QEMU. References: the env-like closed loop
(``q_target_next = step(q, q_target, goal)``, then one control period of the actuator model)
with the same ONNX step, written out here.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dhlearn.actuator import track_targets
from dhlearn.config import load_robot_config, reach_bound
from dhlearn.mcu.firmware import Firmware
from dhlearn.protocol.framing import FrameDecoder
from dhlearn.protocol.messages import (
    Disable,
    Enable,
    ErrorCode,
    Estop,
    Heartbeat,
    Hello,
    Implementation,
    Info,
    InfoFlags,
    McuState,
    SetGoal,
    SetJointTargets,
    StatusFlags,
    decode_message,
    encode_message,
)

ROOT = Path(__file__).resolve().parents[1]
CFG = load_robot_config("paper6r")
GOAL = (0.25, 0.10, -0.15)  # m: a goal of the deploy tests' workspace, reached by the shipped policy
TOL_REACH = 0.005  # m: the env's success radius
TOL_EXACT = 1e-9  # rad: the simulator's goals-only trajectory vs the closed loop (same ONNX step, float64 both)
# rad: the C firmware (float32 state, the exported C step) vs the simulator (float64 state, ONNX
# Runtime float32): the figure; the C step agrees with ONNX Runtime within 1.5e-6 rad a step
TOL_QEMU = 1e-4
HAVE_TOOLS = all(shutil.which(t) for t in ("arm-none-eabi-gcc", "qemu-system-arm"))
needs_qemu = pytest.mark.skipif(not HAVE_TOOLS, reason="gcc-arm-none-eabi or qemu-system-arm not installed "
                                                       "(bash scripts/setup.sh none)")


@pytest.fixture(scope="module")
def shipped(shipped_exports):
    run = ROOT / "runs" / "reach_ppo"
    assert (run / "model.zip").exists(), f"no shipped policy at {run}"  # shipped: its absence is a failure
    return shipped_exports(run.name)  # one export for the session (tests/conftest.py)


@pytest.fixture(scope="module")
def runtime(shipped):
    from dhlearn.policy.runtime import PolicyRuntime

    return PolicyRuntime(shipped)


class Host:
    """Frames into a :class:`Firmware` at chosen times; replies decoded with the package's codec."""

    def __init__(self, fw: Firmware) -> None:
        self.fw, self.seq, self.counter, self.session = fw, 0, 0, 0
        self.dec = FrameDecoder()

    def send(self, msg, t: float) -> list:  # type: ignore[no-untyped-def]
        data = encode_message(msg, self.seq)
        self.seq += 1
        return [decode_message(f) for f in self.dec.feed(self.fw.step(data, t))]

    def tag(self) -> dict[str, int]:
        self.counter += 1
        return {"session_id": self.session, "counter": self.counter}

    def open(self, t: float) -> Info:
        (info,) = [m for m in self.send(Hello(limits_hash=CFG.limits_hash(), n_joints=CFG.n_joints), t) if isinstance(m, Info)]
        self.session, self.counter = info.session_id, 0
        return info

    def command(self, cls, t: float, **kw):  # type: ignore[no-untyped-def]
        return [m for m in self.send(cls(**self.tag(), **kw), t) if type(m).__name__ in ("Ack", "Nack")][-1]


def _policy(runtime):  # type: ignore[no-untyped-def]
    return lambda q, qt, g: runtime.step(q, qt, g).q_target_next


def _closed_loop(runtime, q0: np.ndarray, goal, steps: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    """(steps + 1, n): the env's loop, float64, q_target starting at q (as deploy does)."""
    q, qt, out = q0.copy(), q0.copy(), [q0.copy()]
    g = np.asarray(goal, dtype=np.float64)
    for _ in range(steps):
        qt = np.clip(runtime.step(q, qt, g).q_target_next, CFG.lower, CFG.upper)
        q, _ = track_targets(q, qt, np.asarray(CFG.velocity), CFG.control.dt)
        out.append(q.copy())
    return np.asarray(out)


def test_simulator_goal_mode_is_the_closed_loop_and_reaches(runtime):
    fw = Firmware(CFG, now=0.0, policy=_policy(runtime))
    h = Host(fw)
    info = h.open(0.5)
    assert info.flags & InfoFlags.POLICY_ON_MCU and info.implementation == Implementation.PYTHON_SIM
    assert h.command(Enable, 0.6).msg_type == 0x03
    q0 = fw.q
    t_goal = 0.75  # on a servo tick: the policy steps at t_goal + k * dt
    ack = h.command(SetGoal, t_goal, x=GOAL[0], y=GOAL[1], z=GOAL[2])
    assert type(ack).__name__ == "Ack" and fw.goal_mode and fw.status & StatusFlags.GOAL_MODE
    steps = 40
    ref = _closed_loop(runtime, q0, np.asarray(GOAL, dtype=np.float32).astype(np.float64), steps)
    dev = 0.0
    for k in range(1, steps + 1):
        t = t_goal + k * CFG.control.dt
        if k % 4 == 0:
            h.send(Heartbeat(**h.tag()), t - 1e-4)  # the watchdog is the host's to feed
        fw.step(b"", t)
        dev = max(dev, float(np.max(np.abs(fw.q - ref[k]))))
    assert dev <= TOL_EXACT, dev
    assert fw.counters.policy_steps == steps + 1 and fw.counters.policy_refused == 0
    err = float(np.linalg.norm(runtime.tool_position(fw.q) - np.asarray(GOAL)))
    assert err < TOL_REACH, err


def test_simulator_goal_mode_refusals_and_safety(runtime):
    calls = {"n": 0}

    def flaky_policy(q, qt, g):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        out = runtime.step(q, qt, g).q_target_next
        return out if calls["n"] < 4 else np.full_like(out, math.nan)  # the 4th step: NaN

    # no policy: NO_POLICY; not enabled: NOT_ENABLED; NaN goal, goal out of reach: refused, nothing moves
    bare = Firmware(CFG, now=0.0)
    hb = Host(bare)
    assert not hb.open(0.1).flags & InfoFlags.POLICY_ON_MCU
    hb.command(Enable, 0.2)
    assert hb.command(SetGoal, 0.3, x=0.2, y=0.0, z=0.0).code == ErrorCode.NO_POLICY

    fw = Firmware(CFG, now=0.0, policy=flaky_policy)
    h = Host(fw)
    h.open(0.1)
    q0 = fw.q
    assert h.command(SetGoal, 0.2, x=0.2, y=0.0, z=0.0).code == ErrorCode.NOT_ENABLED
    h.command(Enable, 0.3)
    nack = h.command(SetGoal, 0.32, x=0.2, y=math.nan, z=0.0)
    assert nack.code == ErrorCode.NOT_FINITE and nack.detail == 1
    far = reach_bound(CFG) + 0.01
    assert h.command(SetGoal, 0.34, x=far, y=0.0, z=0.0).code == ErrorCode.OUT_OF_RANGE
    assert h.command(SetGoal, 0.36, x=math.inf, y=0.0, z=0.0).code == ErrorCode.NOT_FINITE
    fw.step(b"", 0.38)
    assert np.array_equal(fw.q, q0) and not fw.goal_mode and calls["n"] == 0

    # the 4th policy output is NaN: hold where the arm is, leave goals-only mode; NaN never reaches the actuator
    h.command(SetGoal, 0.4, x=GOAL[0], y=GOAL[1], z=GOAL[2])
    fw.step(b"", 0.4 + 3 * CFG.control.dt + 1e-4)
    assert calls["n"] == 4 and fw.counters.policy_refused == 1 and not fw.goal_mode
    q_hold = fw.q
    assert np.all(np.isfinite(q_hold)) and np.array_equal(fw.target, q_hold)
    h.send(Heartbeat(**h.tag()), 0.6)
    fw.step(b"", 0.7)
    assert np.array_equal(fw.q, q_hold) and fw.state == McuState.ENABLED

    # a new goal restarts the mode; ESTOP stops it, the arm holds
    calls["n"] = -100
    h.command(SetGoal, 0.75, x=GOAL[0], y=GOAL[1], z=GOAL[2])
    fw.step(b"", 0.87)
    assert fw.goal_mode
    h.send(Estop(), 0.87)
    q_e = fw.q
    assert fw.state == McuState.ESTOP and not fw.goal_mode
    fw.step(b"", 1.2)
    assert np.array_equal(fw.q, q_e)

    # the watchdog still applies: goals-only mode without heartbeats faults 250 ms after the last feed
    fw2 = Firmware(CFG, now=0.0, policy=_policy(runtime))
    h2 = Host(fw2)
    h2.open(0.1)
    h2.command(Enable, 0.2)
    h2.command(SetGoal, 0.3, x=GOAL[0], y=GOAL[1], z=GOAL[2])
    fw2.step(b"", 0.3 + fw2.watchdog_timeout - 1e-3)
    assert fw2.goal_mode and fw2.state == McuState.ENABLED
    fw2.step(b"", 0.3 + fw2.watchdog_timeout + 1e-3)
    q_w = fw2.q
    assert fw2.state == McuState.FAULT and not fw2.goal_mode
    fw2.step(b"", 1.0)
    assert np.array_equal(fw2.q, q_w)

    # SET_JOINT_TARGETS takes over from the policy; DISABLE ends it too
    fw3 = Firmware(CFG, now=0.0, policy=_policy(runtime))
    h3 = Host(fw3)
    h3.open(0.1)
    h3.command(Enable, 0.2)
    h3.command(SetGoal, 0.3, x=GOAL[0], y=GOAL[1], z=GOAL[2])
    h3.send(SetJointTargets(**h3.tag(), flags=0, positions=tuple(CFG.home)), 0.4)
    assert not fw3.goal_mode and np.allclose(fw3.target, CFG.home)
    h3.command(SetGoal, 0.5, x=GOAL[0], y=GOAL[1], z=GOAL[2])
    assert fw3.goal_mode
    h3.command(Disable, 0.6)
    assert not fw3.goal_mode and fw3.state == McuState.DISABLED


# ----------------------------------------------------------------------------- the C firmware under QEMU


@pytest.fixture(scope="module")
def policy_elf(shipped, tmp_path_factory):
    from dhlearn.policy.export_c import export_c

    if not HAVE_TOOLS:
        pytest.skip("gcc-arm-none-eabi or qemu-system-arm not installed (bash scripts/setup.sh none)")
    out = tmp_path_factory.mktemp("goal_fw")
    export_c(shipped, shipped.with_name("policy.json"), out / "c")
    r = subprocess.run(["make", "-C", str(ROOT / "firmware"), f"O={out / 'build'}", f"POLICY={out / 'c'}",
                        str(out / "build" / "mps2_an386" / "dhl_fw.elf")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    return out / "build" / "mps2_an386" / "dhl_fw.elf"


@needs_qemu
def test_qemu_firmware_runs_the_policy_on_goals_only(runtime, policy_elf, tmp_path):
    """The firmware built with the shipped policy: INFO says QEMU and POLICY_ON_MCU; the host
    sends only the goal and heartbeats; the trajectory (JOINT_STATE on the MCU's clock) agrees
    with the simulator's goals-only trajectory within 1e-4 rad up to the goal, and the tool
    reaches 5 mm and stays there."""
    from conformance.impl_qemu import QemuMcu

    from dhlearn.protocol.client import McuClient

    ref_fw = Firmware(CFG, now=0.0, policy=_policy(runtime))
    rh = Host(ref_fw)
    rh.open(0.1)
    rh.command(Enable, 0.2)
    g32 = tuple(float(v) for v in np.asarray(GOAL, dtype=np.float32))
    assert type(rh.command(SetGoal, 0.3, x=g32[0], y=g32[1], z=g32[2])).__name__ == "Ack"
    ref = [ref_fw.q]
    for j in range(1, 3001):  # the reference at every servo tick (1 ms) after the goal, 3 s
        if j % 100 == 0:
            rh.send(Heartbeat(**rh.tag()), 0.3 + j * 1e-3)
        ref_fw.step(b"", 0.3 + j * 1e-3)
        ref.append(ref_fw.q)
    assert ref_fw.goal_mode
    ref_q = np.asarray(ref)

    with QemuMcu(policy_elf) as mcu, McuClient(mcu.port, timeout=0.5) as c:
        info = c.handshake(CFG)
        assert info.implementation == Implementation.QEMU_MPS2_AN386 and info.flags & InfoFlags.POLICY_ON_MCU
        c.enable()
        q_start = c.get_state().q
        assert np.max(np.abs(q_start - ref_q[0])) < 1e-6  # both boot at home
        t_a = c.get_state().t_us
        c.set_goal(GOAL)
        t_b = c.get_state().t_us
        samples = []
        t_end = time.monotonic() + 2.5
        while time.monotonic() < t_end:
            c.heartbeat()
            st = c.get_state()
            samples.append((st.t_us, st.q, bool(st.status & StatusFlags.GOAL_MODE)))
            time.sleep(0.02)
        c.disable()
    assert all(s[2] for s in samples)
    ticks = np.asarray([s[0] // 1000 for s in samples])
    qs = np.asarray([s[1] for s in samples])
    # the goal was accepted at a servo tick between t_a and t_b (MCU clock): the one that fits
    # the approach best; the approach is up to the reference's success (the env's episode ends
    # there). After it the policy keeps turning the wrist rolls j4/j6 (they do not move the tool
    # point) and float32 (C) against float64 (simulator) state drifts apart there by ~1e-3 rad in
    # 2 s: that part is printed, and only its tool error is asserted.
    ref_tool = runtime.tool_position(ref_q[::10])
    j_reach = 10 * int(np.argmax(np.linalg.norm(ref_tool - np.asarray(g32), axis=1) < TOL_REACH))
    assert j_reach > 0

    def dev(k: int, upto: int) -> float:
        j = ticks - k
        m = (j >= 0) & (j <= upto)
        return float(np.max(np.abs(qs[m] - ref_q[j[m]]))) if m.sum() else math.inf

    ks = range(t_a // 1000, t_b // 1000 + 1)
    k = min(ks, key=lambda kk: dev(kk, j_reach))
    approach, whole = dev(k, j_reach), dev(k, len(ref_q) - 1)
    n_app = int(((ticks - k) <= j_reach).sum())
    print(f"QEMU goals-only vs the simulator: max |dq| {approach:.2e} rad over the approach ({n_app} samples, "
          f"{j_reach} ms to 5 mm), {whole:.2e} rad over all {len(samples)} samples (goal tick one of {len(ks)})")
    assert n_app >= 5 and approach <= TOL_QEMU, (approach, n_app)
    err = float(np.linalg.norm(runtime.tool_position(qs[-1]) - np.asarray(GOAL)))
    assert err < TOL_REACH, err


@needs_qemu
def test_deploy_on_mcu_cli_reaches_through_the_qemu_firmware(shipped, policy_elf, tmp_path):
    """`dhlearn deploy --on-mcu`: only the goal crosses the link; within 5 mm; and a firmware
    without a policy refuses before anything is enabled (exit 2)."""
    from conformance.impl_qemu import QemuMcu, firmware_elf

    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = tmp_path / "res.json"
    with QemuMcu(policy_elf) as mcu:
        r = subprocess.run([sys.executable, "-m", "dhlearn.cli", "deploy", str(shipped), "--port", mcu.port,
                            "--goal", *map(str, GOAL), "--on-mcu", "--timeout", "8", "--json", str(out), "--quiet"],
                           capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads(out.read_text())
    assert res["outcome"] == "success" and res["error_m"] < TOL_REACH and res["targets"] == []
    assert res["mcu"]["implementation"] == "QEMU_MPS2_AN386" and res["mcu"]["mode"] == "on_mcu"
    with QemuMcu(firmware_elf()) as mcu:
        r = subprocess.run([sys.executable, "-m", "dhlearn.cli", "deploy", str(shipped), "--port", mcu.port,
                            "--goal", *map(str, GOAL), "--on-mcu", "--quiet"],
                           capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert r.returncode == 2 and "POLICY_ON_MCU" in r.stderr, r.stdout + r.stderr


def test_deploy_on_mcu_cli_reaches_through_mcu_sim_with_a_policy(shipped, tmp_path):
    """`dhlearn mcu-sim --policy` runs the policy on the simulated MCU; `dhlearn deploy --on-mcu`
    reaches within 5 mm through it, as through the QEMU firmware."""
    import select

    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    sim = subprocess.Popen([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--quiet", "--policy", str(shipped)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        r, _, _ = select.select([sim.stdout], [], [], 60)
        assert r, "mcu-sim printed no port"
        port = sim.stdout.readline().strip()  # type: ignore[union-attr]
        assert port, sim.stderr.read()  # type: ignore[union-attr]
        out = tmp_path / "res.json"
        d = subprocess.run([sys.executable, "-m", "dhlearn.cli", "deploy", str(shipped), "--port", port,
                            "--goal", *map(str, GOAL), "--on-mcu", "--timeout", "8", "--json", str(out), "--quiet"],
                           capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
        assert d.returncode == 0, d.stdout + d.stderr
        res = json.loads(out.read_text())
        assert res["outcome"] == "success" and res["error_m"] < TOL_REACH and res["mcu"]["implementation"] == "PYTHON_SIM"
    finally:
        sim.terminate()
        sim.wait(10)
        for f in (sim.stdout, sim.stderr):
            f.close()  # type: ignore[union-attr]
