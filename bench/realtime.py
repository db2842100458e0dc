"""Real time against issue 22's criterion (run by hand; numbers in its output).

    python bench/realtime.py [--runs 5] [--scenario config/scenarios/quick.yaml] [--strategy com_control]
                             [--rt-priority 50] [--layout composed] [--out DIR]

Runs ``space-robot experiment`` once in lockstep (the reference) and then ``--runs`` times in real time, and
prints for each real-time run what the criterion asks: the share of the arm's and the satellite's steps in the
bag (``loop_coverage``), their faults (misses, late steps) as a share of their steps, the loops' lateness
(median / p99 / max), every other node's faults, the controller's answers' lateness against their states' stamps,
and the base force and torque impulses against lockstep's.
The last lines give the medians and how many runs met each part of the criterion
(>= 99.5 % of the steps published, faults <= 0.5 % of the steps, base impulse within 15 % of lockstep). Each run
also prints the share of the machine's CPU time stolen by the hypervisor meanwhile (``/proc/stat``; a hypervisor
may not report it), and what a bare 1 ms sleep loop at a SCHED_FIFO priority above the suite's overslept during
the run (median / p99 / max, and how often by more than 1 ms): a loop nothing inside the machine can preempt, so its
gaps are the host's. Neither can any scheduling policy inside this machine win back.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STEPS = {"arm_node": "/arm/joint_states", "satellite_node": "/satellite/odom"}


def run(out: Path, mode: str, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, "-m", "satellite_sim.cli", "experiment", "--mode", mode, "--scenario", args.scenario,
           "--strategy", args.strategy, "--out", str(out), "--layout", args.layout]
    if mode == "realtime":
        cmd += ["--rt-priority", str(args.rt_priority)]
    done = subprocess.run(cmd, check=False, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if not (out / "summary.json").exists():
        sys.exit(f"{' '.join(cmd)} failed (exit {done.returncode}):\n{done.stderr[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    return summary["strategies"][args.strategy]


PROBE = r"""
import os, signal, sys, time
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[2])))
gaps = []
stop = []
signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
t = time.perf_counter()
while not stop:
    time.sleep(1e-3)
    now = time.perf_counter()
    gaps.append(now - t - 1e-3)
    t = now
gaps.sort()
with open(sys.argv[1], "w") as f:
    f.write(f"{len(gaps)} {gaps[len(gaps) // 2]} {gaps[int(len(gaps) * 0.99)]} {gaps[-1]} "
            f"{sum(g > 1e-3 for g in gaps)}")
"""
"""A 1 ms sleep loop at a SCHED_FIFO priority above the suite's: how late the machine itself wakes a thread that
nothing inside it can preempt (what it oversleeps; gaps of more than 1 ms are the host's)."""


def cpu_times() -> list[int]:
    """The machine's CPU time counters (``/proc/stat``: user ... steal), all CPUs summed."""
    return [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]


def steal_share(before: list[int], after: list[int]) -> float:
    """The share of the CPUs' time the hypervisor gave to other guests between two readings."""
    d = [b - a for a, b in zip(before, after, strict=True)]
    return d[7] / max(sum(d), 1)


def row(s: dict, ref: dict) -> dict:
    r: dict = {}
    for node, topic in STEPS.items():
        cov = s["loop_coverage"][topic]
        health = s["node_health"].get(node, {})
        faults = sum(int(v) for v in health.get("faults", {}).values())
        r[node] = {"coverage": cov["fraction"], "faults": faults, "fault_share": faults / max(cov["expected"], 1),
                   "lateness_us": health.get("lateness_us", {}), "fault_kinds": health.get("faults", {})}
    r["others"] = {n: h.get("faults", {}) for n, h in s["node_health"].items() if n not in STEPS and h.get("faults")}
    r["controller_lateness_us"] = s["node_health"].get("controller_node", {}).get("lateness_us", {})
    r["force_ratio"] = s["base_force_impulse_total_Ns"] / ref["base_force_impulse_total_Ns"]
    r["torque_ratio"] = s["base_torque_impulse_total_Nms"] / ref["base_torque_impulse_total_Nms"]
    return r


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--scenario", default="config/scenarios/quick.yaml")
    p.add_argument("--strategy", default="com_control")
    p.add_argument("--rt-priority", type=int, default=50)
    p.add_argument("--layout", default="composed")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args()
    base = args.out or Path(tempfile.mkdtemp(prefix="bench_realtime_"))
    print(f"load average at start: {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores)")
    ref = run(base / "lockstep", "lockstep", args)
    print(f"lockstep reference: base impulse {ref['base_force_impulse_total_Ns']:.3f} N s, "
          f"{ref['base_torque_impulse_total_Nms']:.3f} N m s")
    rows = []
    for i in range(args.runs):
        before = cpu_times()
        probe_out = base / f"probe_{i}.txt"
        probe = subprocess.Popen([sys.executable, "-c", PROBE, str(probe_out), str(min(args.rt_priority + 10, 99))])
        try:
            r = row(run(base / f"realtime_{i}", "realtime", args), ref)
        finally:
            probe.terminate()
            probe.wait()
        r["steal"] = steal_share(before, cpu_times())
        n, med, p99, worst, over = probe_out.read_text().split() if probe_out.exists() else ("0",) * 5
        r["probe"] = f"{float(med) * 1e6:.0f}/{float(p99) * 1e6:.0f}/{float(worst) * 1e6:.0f} us, {over} over 1 ms"
        rows.append(r)
        parts = []
        for node in STEPS:
            n = r[node]
            lat = n["lateness_us"]
            parts.append(f"{node.split('_')[0]}: {100 * n['coverage']:.2f} % published, faults {n['faults']} "
                         f"({100 * n['fault_share']:.2f} %: {n['fault_kinds']}), lateness "
                         f"{lat.get('median')}/{lat.get('p99')}/{lat.get('max')} us")
        print(f"run {i}: " + "; ".join(parts) + f"; others {r['others'] or 'none'}; controller's answers "
              f"{'/'.join(str(v) for v in r['controller_lateness_us'].values())} us after their states; "
              f"impulse {r['force_ratio']:.4f} / {r['torque_ratio']:.4f} x lockstep; steal {100 * r['steal']:.1f} %; "
              f"a 1 ms FIFO probe oversleeps {r['probe']}",
              flush=True)
    cov_ok = sum(all(r[n]["coverage"] >= 0.995 for n in STEPS) for r in rows)
    fault_ok = sum(all(r[n]["fault_share"] <= 0.005 for n in STEPS) and not r["others"] for r in rows)
    imp_ok = sum(abs(r["force_ratio"] - 1) <= 0.15 for r in rows)
    for node in STEPS:
        print(f"{node}: fault share median {100 * statistics.median(r[node]['fault_share'] for r in rows):.3f} % "
              f"(max {100 * max(r[node]['fault_share'] for r in rows):.3f} %)")
    print(f"criterion met: coverage {cov_ok}/{len(rows)}, faults {fault_ok}/{len(rows)}, impulse {imp_ok}/{len(rows)}")
    print(f"load average at end: {os.getloadavg()[0]:.2f}; runs in {base}")


if __name__ == "__main__":
    main()
