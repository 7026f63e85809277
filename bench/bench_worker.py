"""An actor worker without torch: its action cost, its start and its memory, against the torch it replaced.

1. worker_act: actions/s of `NumpyPolicy.act` (shared/numpy_policy.py, what a worker acts with) on one
   observation, against the same weights in shared/nets.py's torch Actor under `torch.no_grad()` with
   one thread, as the workers did before (both 13 -> 64 -> 64 -> 6, the embedded default's net).
2. worker_start_cpu: CPU seconds of a fresh process that imports the worker module, builds an
   `ActorWorker` of the embedded default and acts once, against the same process importing torch and
   acting with the torch Actor (what each worker's start cost before).
3. worker_rss: the peak RSS (MiB, VmHWM) of those two processes.

Rounds alternate ours and the baseline (bench/timing.py); the figures are medians.

    .venv/bin/python bench/bench_worker.py [--rounds 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from timing import bench_line, interleaved_median_rates

from shared.nets import actor_state_to_bytes_dict, make_policy
from shared.numpy_policy import NumpyPolicy

REPO = Path(__file__).resolve().parent.parent
OBS, ACT, HIDDEN = 13, 6, (64, 64)

# A worker's start: the module, the worker of the embedded default, one action (numpy or torch).
START = """
import sys
import numpy as np
from services.actor.worker import ActorWorker
from shared.config import load_config
cfg = load_config("configs/point-insertion.yaml", ["run_id=bench"])
w = ActorWorker(cfg, "0", 0)
obs = np.zeros(w.spec.obs_dim, np.float32)
if sys.argv[1] == "torch":
    import torch
    torch.set_num_threads(1)
    from shared.nets import make_policy
    net = make_policy("ddpg", w.spec.obs_dim, w.spec.act_dim, tuple(cfg.learner.hidden))
    with torch.no_grad():
        net(torch.from_numpy(obs[None]))
else:
    arrays = {k: np.zeros(s, np.float32) for k, s in w.policy.shapes.items()}
    w.policy.load(w.policy.checked(arrays))
    w.policy.act(obs)
# Its own peak RSS: ru_maxrss would count the forking parent's pages, which carry over into the child.
print(next(ln.split()[1] for ln in open("/proc/self/status") if ln.startswith("VmHWM:")))
"""


def start_round(kind: str) -> tuple[float, float]:
    """(CPU seconds, peak RSS MiB) of one fresh worker-like process."""
    proc = subprocess.Popen([sys.executable, "-c", START, kind], cwd=REPO, stdout=subprocess.PIPE, text=True)
    out = proc.stdout.read() if proc.stdout else ""
    _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"the {kind} start process failed")
    return usage.ru_utime + usage.ru_stime, int(out.strip().splitlines()[-1]) / 1024.0  # VmHWM is in kB


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = make_policy("ddpg", OBS, ACT, HIDDEN)
    policy = NumpyPolicy("ddpg", OBS, ACT, HIDDEN)
    policy.load(policy.checked(actor_state_to_bytes_dict(net)))
    obs = np.random.default_rng(0).normal(size=OBS).astype(np.float32)
    x = torch.from_numpy(obs[None])

    def torch_act() -> np.ndarray:
        with torch.no_grad():
            return net(x)[0].numpy()

    np.testing.assert_allclose(policy.act(obs), torch_act(), atol=1e-5)  # the same actions
    rates = interleaved_median_rates(
        {"ours": lambda: policy.act(obs), "torch": torch_act}, 2000, args.rounds, warmup=200
    )
    runs: dict[str, list[tuple[float, float]]] = {"numpy": [], "torch": []}
    for _ in range(args.rounds):
        for kind in runs:
            runs[kind].append(start_round(kind))
    cpu = {k: statistics.median(c for c, _ in v) for k, v in runs.items()}
    rss = {k: statistics.median(r for _, r in v) for k, v in runs.items()}
    print(bench_line("worker_act", rates["ours"], rates["torch"], "actions/s"))
    print(bench_line("worker_start_cpu", cpu["numpy"], cpu["torch"], "s", 2))
    print(bench_line("worker_rss", rss["numpy"], rss["torch"], "MiB", 1))


if __name__ == "__main__":
    main()
