"""Run every bench/bench_*.py in turn; each prints its `bench <name>: ours=... baseline=...` lines."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

# Scripts whose full set of figures needs flags (the learner's end-to-end service lines).
ARGS = {"bench_learner.py": ["--service"]}
# Scripts that run only alone: bench_scaling.py needs root (network namespaces) and about 10 minutes.
ALONE = {"bench_scaling.py"}

for script in sorted(Path(__file__).parent.glob("bench_*.py")):
    if script.name in ALONE:
        print(f"# {script.name}: runs only alone (see its docstring)", flush=True)
        continue
    print(f"# {script.name}", flush=True)
    subprocess.run([sys.executable, str(script), *ARGS.get(script.name, [])], check=True)
