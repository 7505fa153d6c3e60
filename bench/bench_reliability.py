"""`make bench` entry for reliability: the long crash harness (bench/crash_harness.py, 30
SIGKILLs over every stage -> results/reliability.json) and the hard cases at the demo's
size (bench/reliability_hard_cases.py -> results/reliability_hard_cases.json)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

BENCH_TIMEOUT_S = 4500
HERE = Path(__file__).resolve().parent


def main() -> int:
    rc = 0
    for script in ("crash_harness.py", "reliability_hard_cases.py"):
        rc |= subprocess.run([sys.executable, str(HERE / script)], cwd=HERE.parent).returncode
    return rc


if __name__ == "__main__":
    sys.exit(main())
