"""Host mode vs goals-only mode (the policy on the MCU), over the link, one run, same goals.

Both against the C firmware built with the shipped policy (``make -C firmware POLICY=dir``)
under QEMU mps2-an386 (``dhlearn mcu-sim --firmware qemu --elf``), the same process, the same
held-out goals (the first N of the 1,000 evaluation goals, seed ``EVAL_SEED``), in turn:

- host mode: ``dhlearn.deploy.deploy`` (GET_STATE -> ONNX Runtime on the host -> SET_JOINT_TARGETS
  every control period);
- goals-only mode: ``dhlearn.deploy_goal.deploy_on_mcu`` (SET_GOAL once; the exported C step runs
  on the emulated Cortex-M4F every control period; the host heartbeats and reads JOINT_STATE).

Each mode runs the whole goal sequence in turn; each goal starts where the previous goal left
the arm (the MCU cannot be reset to the env's random start pose over the protocol), so a mode's
start poses are its own previous end poses (the first goal of each mode starts where the last
run left the arm). Reach success (within 5 mm, the env's criterion) and time to the goal.
Over the link each goal takes about a second, so N is small; the 1,000-goal comparison is the
closed loop of ``bench_firmware.py`` (the C step vs ONNX Runtime on the host, env actuator model).

    python benchmarks/bench_goal_mode.py --goals 20 --results benchmarks/results/goal_mode.md
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dhlearn.config import load_robot_config  # noqa: E402
from dhlearn.deploy import DeployError, deploy  # noqa: E402
from dhlearn.deploy_goal import deploy_on_mcu  # noqa: E402
from dhlearn.machine import machine_summary  # noqa: E402
from dhlearn.policy.runtime import PolicyRuntime  # noqa: E402
from dhlearn.protocol._generated import WATCHDOG_PERIODS  # noqa: E402
from dhlearn.protocol.client import McuClient, McuError  # noqa: E402

CFG = load_robot_config("paper6r")

TIMEOUT_S = 8.0  # s per goal
TOL_M = 0.005
OTHER_FAULT_NOTE = ('"fault (other)": the run ended on a JOINT_STATE that was not ENABLED with no fault latched; deploy\'s '
                    "message (on stderr) says what the MCU reported. Until 2026-12-15 this was the client taking the "
                    "late ACK of the previous client's END_SESSION (seq 2) for the ACK of its own ENABLE (seq 2); "
                    "the client now matches replies on seq and type (tests/test_link_races.py).")
WD_MS = WATCHDOG_PERIODS * 1000.0 / CFG.control.rate_hz  # the shipping firmware's session watchdog
LINK_TIMEOUT_S = 1.0  # s: a loaded 2-core machine; the deploy default is 0.3


def _clear(port: str, tries: int = 5) -> None:
    """HELLO + CLEAR; retried: on a loaded machine the session may time out in between."""
    for k in range(tries):
        try:
            with McuClient(port, timeout=LINK_TIMEOUT_S) as c:
                c.handshake(CFG)
                c.clear()
            return
        except McuError:
            if k == tries - 1:
                raise


def held_out_goals(run: Path, n: int) -> np.ndarray:
    import torch  # the task's goal sampler (torch); a benchmark, not a runtime path

    from dhlearn.evaluate import DEFAULT_GOALS, EVAL_SEED
    from dhlearn.policy.export import load_run

    task = load_run(run)["task"]
    u = torch.from_numpy(np.random.default_rng(EVAL_SEED).random((DEFAULT_GOALS, task.n_draw)))
    return task.reset_from_uniform(u)[2].numpy()[:n].astype(np.float64)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--goals", type=int, default=20)
    ap.add_argument("--results", type=Path, default=None)
    args = ap.parse_args()
    load_start = os.getloadavg()

    from dhlearn.policy.export import export_policy
    from dhlearn.policy.export_c import export_c

    run = ROOT / "runs" / "reach_ppo"
    with tempfile.TemporaryDirectory() as tmp:
        tmp_p = Path(tmp)
        onnx_path = export_policy(run, tmp_p / "pol", check_states=10)[0]
        export_c(onnx_path, onnx_path.with_name("policy.json"), tmp_p / "c")
        r = subprocess.run(["make", "-C", str(ROOT / "firmware"), f"O={tmp_p / 'build'}", f"POLICY={tmp_p / 'c'}",
                            str(tmp_p / "build" / "mps2_an386" / "dhl_fw.elf")], capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr
        elf = tmp_p / "build" / "mps2_an386" / "dhl_fw.elf"
        goals = held_out_goals(run, args.goals)
        rt = PolicyRuntime(onnx_path)
        rows: dict[str, list[tuple[bool, float, float]]] = {"host mode": [], "goals-only (policy on the MCU)": []}
        outcomes: dict[str, dict[str, int]] = {k: {} for k in rows}
        stale = {k: 0 for k in rows}  # late answers to the previous client's frames, dropped by the client
        notes: list[str] = []  # every run that did not succeed, with deploy's message
        p = subprocess.Popen([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--quiet", "--firmware", "qemu",
                              "--elf", str(elf)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        try:
            port = p.stdout.readline().strip()  # type: ignore[union-attr]
            assert port.startswith("/dev/"), p.stderr.read()  # type: ignore[union-attr]
            for name, fn in (("host mode", deploy), ("goals-only (policy on the MCU)", deploy_on_mcu)):
                for i, g in enumerate(goals):
                    _clear(port)  # a fault latched by the previous run (a stalled host under load) is cleared
                    try:
                        res = fn(rt, port, g, timeout_s=TIMEOUT_S, tol_m=TOL_M, link_timeout_s=LINK_TIMEOUT_S)
                    except DeployError as e:  # counted as a failure, said on stderr
                        print(f"{name}: goal {g.tolist()}: refused: {e}", file=sys.stderr)
                        rows[name].append((False, float("nan"), float("nan")))
                        outcomes[name]["refused"] = outcomes[name].get("refused", 0) + 1
                        notes.append(f"- {name}, goal {i}: refused before enabling: {e}")
                        continue
                    stale[name] += int(res.link.get("stale_replies", 0))
                    t_goal = float(res.t[-1]) if res.ok and len(res.t) else float("nan")
                    rows[name].append((res.ok, res.error_m, t_goal))
                    key = res.outcome
                    if res.outcome == "fault":  # which: the watchdog, an e-stop, or the policy's output refused
                        key = ("fault (watchdog)" if "watchdog" in res.message else
                               "fault (left goals-only mode)" if "goals-only" in res.message else "fault (other)")
                        print(f"{name}: goal {g.tolist()}: {res.message}", file=sys.stderr)
                    outcomes[name][key] = outcomes[name].get(key, 0) + 1
                    if not res.ok:
                        notes.append(f"- {name}, goal {i}: {key} after {res.steps} steps: {res.message}")
        finally:
            p.send_signal(signal.SIGINT)
            p.wait(30)
    load = os.getloadavg()
    lines = [
        "# Host mode vs goals-only mode over the link (bench_goal_mode.py)", "",
        f"- machine: {machine_summary()}",
        f"- date: {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC; load average (1, 5, 15 min) at the start "
        f"{load_start[0]:.2f} {load_start[1]:.2f} {load_start[2]:.2f}, at the end {load[0]:.2f} {load[1]:.2f} "
        f"{load[2]:.2f} (2 cores shared)",
        "- MCU: the C firmware with the shipped reach_ppo policy compiled in (make POLICY=dir), QEMU 7.2 mps2-an386",
        f"- timeouts: watchdog {WD_MS:g} ms (the firmware's), link timeout {LINK_TIMEOUT_S:g} s; a fault latched by a run is "
        "cleared before the next",
        f"- goals: the first {len(goals)} of the 1,000 held-out evaluation goals, the whole sequence in one mode, then "
        "in the other; each goal starts where the previous goal left the arm; success = tool within 5 mm (the env's), timeout 8 s", "",
        "| mode | reach success | outcomes | final error median (mm) | time to goal median (s) |", "|---|---|---|---|---|",
    ]
    for name, rr in rows.items():
        ok = np.array([x[0] for x in rr])
        err = np.array([x[1] for x in rr]) * 1e3
        tg = np.array([x[2] for x in rr])
        oc = ", ".join(f"{k} {v}" for k, v in sorted(outcomes[name].items()))
        lines.append(f"| {name} | {ok.sum()}/{len(ok)} ({ok.mean():.1%}) | {oc} | {np.nanmedian(err):.2f} | "
                     f"{np.nanmedian(tg) if ok.any() else float('nan'):.2f} |")
    lines += ["", "Late answers to the previous client's frames (its END_SESSION's ACK, arriving after the next "
              "client opened the port), counted and dropped by the client (`stale_replies`): "
              + ", ".join(f"{k} {v}" for k, v in stale.items()) + ".", ""]
    if notes:
        lines += ["Runs that did not succeed (deploy's own message):", "", *notes, ""]
    lines += ["A watchdog fault is the MCU holding the arm because the host's next command came more than "
              f"{WD_MS:g} ms after its last one (the host process stalled; see the load average); goals-only mode needs "
              "only a heartbeat per period, host mode a GET_STATE, an ONNX step and SET_JOINT_TARGETS, so it stalls "
              "more often. On a loaded machine these figures measure the host, not the policies.",
              ""]
    if any("fault (other)" in o for o in outcomes.values()):
        lines += [OTHER_FAULT_NOTE, ""]
    lines += ["The 1,000-goal comparison (closed loop of the exported C step vs ONNX Runtime on the host, "
              "env actuator model, no link) is in firmware.md (bench_firmware.py).", ""]
    text = "\n".join(lines)
    print(text)
    if args.results:
        args.results.write_text(text)


if __name__ == "__main__":
    main()
