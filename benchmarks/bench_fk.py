"""FK, Jacobian and FK+backward: dhlearn vs pytorch-kinematics, side by side in one process.

Same inputs (random in-limit configurations of the arm, float32), same thread count. The two
sides are timed in alternation, round after round, so machine noise hits both alike; each
figure is the median over rounds. Prints a table and, with --results, writes a Markdown file.

    python benchmarks/bench_fk.py                       # quick look
    python benchmarks/bench_fk.py --results benchmarks/results/fk.md
"""

from __future__ import annotations

import argparse
import datetime as dt
import statistics
import time

import pytorch_kinematics as pk
import torch

import dhlearn
from dhlearn.machine import machine_summary
from dhlearn.urdf import TOOL_LINK


def timed(f, min_time: float) -> float:
    """Seconds per call of f, from repeated calls lasting at least min_time."""
    f()
    n, t0 = 0, time.perf_counter()
    while True:
        f()
        n += 1
        el = time.perf_counter() - t0
        if el >= min_time:
            return el / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default="paper6r")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 1000, 100_000])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--min-time", type=float, default=0.2, help="seconds per timing sample")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--results", help="write a Markdown results file here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    robot = dhlearn.load_robot(args.robot)
    chain = pk.build_serial_chain_from_urdf(robot.to_urdf().encode(), TOOL_LINK)  # float32
    rows = []
    for B in args.batches:
        q = robot.random_q(B, torch.Generator().manual_seed(B)).float()
        qg = q.clone().requires_grad_(True)

        def ours_bwd():
            qg.grad = None
            robot.fk(qg)[..., :3, 3].sum().backward()

        def pk_bwd():
            qg.grad = None
            chain.forward_kinematics(qg).get_matrix()[..., :3, 3].sum().backward()

        cases = {
            "FK": (lambda: robot.fk(q), lambda: chain.forward_kinematics(q).get_matrix()),
            "Jacobian": (lambda: robot.jacobian(q), lambda: chain.jacobian(q)),
            "FK + backward": (ours_bwd, pk_bwd),
        }
        for name, (f_ours, f_pk) in cases.items():
            ours, peer = [], []
            for _ in range(args.rounds):
                ours.append(timed(f_ours, args.min_time))
                peer.append(timed(f_pk, args.min_time))
            mo, mp = statistics.median(ours), statistics.median(peer)
            rows.append((name, B, mo, mp))
            print(f"{name:<14} B={B:>7}  dhlearn {mo * 1e3:9.4f} ms ({B / mo / 1e6:8.2f} M/s)   "
                  f"pytorch-kinematics {mp * 1e3:9.4f} ms ({B / mp / 1e6:7.3f} M/s)   ratio {mp / mo:6.1f}x", flush=True)

    if args.results:
        lines = [
            "# FK / Jacobian benchmark: dhlearn vs pytorch-kinematics",
            "",
            f"- date: {dt.datetime.now().strftime('%Y-%m-%d %H:%M')}",
            f"- machine: {machine_summary()}",
            f"- torch {torch.__version__}, pytorch-kinematics {getattr(pk, '__version__', '0.10')}, {args.threads} threads, float32",
            f"- robot: {args.robot}; inputs: random in-limit configurations, the same for both",
            f"- method: the two sides alternate, {args.rounds} rounds of >= {args.min_time} s each; medians",
            f"- command: `python benchmarks/bench_fk.py --results {args.results}`",
            "",
            "| case | batch | dhlearn ms | dhlearn M/s | pytorch-kinematics ms | pk M/s | ratio |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for name, B, mo, mp in rows:
            lines.append(f"| {name} | {B} | {mo * 1e3:.4f} | {B / mo / 1e6:.2f} | {mp * 1e3:.4f} | {B / mp / 1e6:.3f} | {mp / mo:.1f}x |")
        with open(args.results, "w") as fh:
            fh.write("\n".join(lines) + "\n")
        print(f"wrote {args.results}")


if __name__ == "__main__":
    main()
