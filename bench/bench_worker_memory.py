"""What an actor worker process costs in memory, by how it starts (`actor.start_method`).

For each start method and each size N it runs `der run configs/point-insertion.yaml` with N workers
paced at RATE env steps/s, waits until every worker has stepped for SETTLE_S seconds (its env built, its
weights taken, its fragments acknowledged), and reads /proc/<pid>/smaps_rollup of every process under
the actor service: the workers, and for forkserver the server they are forked from. Per worker:
- PSS (proportional set size: shared pages split between the processes that map them; the sum over
  processes is what they take from the machine together), the figure compared,
- USS (private pages only: what stopping that one worker would give back),
- RSS (what `top` shows; shared pages counted in every process),
each of a process of several workers divided by its workers. The arms: spawn, one worker a process (the
baseline: each a fresh interpreter that imports numpy, PyBullet and Zenoh itself), forkserver, one a
process (forked from a server that imported them once), and spawn with GROUP workers a process
(`actor.envs_per_process`, each worker a thread with its own env and session), the same with 2 MiB
shared-memory pools (`bus.shm_pool_mib`, 16 by default: every receiver on the host maps its senders'
pools), all in one run. For each it also sums the PSS of every process of the run (der run, the
services and the workers).

    .venv/bin/python bench/bench_worker_memory.py [--sizes 8,30] [--group 5] [--settle 20]
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from soak import cmdline, proc_children  # noqa: E402

RATE = 10.0
SETTLE_S = 20.0
GROUP = 5  # workers a process in the third arm


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rollup(pid: int) -> dict[str, float] | None:
    """Rss, Pss and USS (Private_Clean + Private_Dirty) of one process in MiB, None once it is gone."""
    try:
        lines = Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()
    except OSError:
        return None
    kb = {ln.split(":")[0]: int(ln.split()[1]) for ln in lines[1:] if ln.split()[-1] == "kB"}
    return {"rss": kb["Rss"] / 1024, "pss": kb["Pss"] / 1024,
            "uss": (kb["Private_Clean"] + kb["Private_Dirty"]) / 1024}  # fmt: skip


def descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        for c in proc_children(todo.pop()):
            out.append(c)
            todo.append(c)
    return out


def _actor_pid(root: int) -> int | None:
    for pid in descendants(root):
        if any("der-actor" in a or "services.actor" in a for a in cmdline(pid)[:3]):
            return pid
    return None


def _helpers(actor: int) -> set[int]:
    """The actor's children that are no worker: a forkserver (its children are the workers) and
    multiprocessing's resource tracker."""
    return {
        p
        for p in proc_children(actor)
        if any(m in " ".join(cmdline(p)) for m in ("forkserver import main", "resource_tracker"))
    }


def measure(method: str, k: int, n: int, settle_s: float, tmp: Path, pool_mib: int = 16) -> dict[str, float]:
    """Memory of n workers started by `method`, k to a process (actor.envs_per_process), every session
    with a `pool_mib` shared-memory pool (bus.shm_pool_mib)."""
    procs_expected = -(-n // k)
    cmd = [
        str(ROOT / ".venv" / "bin" / "der"), "run", str(ROOT / "configs" / "point-insertion.yaml"),
        "--out", str(tmp), "--set", f"bus.hub=tcp/127.0.0.1:{_port()}", "--set", f"actor.workers={n}",
        "--set", f"actor.max_steps_per_s={RATE}", "--set", f"actor.start_method={method}",
        "--set", f"actor.envs_per_process={k}", "--set", f"bus.shm_pool_mib={pool_mib}",
        "--set", "stop.success_rate=null", "--set", "stop.time_s=600",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            stdin=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 300
        actor = None
        while time.monotonic() < deadline:
            actor = actor or _actor_pid(proc.pid)
            procs = set(descendants(actor)) - _helpers(actor) if actor else set()
            if len(procs) >= procs_expected:
                break
            time.sleep(1.0)
        else:
            raise RuntimeError(f"{method} x {n}: the workers did not all start in 300 s")
        time.sleep(settle_s)
        helpers = _helpers(actor)
        parts = {p: rollup(p) for p in descendants(actor)}
        workers = [r for p, r in parts.items() if p not in helpers and r is not None]
        others = [r for p, r in parts.items() if p in helpers and r is not None]
        if len(workers) != procs_expected:
            raise RuntimeError(f"{method} x {n}: {len(workers)} worker processes, expected {procs_expected}")
        total_pss = sum(w["pss"] for w in workers) + sum(o["pss"] for o in others)
        run_pss = sum(r["pss"] for p in [proc.pid, *descendants(proc.pid)] if (r := rollup(p)) is not None)
        return {
            "pss_per_worker": total_pss / n,  # the forkserver's share spread over the workers it serves
            "uss_per_worker": statistics.median(w["uss"] for w in workers) / k,
            "rss_per_worker": statistics.median(w["rss"] for w in workers) / k,
            "helpers_pss": sum(o["pss"] for o in others),
            "run_pss": run_pss,  # every process of the run: der run, the services, the workers
        }
    finally:
        os.killpg(proc.pid, 2)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)
            proc.wait()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="8,30", help="worker counts, comma-separated")
    ap.add_argument("--group", type=int, default=GROUP, help="workers a process in the third arm")
    ap.add_argument("--settle", type=float, default=SETTLE_S, help="seconds the workers step before reading")
    args = ap.parse_args()
    sizes = [int(x) for x in args.sizes.split(",")]
    arms = [("spawn", 1, 16), ("forkserver", 1, 16), ("spawn", args.group, 16), ("spawn", args.group, 2)]
    results: dict[tuple[str, int, int, int], dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            for method, k, pool in arms:
                r = results[(method, k, pool, n)] = measure(method, k, n, args.settle, Path(tmp), pool)
                print(f"{n:>2} workers, {method:>10}, {k} a process, {pool:>2} MiB pools: a worker's PSS "
                      f"{r['pss_per_worker']:6.1f} MiB (helpers {r['helpers_pss']:.1f} MiB in all), USS "
                      f"{r['uss_per_worker']:6.1f} MiB, RSS {r['rss_per_worker']:6.1f} MiB; the whole run's "
                      f"PSS {r['run_pss']:7.1f} MiB", flush=True)  # fmt: skip
    for n in sizes:
        base = results[("spawn", 1, 16, n)]
        for method, k, pool in arms[1:]:
            ours = results[(method, k, pool, n)]
            name = (method if k == 1 else f"{k}_per_process") + ("" if pool == 16 else f"_pool{pool}")
            for key in ("pss_per_worker", "uss_per_worker", "run_pss"):
                print(f"bench worker_{key}_{name}_{n}w: ours={ours[key]:.1f} baseline={base[key]:.1f} "
                      f"ratio={ours[key] / base[key]:.3f} unit=MiB")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
