"""Closed-loop deployment end to end: ``dhlearn mcu-sim`` on a real pty in its own process, and
``dhlearn deploy`` in another, with torch poisoned there (``sys.modules['torch'] = None``).

The references for the trajectory are independent of when the host's samples landed in real
time: every target sent is the env's policy step (``envs.reach.ReachEnv``, SB3's ``predict`` on
the env's own observation) from the state deploy measured, not the exported graph; and every
state measured is what the MCU's servo-tick model (dhlearn.actuator) gives for the targets it
accepted, at the ticks it accepted them (its own clock). Budget: about 35 s.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from dhlearn.deploy import DeployError, deploy
from dhlearn.policy.export import export_policy
from dhlearn.protocol._generated import TEST_WATCHDOG_PERIODS
from dhlearn.protocol.client import McuClient
from dhlearn.protocol.messages import FaultFlags, McuState
from policy_helpers import SHIPPED_RUNS, env_targets, make_resolved_rate_run, replay_mcu

SHIPPED = SHIPPED_RUNS / "reach_ppo"
TOL_REACH = 0.005  # m: the deploy loop's success radius
TOL_PARITY = 1e-4  # rad: a target deploy sent vs the env's policy step from the same measured state
TOL_REPLAY = 1e-6  # rad: a measured state vs the servo-tick replay of the accepted targets (float32 on the wire)
HOLD_TOL = 1e-6  # rad: a holding arm does not move between two reads (float32 on the wire)
START_S = 30.0  # s: a subprocess's start-up (imports, ONNX Runtime) on a loaded 2-core host
FAULT_WAIT_S = 5.0  # s: for the simulator to run again after SIGCONT and report its latched fault
# Where a test is not about the watchdog or the link timeout, neither must trip because a loaded
# host starved a process for a few hundred ms: the test build's watchdog (schema test_watchdog_periods) and a
# 2 s link timeout. The link-loss test keeps them ordered as deployed (watchdog < link timeout)
# with SIGSTOP making the loss certain, so it does not depend on the scheduler either.
RELAXED_SIM = ("--watchdog-periods", str(TEST_WATCHDOG_PERIODS))  # the schema's test_watchdog_periods
LOSS_SIM = ("--watchdog-periods", "20")  # 1 s
LINK_TIMEOUT_S = 2.0
LINK = ("--link-timeout", f"{LINK_TIMEOUT_S:g}")

DEPLOY = r"""
import sys
sys.modules["torch"] = None  # the deploy host runs without torch
from dhlearn.cli import main
rc = main(sys.argv[1:])
assert sys.modules["torch"] is None
sys.exit(rc)
"""


class Sim:
    """``dhlearn mcu-sim`` as a subprocess on a new pty."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--quiet", *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.port = self.proc.stdout.readline().strip()  # type: ignore[union-attr]
        assert self.port.startswith("/dev/"), self.proc.stderr.read()  # type: ignore[union-attr]

    def state(self):
        with McuClient(self.port, timeout=2.0) as c:
            return c.get_state()

    def wait_state(self, ok, what: str, deadline_s: float = FAULT_WAIT_S):
        """Poll the MCU's state until ``ok(state)``; fail naming ``what`` after ``deadline_s``.
        (A process just resumed by SIGCONT may first send what it computed before it stopped.)"""
        t_end = time.monotonic() + deadline_s
        while True:
            st = self.state()
            if ok(st) or time.monotonic() > t_end:
                break
            time.sleep(0.02)
        assert ok(st), f"{what}: still {st.state!r}, faults {st.faults!r} after {deadline_s} s"
        return st

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.terminate()
        self.proc.wait(timeout=10)


@pytest.fixture
def sim():
    sims: list[Sim] = []

    def start(*args: str) -> Sim:
        s = Sim(*args)
        sims.append(s)
        return s

    yield start
    for s in sims:
        s.stop()


@pytest.fixture(scope="module")
def resolved_rate(tmp_path_factory):
    run = make_resolved_rate_run(tmp_path_factory.mktemp("rr") / "resolved_rate")
    return run, export_policy(run, run / "export", check_states=100)[0]


@pytest.fixture(scope="module")
def slow_policy(tmp_path_factory):
    """Resolved rate at gain 0.1: approaches slowly, so a run lasts long enough to interrupt."""
    run = make_resolved_rate_run(tmp_path_factory.mktemp("slow") / "slow", gain=0.1)
    return run, export_policy(run, run / "export", check_states=100)[0]


@pytest.fixture(scope="module")
def shipped(shipped_exports):
    # the policy is shipped in the repository: its absence is a failure, not a skip
    assert (SHIPPED / "model.zip").exists(), f"no shipped policy at {SHIPPED}: run dhlearn train configs/train/reach_ppo.yaml"
    return SHIPPED, shipped_exports(SHIPPED.name)  # one export for the session (tests/conftest.py)


def _goal(seed: int) -> np.ndarray:
    """A reachable goal: the tool point of a random in-limit configuration (as the env draws)."""
    from dhlearn.reach.task import ReachTask

    u = torch.from_numpy(np.random.default_rng(seed).random((1, 6)))
    return ReachTask().goals_from_uniform(u)[0].double().numpy()


def _deploy_proc(onnx_path: Path, port: str, goal, out_json: Path, *extra: str) -> subprocess.Popen:
    args = ["deploy", str(onnx_path), "--port", port, "--goal", *[repr(float(v)) for v in goal],
            "--json", str(out_json), *extra]
    return subprocess.Popen([sys.executable, "-c", DEPLOY, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _wait_progress(proc: subprocess.Popen, lines: int = 1) -> None:
    """Block until deploy printed ``lines`` progress lines (one per 0.5 s of the loop). The
    first comes after the start-up; ``readline`` has no timeout of its own, so a deploy that
    hangs is killed after ``START_S`` (and the assertion shows what it printed)."""
    import threading

    watchdog = threading.Timer(START_S, proc.kill)
    watchdog.start()
    try:
        for _ in range(lines):
            line = proc.stdout.readline()  # type: ignore[union-attr]
            if not line.startswith("t "):
                proc.kill()
                out, err = proc.communicate()
                raise AssertionError(f"no progress line from deploy (got {line!r}, rc {proc.returncode}): {out}{err}")
    finally:
        watchdog.cancel()


@pytest.mark.parametrize("which", ["shipped", "resolved_rate"])
def test_deploy_reaches_goal_and_matches_env(which, request, sim, tmp_path):
    run, onnx_path = request.getfixturevalue(which)
    goal = _goal(7)
    s = sim(*RELAXED_SIM)
    proc = _deploy_proc(onnx_path, s.port, goal, tmp_path / "r.json", "--timeout", "30", *LINK)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, out + err
    assert "final tool error:" in out
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["outcome"] == "success" and res["error_m"] < TOL_REACH
    q = np.asarray(res["q"])
    assert res["steps"] >= 5 and q.shape == (res["steps"] + 1, 6)
    # every target is the env's policy step from the state deploy measured
    ref_targets = env_targets(run, res)
    assert np.max(np.abs(np.asarray(res["targets"]) - ref_targets)) < TOL_PARITY
    # every state is what the servo-tick model makes of the targets the MCU accepted, when it did
    from dhlearn.config import load_robot_config

    assert np.max(np.abs(q - replay_mcu(res, load_robot_config()))) < TOL_REPLAY  # the final state included
    # the kinematics (not the graph's tool output) agree that the goal is reached
    from dhlearn.robot import load_robot

    p = load_robot().fk(torch.as_tensor(q[-1]))[:3, 3].numpy()
    assert np.linalg.norm(p - goal) < TOL_REACH
    # the arm stays where deploy left it: disabled, holding
    st1 = s.state()
    time.sleep(0.1)
    st2 = s.state()
    assert st1.state == McuState.DISABLED
    assert np.max(np.abs(st1.q - q[-1])) < HOLD_TOL and np.max(np.abs(st2.q - st1.q)) < HOLD_TOL


def test_link_loss_watchdog_holds_and_deploy_exits_clearly(slow_policy, sim, tmp_path):
    _, onnx_path = slow_policy
    s = sim(*LOSS_SIM)
    proc = _deploy_proc(onnx_path, s.port, _goal(3), tmp_path / "r.json", "--timeout", "20", *LINK)
    _wait_progress(proc)
    s.proc.send_signal(signal.SIGSTOP)  # the MCU's link goes silent mid-run
    try:
        out, err = proc.communicate(timeout=60)
    finally:
        s.proc.send_signal(signal.SIGCONT)
    assert proc.returncode == 3, out + err
    assert "link lost" in err and "watchdog" in err
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["outcome"] == "link_lost" and res["steps"] >= 5
    st1 = s.wait_state(lambda st: st.state != McuState.ENABLED, "the watchdog latches a fault")
    time.sleep(0.15)
    st2 = s.state()
    assert st1.state == McuState.FAULT and st1.faults & FaultFlags.WATCHDOG
    assert st2.state == McuState.FAULT
    assert np.max(np.abs(st2.q - st1.q)) < HOLD_TOL  # holding
    # it holds the last target it accepted (reached within its period), not home nor the goal
    last = np.asarray(res["targets"][-1])
    assert np.max(np.abs(st1.q - last)) < HOLD_TOL
    assert np.max(np.abs(last - np.asarray(res["q"][0]))) > 0.01


def test_sim_killed_mid_run(slow_policy, sim, tmp_path):
    _, onnx_path = slow_policy
    s = sim(*RELAXED_SIM)
    proc = _deploy_proc(onnx_path, s.port, _goal(3), tmp_path / "r.json", "--timeout", "20", *LINK)
    _wait_progress(proc)
    s.proc.kill()
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 3, out + err
    assert "link lost" in err


def test_ctrl_c_disables_and_holds(slow_policy, sim, tmp_path):
    _, onnx_path = slow_policy
    s = sim(*RELAXED_SIM)
    proc = _deploy_proc(onnx_path, s.port, _goal(3), tmp_path / "r.json", "--timeout", "20", *LINK)
    _wait_progress(proc)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, out + err
    assert "interrupted" in err
    st1 = s.state()
    time.sleep(0.1)
    st2 = s.state()
    assert st1.state == McuState.DISABLED and not st1.faults
    assert np.max(np.abs(st2.q - st1.q)) < HOLD_TOL


def test_limits_mismatch_refused_before_enable(resolved_rate, sim, tmp_path, root):
    _, onnx_path = resolved_rate
    text = (root / "configs/robots/paper6r.yaml").read_text()
    assert "upper: 2.0943951, velocity: 2.0" in text
    other = tmp_path / "paper6r_other.yaml"
    other.write_text(text.replace("upper: 2.0943951, velocity: 2.0", "upper: 2.0, velocity: 2.0"))
    s = sim("--robot", str(other))
    proc = _deploy_proc(onnx_path, s.port, _goal(7), tmp_path / "r.json", *LINK)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, out + err
    assert "limits hash" in err and "refused" in err
    st = s.state()
    assert st.state == McuState.DISABLED  # never enabled, never moved
    from dhlearn.config import load_robot_config

    np.testing.assert_allclose(st.q, load_robot_config().home, atol=1e-6)


def test_widened_limits_with_the_old_hash_are_refused(resolved_rate, sim, tmp_path):
    """policy.json edited by hand: j1's limits widened, robot.limits_hash kept. Deploy recomputes
    the hash from the limits it is given and refuses before opening the port."""
    import shutil

    _, onnx_path = resolved_rate
    d = tmp_path / "edited"
    d.mkdir()
    shutil.copy(onnx_path, d / "policy.onnx")
    meta = json.loads(onnx_path.with_suffix(".json").read_text())
    meta["robot"]["lower"][0] -= 1.0
    meta["robot"]["upper"][0] += 1.0
    (d / "policy.json").write_text(json.dumps(meta))
    s = sim()
    with pytest.raises(DeployError, match="not the hash of its robot.lower/upper/velocity"):
        deploy(d / "policy.onnx", s.port, _goal(3))
    st = s.state()  # nobody opened a session, nothing moved
    from dhlearn.config import load_robot_config
    from dhlearn.protocol.messages import StatusFlags

    assert st.state == McuState.DISABLED and not st.status & StatusFlags.SESSION
    np.testing.assert_allclose(st.q, load_robot_config().home, atol=1e-6)


def test_bad_goal_and_port_refused_before_connecting(resolved_rate, tmp_path):
    _, onnx_path = resolved_rate
    with pytest.raises(DeployError, match="beyond the arm's reach"):
        deploy(onnx_path, "/nonexistent/port", [2.0, 0.0, 0.0])
    with pytest.raises(DeployError, match="3 finite numbers"):
        deploy(onnx_path, "/nonexistent/port", [0.1, float("nan"), 0.0])
    with pytest.raises(DeployError, match="cannot open"):
        deploy(onnx_path, str(tmp_path / "no_such_pty"), [0.3, 0.1, -0.2])
    with pytest.raises(DeployError, match="no such policy file"):
        deploy(tmp_path / "missing.onnx", "/nonexistent/port", [0.3, 0.1, -0.2])


def test_demo_chain_steps(resolved_rate, tmp_path):
    """The main job's chain (IK -> export -> mcu-sim on a pty -> deploy -> PNGs) on a given run.
    Not a watchdog test: the MCU (QEMU's C firmware where its toolchain is installed) is a test
    build with the schema's test watchdog, and the link timeout is relaxed as in the tests above."""
    from dhlearn.demo import DemoConfig, run_demo

    run, _ = resolved_rate
    lines: list[str] = []
    cfg = DemoConfig(out=tmp_path / "demo", run=run, steps=["ik-query", "export", "deploy", "reach-png"],
                     watchdog_periods=TEST_WATCHDOG_PERIODS, link_timeout=LINK_TIMEOUT_S)
    assert run_demo(cfg, echo=lines.append), "\n".join(lines)
    text = "\n".join(lines)
    assert "PASS  deploy" in text and "final tool error" in text
    assert cfg.context["deploy"].error_m < TOL_REACH
    for f in ("reach_path.png", "reach_distance.png", "policy/policy.onnx", "policy/policy.json"):
        assert (tmp_path / "demo" / f).stat().st_size > 1000


def test_demo_steps_fail_clearly_without_their_inputs(tmp_path):
    from dhlearn.demo import DemoConfig, run_demo

    lines: list[str] = []
    cfg = DemoConfig(out=tmp_path / "demo", run=tmp_path / "no_run", steps=["export", "deploy", "reach-png"])
    assert not run_demo(cfg, echo=lines.append)
    text = "\n".join(lines)
    assert "FAIL  export" in text and "no shipped policy" in text and "dhlearn train" in text
    assert "FAIL  deploy" in text and "no reach goal" in text
    assert "FAIL  reach-png" in text and "no deployed reach" in text
    assert not (tmp_path / "demo" / "reach_path.png").exists()


def test_session_lost_before_enable_is_reopened_once(resolved_rate):
    """The host stalls between HELLO and ENABLE past the MCU's watchdog: the session is gone;
    deploy opens a new one (checked like the first) and goes on, nothing moved meanwhile."""
    from dhlearn.config import load_robot_config
    from dhlearn.mcu.firmware import Firmware, FirmwareSettings
    from dhlearn.protocol.framing import FrameDecoder
    from dhlearn.protocol.messages import MsgType

    _, onnx_path = resolved_rate
    fw = Firmware(load_robot_config("paper6r"), FirmwareSettings(state_rate_hz=0), now=0.0)

    class StallingSerial:
        """In-process port; the first ENABLE arrives 1 s late (the session watchdog is 250 ms)."""

        def __init__(self) -> None:
            self.t0, self.offset, self.rx, self.stalled = time.monotonic(), 0.0, bytearray(), False

        def now(self) -> float:
            return time.monotonic() - self.t0 + self.offset

        def write(self, data: bytes) -> int:
            if not self.stalled and any(f.msg_type == MsgType.ENABLE for f in FrameDecoder().feed(bytes(data))):
                self.stalled, self.offset = True, self.offset + 1.0
            self.rx += fw.step(bytes(data), self.now())
            return len(data)

        def read(self, n: int) -> bytes:
            self.rx += fw.step(b"", self.now())
            out = bytes(self.rx[:n])
            del self.rx[:n]
            return out

        def close(self) -> None:
            pass

    port = StallingSerial()
    with McuClient("inproc", serial_port=port, timeout=0.5) as c:
        res = deploy(onnx_path, c, _goal(5), timeout_s=1.0, settle=False)
    assert port.stalled and fw.counters.sessions_opened == 2
    assert res.outcome in ("success", "timeout") and res.steps > 0


def test_replay_is_the_simulators_motion_mid_move():
    """The reference the deploy tests use (``replay_mcu``) against the simulated firmware itself,
    on a clock the test sets: targets far beyond a period's reach, samples at uneven times while
    the joints still move at their limits, so one servo tick early or late shows (1.5e-3 rad)."""
    from dhlearn.config import load_robot_config
    from dhlearn.mcu.firmware import Firmware, FirmwareSettings
    from policy_helpers import replay_mcu

    cfg = load_robot_config("paper6r")
    fw = Firmware(cfg, FirmwareSettings(state_rate_hz=0), now=0.0)
    clock = [0.0123]

    class Port:
        """In-process serial on the test's clock."""

        def __init__(self) -> None:
            self.rx = bytearray()

        def write(self, data: bytes) -> int:
            self.rx += fw.step(bytes(data), clock[0])
            return len(data)

        def read(self, n: int) -> bytes:
            self.rx += fw.step(b"", clock[0])
            out = bytes(self.rx[:n])
            del self.rx[:n]
            return out

        def close(self) -> None:
            pass

    rng = np.random.default_rng(0)
    lo, hi = np.asarray(cfg.lower), np.asarray(cfg.upper)
    with McuClient("inproc", serial_port=Port(), timeout=0.5) as c:
        c.handshake(cfg)
        c.enable()
        st = c.get_state()
        q, t_s, t_a, targets = [st.q], [st.t_us], [], []
        for _ in range(12):
            target = rng.uniform(lo, hi)  # mostly more than a 50 ms move away
            clock[0] += rng.uniform(0.0, 0.004)
            t_a.append(c.exchange(target).t_us)
            targets.append(target)
            clock[0] += rng.uniform(0.030, 0.070)
            st = c.get_state()
            q.append(st.q)
            t_s.append(st.t_us)
    res = {"q": np.asarray(q).tolist(), "targets": np.asarray(targets).tolist(), "mcu_t_us": t_s, "accept_t_us": t_a,
           "mcu": {"servo_rate_hz": fw.settings.servo_rate_hz}}
    q = np.asarray(q)
    moving = np.abs(np.diff(q, axis=0)) > 0.9 * np.asarray(cfg.velocity) * 0.030  # at the limit over a sample gap
    assert moving.sum() >= 12  # the check below sees tick timing
    assert np.max(np.abs(q - replay_mcu(res, cfg))) < TOL_REPLAY
