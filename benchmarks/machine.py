"""What machine a benchmark ran on (shared by the bench_*.py scripts)."""

import platform
import subprocess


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
