"""Deployment loop benchmark: one control step on the host, and the closed loop over a pty.

1. One step in process, batch 1, the same 2,000 states for every peer (medians, ratios):
   - torch, the env's path: ``ReachTask.observe`` + SB3 ``predict`` + ``ActionToTargets``;
   - torch, the exported module (:class:`dhlearn.policy.export.ExportedReachPolicy`);
   - ONNX Runtime ``session.run`` on the exported graph;
   - :meth:`PolicyRuntime.step` (ONNX Runtime plus the input and NaN checks deploy uses).
2. The closed loop (protocol v2: a session; then again with HMAC signing on both sides, side by
   side with the last v1 run recorded in the results file): ``dhlearn mcu-sim`` in its own process
   on a pty, :func:`dhlearn.deploy.deploy`
   here at 100 Hz for ``--seconds``: per step latency (JOINT_STATE received -> observation ->
   ONNX -> SET_JOINT_TARGETS written), the whole host cycle (GET_STATE sent -> ... -> frame
   written), the period actually kept, overruns.
3. Higher rates (200 .. 2000 Hz and flat out) for ``--seconds-rate`` each: the highest rate kept
   within 1% with no overrun is reported as sustainable.

Run:  .venv/bin/python benchmarks/bench_deploy.py [--run runs/reach_ppo] [--md benchmarks/results/deploy.md]
      add --realtime to run the loop (and the simulator) under SCHED_FIFO (needs root).
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from dhlearn.machine import machine_summary  # noqa: E402  (after the path insert)


def _load() -> str:
    try:
        return Path("/proc/loadavg").read_text().split()[0]
    except OSError:
        return "?"


def _timeit(f, n: int) -> np.ndarray:
    ts = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        f(i)
        ts[i] = time.perf_counter() - t
    return ts


def bench_step(run: Path, onnx_path: Path, n: int) -> list[tuple[str, float, float]]:
    import torch

    from dhlearn.policy.export import ExportedReachPolicy, load_run, random_states
    from dhlearn.policy.runtime import PolicyRuntime

    torch.set_num_threads(1)
    loaded = load_run(run)
    task, model = loaded["task"], loaded["model"]
    module = ExportedReachPolicy(model.policy, task, loaded["obs_norm"]).eval()
    q, qt, goal = random_states(task, n, seed=11)
    qn, qtn, gn = q.numpy(), qt.numpy(), goal.numpy()
    q64, qt64, g64 = qn.astype(np.float64), qtn.astype(np.float64), gn.astype(np.float64)
    rt = PolicyRuntime(onnx_path)
    feed = [{"q": qn[i:i + 1], "q_target": qtn[i:i + 1], "goal": gn[i:i + 1]} for i in range(n)]

    def env_path(i: int) -> None:
        with torch.no_grad():
            obs = task.observe(q[i:i + 1], qt[i:i + 1], goal[i:i + 1])
            a = model.predict(obs.numpy(), deterministic=True)[0]
            task.action_map(qt[i:i + 1], torch.as_tensor(a))

    def module_path(i: int) -> None:
        with torch.no_grad():
            module(q[i:i + 1], qt[i:i + 1], goal[i:i + 1])

    peers = {
        "torch: env observe + SB3 predict + action map": env_path,
        "torch: exported module": module_path,
        "ONNX Runtime session.run": lambda i: rt.session.run(None, feed[i]),
        "PolicyRuntime.step (deploy's call)": lambda i: rt.step(q64[i], qt64[i], g64[i]),
    }
    rows = []
    for name, f in peers.items():
        _timeit(f, min(n, 200))  # warm up
        ts = _timeit(f, n)
        rows.append((name, float(np.median(ts)), float(np.quantile(ts, 0.99))))
    # the answers agree (sanity: same inputs, same outputs)
    with torch.no_grad():
        ref = module(q[:64], qt[:64], goal[:64])[0].numpy()
    got = rt.step(q64[:64], qt64[:64], g64[:64]).q_target_next
    assert np.max(np.abs(ref - got)) < 1e-5
    return rows


class Sim:
    def __init__(self, realtime: bool, key_file: str | None = None) -> None:
        cmd = [sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--quiet"] + (["--key", key_file] if key_file else [])
        if realtime:
            cmd = ["chrt", "-f", "20", *cmd]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=ROOT)
        self.port = self.proc.stdout.readline().strip()  # type: ignore[union-attr]

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=10)


def loop(onnx_path: Path, goal: np.ndarray, rate: float, seconds: float, realtime: bool, signed: bool = False):
    """deploy() against mcu-sim on a pty, in a protocol v2 session; ``signed``: both sides share a
    fresh key (every frame HMAC-signed and verified)."""
    from dhlearn.deploy import deploy

    key = os.urandom(32) if signed else None
    with tempfile.TemporaryDirectory() as tmp:
        key_file = None
        if key is not None:
            key_file = os.path.join(tmp, "mcu.key")
            Path(key_file).write_text(key.hex())
        sim = Sim(realtime, key_file)
        try:
            return deploy(onnx_path, sim.port, goal, rate_hz=rate, timeout_s=seconds, settle=False,
                          stop_on_success=False, key=key)
        finally:
            sim.stop()


def v1_loop_figures(path: str | None) -> dict | None:
    """The last closed-loop run recorded in the results file before this one (protocol v1)."""
    import re

    if not path or not Path(path).exists():
        return None
    text = Path(path).read_text()
    cut = text.find(", protocol v2")  # v2 sections appended later are not v1 figures
    if cut >= 0:
        text = text[: text.rfind("## Deploy loop", 0, cut)]
    rows = re.findall(r"\| step: JOINT_STATE in -> observation -> ONNX -> SET_JOINT_TARGETS out \| ([\d.]+) ms \| ([\d.]+) ms", text)
    cyc = re.findall(r"\| host cycle: GET_STATE out -> state in -> step -> frame out \| ([\d.]+) ms \| ([\d.]+) ms", text)
    heads = re.findall(r"## Deploy loop, ([^\n]+)", text)
    if not rows:
        return None
    return {"step": tuple(map(float, rows[-1])), "cycle": tuple(map(float, cyc[-1])) if cyc else None,
            "when": heads[-1] if heads else "?"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default=str(ROOT / "runs/reach_ppo"), help="training run to export (default: the shipped one)")
    ap.add_argument("--states", type=int, default=2000)
    ap.add_argument("--seconds", type=float, default=10.0, help="length of the 100 Hz loop (s)")
    ap.add_argument("--seconds-rate", type=float, default=3.0, help="length of each higher-rate loop (s)")
    ap.add_argument("--rates", type=float, nargs="+", default=[200, 500, 1000, 2000])
    ap.add_argument("--realtime", action="store_true", help="SCHED_FIFO for the loop and the simulator")
    ap.add_argument("--md", default=None, help="append a results section to this markdown file")
    args = ap.parse_args()
    v1 = v1_loop_figures(args.md)

    from dhlearn.policy.export import export_policy

    run = Path(args.run)
    if not (run / "model.zip").exists():
        print(f"bench_deploy: no trained policy at {run} (train it, or pass --run)", file=sys.stderr)
        return 1
    if args.realtime:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
    lines: list[str] = []

    def out(s: str = "") -> None:
        print(s, flush=True)
        lines.append(s)

    with tempfile.TemporaryDirectory() as tmp:
        onnx_path, _ = export_policy(run, tmp, check_states=100)
        date = time.strftime("%Y-%m-%d %H:%M %Z")
        out(f"## Deploy loop, {date}{' (SCHED_FIFO)' if args.realtime else ''}, protocol v2 (sessions; and signing)")
        out("")
        out(f"Machine: {machine_summary()}, a shared VM (load average {_load()} at start; above 1, other jobs held a core). "
            f"Policy: {run}.")
        out("")
        out(f"### One control step in process, batch 1, {args.states} states (same inputs for every peer)")
        out("")
        out("| path | median | p99 | median vs PolicyRuntime.step |")
        out("|---|---|---|---|")
        rows = bench_step(run, onnx_path, args.states)
        base = rows[-1][1]
        for name, med, p99 in rows:
            out(f"| {name} | {med * 1e3:.3f} ms | {p99 * 1e3:.3f} ms | {med / base:.2f}x |")
        out("")

        from dhlearn.policy.runtime import PolicyRuntime

        goal = np.array([0.30, 0.15, -0.25])  # reachable; the loop runs on after reaching it
        assert np.linalg.norm(goal) < PolicyRuntime(onnx_path).meta.reach
        res = loop(onnx_path, goal, 100.0, args.seconds, args.realtime)
        lat, cyc = res.latency_s, res.cycle_s
        per = np.diff(res.t)
        out(f"### Closed loop over a pty at 100 Hz for {args.seconds:g} s (mcu-sim in its own process)")
        out("")
        out("| quantity | p50 | p99 | max |")
        out("|---|---|---|---|")
        out(f"| step: JOINT_STATE in -> observation -> ONNX -> SET_JOINT_TARGETS out | {np.median(lat) * 1e3:.3f} ms | "
            f"{np.quantile(lat, 0.99) * 1e3:.3f} ms | {lat.max() * 1e3:.3f} ms |")
        out(f"| host cycle: GET_STATE out -> state in -> step -> frame out | {np.median(cyc) * 1e3:.3f} ms | "
            f"{np.quantile(cyc, 0.99) * 1e3:.3f} ms | {cyc.max() * 1e3:.3f} ms |")
        out(f"| period kept (nominal 10 ms) | {np.median(per) * 1e3:.3f} ms | {np.quantile(per, 0.99) * 1e3:.3f} ms | "
            f"{per.max() * 1e3:.3f} ms |")
        out("")
        out(f"{res.steps} steps, mean rate {res.rate_hz:.2f} Hz, overruns {res.overruns}, outcome {res.outcome}; "
            f"link: {res.link.get('frames_lost', 0)} frames lost, {res.link.get('corrupted', 0)} corrupted, "
            f"{res.link.get('timeouts', 0)} timeouts. Step p99 target < 2 ms: "
            f"{'met' if np.quantile(lat, 0.99) < 2e-3 else 'NOT met'}.")
        out("")
        rs = loop(onnx_path, goal, 100.0, args.seconds, args.realtime, signed=True)
        out(f"### 100 Hz for {args.seconds:g} s: v1, v2 with sessions, v2 with sessions and signing (side by side)")
        out("")
        out("| run | step p50 | step p99 | host cycle p50 | host cycle p99 | period p99 | outcome |")
        out("|---|---|---|---|---|---|---|")
        if v1 is not None:
            c = v1["cycle"] or (math.nan, math.nan)
            out(f"| protocol v1 (the last run above: {v1['when']}) | {v1['step'][0]:.3f} ms | {v1['step'][1]:.3f} ms | "
                f"{c[0]:.3f} ms | {c[1]:.3f} ms | - | - |")
        for name, r in (("v2, sessions", res), ("v2, sessions + HMAC signing", rs)):
            per_r = np.diff(r.t)
            out(f"| {name} | {np.median(r.latency_s) * 1e3:.3f} ms | {np.quantile(r.latency_s, 0.99) * 1e3:.3f} ms | "
                f"{np.median(r.cycle_s) * 1e3:.3f} ms | {np.quantile(r.cycle_s, 0.99) * 1e3:.3f} ms | "
                f"{np.quantile(per_r, 0.99) * 1e3:.3f} ms | {r.outcome}, {r.steps} steps, {r.rate_hz:.1f} Hz |")
        out("")
        out(f"Step p99 < 2 ms with sessions: {'met' if np.quantile(res.latency_s, 0.99) < 2e-3 else 'NOT met'}; "
            f"with signing: {'met' if np.quantile(rs.latency_s, 0.99) < 2e-3 else 'NOT met'}.")
        out("")
        out(f"### Higher rates, {args.seconds_rate:g} s each")
        out("")
        out("| requested | achieved | overruns | period p99 | step p50 | step p99 | kept? |")
        out("|---|---|---|---|---|---|---|")
        best = 100.0
        for rate in [*args.rates, 1e6]:
            r = loop(onnx_path, goal, rate, args.seconds_rate, args.realtime)
            per = np.diff(r.t)
            kept = rate < 1e6 and r.overruns == 0 and r.rate_hz >= 0.99 * rate
            if kept:
                best = max(best, rate)
            label = "flat out" if rate >= 1e6 else f"{rate:g} Hz"
            out(f"| {label} | {r.rate_hz:.0f} Hz | {r.overruns} | {np.quantile(per, 0.99) * 1e3:.3f} ms | "
                f"{np.median(r.latency_s) * 1e3:.3f} ms | {np.quantile(r.latency_s, 0.99) * 1e3:.3f} ms | "
                f"{'yes' if kept else '-'} |")
        out("")
        out(f"Highest requested rate kept within 1% with no overrun: **{best:g} Hz**.")
        out("")
    if args.md:
        p = Path(args.md)
        p.parent.mkdir(parents=True, exist_ok=True)
        with p.open("a") as f:
            f.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
