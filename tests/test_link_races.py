"""What the host reads when the link runs late: a late answer to the previous client's frame is
not this client's answer, and a session that ended under a run is explained by the MCU's state.

The failure this pins down (`bench_goal_mode.py`, host mode through QEMU: "the MCU left ENABLED"
with no fault latched, 1 of 20 goals quiet, 7 of 20 at load 13): each goal first runs a clearing
client (HELLO seq 0, CLEAR seq 1, and on close END_SESSION seq 2, not waited for), then deploy
opens the same port (HELLO seq 0, GET_STATE seq 1, ENABLE seq 2). Every client counts its frames
from seq 0, so when the MCU's ACK of that END_SESSION comes back after the new client opened (QEMU
and the relay pty are slow under load), it names seq 2 and was taken as the ACK of ENABLE before
the MCU had read ENABLE; deploy's next state read then showed the arm DISABLED, session open, no
fault: the MCU never disabled anything. Frame logs of 8 such runs all show that ACK
(``Ack(seq=2, msg_type=END_SESSION)``) received by the deploy client just after its HELLO.

Here the link is modelled the way it behaves then: one simulated MCU behind a port that delivers
host bytes ``LAG_S`` after they were written, on a clock that advances per read (so nothing here
depends on how fast this host runs), with the state stream on.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from dhlearn.config import load_robot_config
from dhlearn.deploy import deploy
from dhlearn.mcu.firmware import Firmware, FirmwareSettings
from dhlearn.policy.export import export_policy
from dhlearn.protocol.client import McuClient
from dhlearn.protocol.messages import McuState, MsgType
from policy_helpers import make_resolved_rate_run

CFG = load_robot_config("paper6r")
READ_DT_S = 0.0005  # s of MCU time per read of the port
LAG_S = 0.02  # s from a host write to the MCU reading it: two stream periods at 100 Hz


@pytest.fixture(scope="module")
def onnx(tmp_path_factory):
    run = make_resolved_rate_run(tmp_path_factory.mktemp("rr") / "resolved_rate")
    return export_policy(run, run / "export", check_states=10)[0]


class Link:
    """One MCU, one port, clients that open it in turn (like a pty relay)."""

    def __init__(self) -> None:
        self.fw = Firmware(CFG, FirmwareSettings(state_rate_hz=100), now=0.0)
        self.now = 0.0
        self.to_mcu: deque[tuple[float, bytes]] = deque()
        self.rx = bytearray()  # the port's input buffer (MCU -> host)

    def tick(self) -> None:
        self.now += READ_DT_S
        data = b""
        while self.to_mcu and self.to_mcu[0][0] <= self.now:
            data += self.to_mcu.popleft()[1]
        self.rx += self.fw.step(data, self.now)

    def port(self) -> "Port":
        return Port(self)


class Port:
    """A pyserial-like view of the link for one client (no fd: the client polls)."""

    def __init__(self, link: Link) -> None:
        self.link = link

    def write(self, data: bytes) -> int:
        self.link.to_mcu.append((self.link.now + LAG_S, bytes(data)))
        return len(data)

    def read(self, n: int) -> bytes:
        self.link.tick()
        out = bytes(self.link.rx[:n])
        del self.link.rx[:n]
        return out

    def reset_input_buffer(self) -> None:
        self.link.rx.clear()  # what came before this client opened (the answer below comes later)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


def _clearing_client(link: Link) -> None:
    """What bench_goal_mode.py runs before each goal: HELLO, CLEAR, close (END_SESSION, not waited for)."""
    with McuClient("inproc", serial_port=link.port(), timeout=1.0) as c:
        c.handshake(CFG)
        c.clear()
    assert link.to_mcu, "the END_SESSION must still be on its way (the case under test)"


def test_a_late_ack_of_the_previous_clients_end_session_is_not_the_ack_of_enable():
    link = Link()
    _clearing_client(link)
    with McuClient("inproc", serial_port=link.port(), timeout=1.0) as c:
        c.handshake(CFG)
        c.get_state()
        ack = c.enable()
        assert ack.msg_type == MsgType.ENABLE and ack.state == McuState.ENABLED
        assert link.fw.state == McuState.ENABLED  # the MCU had read ENABLE when enable() returned
        assert c.stats.stale_replies == 1  # the END_SESSION's ACK, counted and dropped
        st = c.get_state()
        assert st.state == McuState.ENABLED


def test_deploy_after_a_clearing_client_is_not_left_guessing(onnx):
    """Host-mode deploy as the benchmark runs it: before the fix its first state read found the
    arm DISABLED ("the MCU left ENABLED"), after 0 steps."""
    link = Link()
    _clearing_client(link)
    goal = np.array([0.30, 0.10, 0.30])  # within reach (0.557 m)
    with McuClient("inproc", serial_port=link.port(), timeout=1.0) as c:
        res = deploy(onnx, c, goal, timeout_s=0.5, settle=False)
    assert res.outcome in ("success", "timeout"), res.message
    assert res.steps > 0
    assert res.link["stale_replies"] == 1


def test_a_watchdog_trip_seen_as_no_session_is_reported_as_the_watchdog(onnx):
    """The MCU's watchdog trips between the state deploy read (ENABLED) and its next target: the
    target is refused NO_SESSION (the trip ended the session). Deploy reads the MCU's state then
    and reports the latched watchdog fault, not a bare refusal (before: outcome "refused",
    "MCU refused SET_JOINT_TARGETS: NO_SESSION")."""
    from dhlearn.protocol.framing import FrameDecoder

    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0), now=0.0)
    clock = [0.0]

    class StallAfterState:
        """Answers at once; after the 3rd GET_STATE's answer the MCU's clock jumps 1 s (the host
        stalled): the answer it already gave says ENABLED, the next command finds no session."""

        def __init__(self) -> None:
            self.rx, self.gets = bytearray(), 0

        def write(self, data: bytes) -> int:
            self.rx += fw.step(bytes(data), clock[0])
            self.gets += sum(f.msg_type == MsgType.GET_STATE for f in FrameDecoder().feed(bytes(data)))
            if self.gets == 3 and fw.counters.watchdog_trips == 0 and clock[0] < 1.0:
                clock[0] += 1.0
            return len(data)

        def read(self, n: int) -> bytes:
            clock[0] += READ_DT_S
            self.rx += fw.step(b"", clock[0])
            out = bytes(self.rx[:n])
            del self.rx[:n]
            return out

        def close(self) -> None:
            pass

    with McuClient("inproc", serial_port=StallAfterState(), timeout=1.0) as c:
        res = deploy(onnx, c, np.array([0.30, 0.10, 0.30]), timeout_s=5.0, settle=False)
    assert fw.counters.watchdog_trips == 1 and fw.state == McuState.FAULT
    assert res.outcome == "fault", res.message
    assert "NO_SESSION" in res.message and "watchdog tripped" in res.message, res.message
