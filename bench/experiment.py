"""Benchmark of the main job: wall time of ``space-robot experiment``, strategies one after the other or side by side.

Run: ``python bench/experiment.py [--modes offline,lockstep] [--seconds 20] [--repeats 1]``.

For each mode, the paper's two strategies (``--strategy paper``) on ``config/scenarios/repeated_impulses.yaml``
cut to ``--seconds`` simulated seconds (its first contacts included), run through the CLI as a user runs it,
once with ``--jobs 1`` and once with ``--jobs 2``, interleaved (the machine is shared: only numbers taken side
by side are comparable). Prints the wall time of each, the simulated seconds per wall second (both runs
together), the ratio, and an estimate of the default main job (2 x 250 s) from the measured rate. The whole
main job is measured by running it: ``time space-robot experiment`` (README, Performance).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "config" / "scenarios" / "repeated_impulses.yaml"


def cut_scenario(seconds: float, folder: Path) -> Path:
    """The default scenario cut to ``seconds`` (contacts that start later dropped, the last one clipped)."""
    doc = yaml.safe_load(SCENARIO.read_text())
    doc["duration"] = seconds
    doc["contacts"] = [c for c in doc.get("contacts", []) if c["start"] + c["duration"] <= seconds]
    path = folder / f"cut_{seconds:g}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def run(scenario: Path, mode: str, jobs: int, out: Path) -> float:
    """Wall seconds of one ``space-robot experiment`` (both strategies, figures and summary included)."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "satellite_sim.cli", "experiment", "--scenario", str(scenario),
                           "--mode", mode, "--jobs", str(jobs), "--out", str(out)],
                          capture_output=True, text=True, timeout=3600)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"experiment failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modes", default="offline,lockstep")
    ap.add_argument("--seconds", type=float, default=30.0, help="simulated seconds per strategy (first push at 20 s)")
    ap.add_argument("--repeats", type=int, default=1)
    a = ap.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores)")
    with tempfile.TemporaryDirectory(prefix="bench_experiment_") as tmp:
        folder = Path(tmp)
        scenario = cut_scenario(a.seconds, folder)
        for mode in a.modes.split(","):
            walls: dict[int, list[float]] = {1: [], 2: []}
            for r in range(a.repeats):
                for jobs in (1, 2):
                    walls[jobs].append(run(scenario, mode, jobs, folder / f"{mode}_{jobs}_{r}"))
            sim = 2 * a.seconds
            med = {j: statistics.median(w) for j, w in walls.items()}
            for jobs in (1, 2):
                print(f"{mode:9s} jobs {jobs}: {med[jobs]:7.1f} s wall (median of {a.repeats}; each "
                      f"{', '.join(f'{w:.1f}' for w in walls[jobs])}), {sim / med[jobs]:5.2f} sim s / wall s")
            print(f"{mode:9s} side by side / one after the other: {med[1] / med[2]:.2f}x faster; the default main "
                  f"job (2 x 250 s) at this rate: ~{500.0 / (sim / med[2]) / 60:.1f} min")
    print(f"load average at end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
