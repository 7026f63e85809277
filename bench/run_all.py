"""Run every bench/bench_*.py in turn; each prints its `bench <name>: ours=... baseline=...` lines."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

for script in sorted(Path(__file__).parent.glob("bench_*.py")):
    print(f"# {script.name}", flush=True)
    subprocess.run([sys.executable, str(script)], check=True)
