"""What machine a benchmark ran on (shared by the bench_*.py scripts)."""

import platform
import subprocess
import time


def cpu_model() -> str:
    """lscpu's model name, or the platform's processor string."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def timeit(fn, n, repeat=5):
    """Best-of-``repeat`` CPU time (process_time: the machine may be shared) per call of fn."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.process_time()
        for _ in range(n):
            fn()
        best = min(best, (time.process_time() - t0) / n)
    return best
