"""Start and stop one of the project's nodes as its own process (``python -m <module> --ros-args ...``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def start_node(module: str, params_file: Path, *ros_args: str, sim_time: bool) -> subprocess.Popen:
    """The node of ``module`` with ``params_file`` and ``use_sim_time`` set, in this test's environment (its ROS
    domain); stdout and stderr piped (:func:`stop_node` returns stderr)."""
    args = [sys.executable, "-m", module, "--ros-args", "--params-file", str(params_file),
            "-p", f"use_sim_time:={'true' if sim_time else 'false'}", *ros_args]
    return subprocess.Popen(args, cwd=ROOT, env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def stop_node(proc: subprocess.Popen) -> tuple[int, str]:
    """SIGTERM (then SIGKILL after 10 s) unless it has exited; its exit code and stderr."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode, proc.stderr.read() if proc.stderr else ""
