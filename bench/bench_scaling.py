"""Scaling out the actors: 1, 2, 4, 8, 16 and 30 workers on a run spread over network-namespace hosts.

Each size is one run of point-insertion laid out as tests/support/spread_run.py lays it out (hub host:
pool and learner; one host per shard; one actors host with N workers), every worker paced at the same
RATE env steps/s so that 30 of them fit this machine's 2 cores. After the learner has started training,
it measures over WINDOW_S seconds:
- aggregate env steps/s (the learner's count) and learner updates/s,
- the CPU seconds each role used (the actor's workers included in "actor"),
and compares each size with one worker (the baseline, measured in the same run of this script). The
figures, the CPU shares and a plot (docs/images/scaling.png) show where the run binds: env steps grow
with N while the workers' CPU fits, and the learner's updates/s fall as the workers take the cores it
trained on.

    sudo .venv/bin/python bench/bench_scaling.py [--sizes 1,2,4,8,16,30] [--window 45]

With `--soak SECONDS` it runs 30 workers (--soak-workers) that long instead, samples the resident memory
of every service and worker process every SAMPLE_S, and at the end checks what a long run must keep:
each service's memory at the end against the first sample after the warm-up (ratio ~1: flat), every
message a worker had acknowledged stored by a shard or the pool (by their own de-duplication records:
ratio 1: none lost), and the learner's view of the live workers and shards (all of them, throughout).

    sudo .venv/bin/python bench/bench_scaling.py --soak 600

Needs root (network namespaces) and iptables, as the multihost tests do.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from soak import proc_children  # noqa: E402
from timing import bench_line, proc_cpu_s  # noqa: E402

from tests.support.netns import Network  # noqa: E402
from tests.support.processes import worker_pids  # noqa: E402
from tests.support.spread_run import SpreadRun  # noqa: E402
from tests.support.stored import newest_state, stored_counts  # noqa: E402
from tests.support.waiting import wait_for  # noqa: E402

SAMPLE_S = 15.0
SOAK_CAPACITY = 40_000  # replay.capacity_total of the soak: 300 env steps/s fill it in about 2 minutes
WARMUP_S = 180.0  # memory is compared from the first sample after this (the shards are full by then)

RATE = 10  # env steps/s of each worker: 30 x 10 = 300, the embedded default's 2 x 150
SETS = [
    "stop.success_rate=null", "stop.time_s=3600", "learner.min_iter_time_s=5", "learner.learning_starts=200",
    f"actor.max_steps_per_s={RATE}",
]  # fmt: skip


def _tree_cpu(pid: int) -> float:
    """CPU seconds of a process and its children (an actor and its workers, the learner and its feeder)."""
    return proc_cpu_s(pid) + sum(proc_cpu_s(c) for c in proc_children(pid))


def _worker_stats(client, n: int) -> list[dict]:
    return [client.stats("worker", f"0.w{i}", within_s=5.0) or {} for i in range(n)]


def measure(n: int, window_s: float, tmp: Path) -> dict:
    with Network() as net:
        run = SpreadRun(net, tmp / f"n{n}", f"scale{n}", [*SETS, f"actor.workers={n}"])
        run.tmp.mkdir(parents=True, exist_ok=True)
        client = None
        try:
            t_start = time.monotonic()
            run.start_all()
            client = run.client()
            wait_for(lambda: (client.stats("learner", "0") or {}).get("updates", 0) > 20, 300, "training")
            started_s = time.monotonic() - t_start
            procs = {name: p.pid for name, p in run.procs.items()}
            cpu0 = {name: _tree_cpu(pid) for name, pid in procs.items()}
            # Env steps by the workers' own counts (exact; the learner counts them per finished episode),
            # asked in the same order both times: worker i's interval is the time between the rounds' starts.
            a0 = time.monotonic()
            w0 = _worker_stats(client, n)
            s0, t0 = client.stats("learner", "0"), time.monotonic()
            time.sleep(window_s)
            s1, t1 = client.stats("learner", "0"), time.monotonic()
            cpu1 = {name: _tree_cpu(pid) for name, pid in procs.items()}
            a1 = time.monotonic()
            workers = _worker_stats(client, n)
            dt = t1 - t0
            for name, p in run.procs.items():
                if p.poll() is not None:
                    raise RuntimeError(f"{name} exited ({p.returncode}):\n{run.log_tail(name)}")
            return {
                "workers": n,
                "start_to_training_s": round(started_s, 1),
                "env_steps_per_s": (
                    sum(w.get("steps", 0) for w in workers) - sum(w.get("steps", 0) for w in w0)
                )
                / (a1 - a0),
                "updates_per_s": (s1["updates"] - s0["updates"]) / dt,
                "cpu_share": {name: round((cpu1[name] - cpu0[name]) / dt, 3) for name in procs},
                "sent": sum(w.get("sent", 0) for w in workers),
                "acked": sum(w.get("acked", 0) for w in workers),
                "worker_rss_mib": sorted(w.get("rss_mib") or 0 for w in workers)[len(workers) // 2],
            }
        finally:
            if client is not None:
                client.close()
            run.stop_all()


def _rss_parts(pid: int) -> dict[str, float] | None:
    """VmRSS and its anonymous, file-backed and shared-memory parts (MiB), from /proc/<pid>/status."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError:
        return None
    parts = {}
    for ln in lines:
        key = ln.split(":")[0]
        if key in ("VmRSS", "RssAnon", "RssFile", "RssShmem"):
            parts[key] = int(ln.split()[1]) / 1024
    return parts if "VmRSS" in parts else None


def _live(client, role: str) -> int:
    """How many of the run's tokens of `role` are live now (one liveliness query)."""
    replies = client.session.liveliness().get(client.keys.alive_role(role), timeout=3.0)
    return len({str(r.ok.key_expr) for r in replies if r.ok is not None})


def soak(n: int, seconds: float, tmp: Path) -> list[str]:
    """n workers for `seconds`; returns the bench lines (memory, stored vs acknowledged, live set)."""
    with Network() as net:
        # A small replay, so the shards are full well before the end (their rings fill as pages are touched).
        sets = [*SETS, f"actor.workers={n}", f"replay.capacity_total={SOAK_CAPACITY}"]
        run = SpreadRun(net, tmp / "soak", "soak", sets)
        run.tmp.mkdir(parents=True, exist_ok=True)
        client = None
        samples: dict[str, list[tuple[float, dict[str, float]]]] = {}
        views: list[tuple[int, int]] = []  # (workers the learner knows live, shards live), each sample
        try:
            run.start_all()
            client = run.client()
            wait_for(lambda: (client.stats("learner", "0") or {}).get("updates", 0) > 20, 300, "training")
            t0 = time.monotonic()
            while (now := time.monotonic()) - t0 < seconds:
                pids = {name: p.pid for name, p in run.procs.items()}
                pids.update({f"worker-{k}": c for k, c in enumerate(worker_pids(pids["actor"]))})
                for name, pid in pids.items():
                    if (rss := _rss_parts(pid)) is not None:
                        samples.setdefault(name, []).append((now - t0, rss))
                learner = client.stats("learner", "0") or {}
                views.append((_live(client, "worker"), _live(client, "replay")))
                print(
                    f"  {now - t0:5.0f} s: env steps {learner.get('env_steps')}, "
                    f"updates {learner.get('updates')}, workers live {views[-1][0]}/{n}, "
                    f"shards live {views[-1][1]}/2",
                    flush=True,
                )
                time.sleep(SAMPLE_S)
            for name, p in run.procs.items():
                if p.poll() is not None:
                    raise RuntimeError(f"{name} exited ({p.returncode}):\n{run.log_tail(name)}")
        finally:
            if client is not None:
                client.close()
            codes = run.stop_all()
        text = run.logs["actor"].read_text()
        stops = re.findall(r"worker (\d+) stopped \(incarnation ([0-9a-f]{16})\): .*?(\{.*\})", text)
        acked = {f"0.w{w}/{inc}": json.loads(found)["acked"] for w, inc, found in stops}
        stored: dict[str, int] = {}
        for name in ("replay-0", "replay-1", "pool-0"):
            for (sender, inc), k in stored_counts(newest_state(run.run_dir, name)).items():
                stored[f"{sender}/{inc}"] = stored.get(f"{sender}/{inc}", 0) + k
        lines = [
            f"soak: {n} workers for {seconds:g} s; exit codes {codes}; {len(stops)} workers stopped cleanly"
        ]
        for name, pts in sorted(samples.items()):
            after = [r for t, r in pts if t >= WARMUP_S] or [pts[-1][1]]
            if name.startswith("worker-") and name != "worker-0":
                continue  # one worker stands for all (each is its own process; the medians are alike)
            label = "worker" if name == "worker-0" else name
            first, last = after[0], after[-1]
            kinds = ("VmRSS", "RssAnon", "RssFile", "RssShmem")
            parts = ", ".join(f"{k} {first.get(k, 0):.1f} -> {last.get(k, 0):.1f} MiB" for k in kinds)
            lines.append(f"  {label}: {parts}")
            lines.append(bench_line(f"soak_rss_{label}", last["VmRSS"], first["VmRSS"], "MiB", 1))
        kept = sum(stored.get(k, 0) for k in acked)
        lines.append(bench_line("soak_stored_vs_acked", kept, sum(acked.values()), "messages"))
        lines.append(bench_line("soak_workers_live", min(v[0] for v in views), n, "workers"))
        lines.append(bench_line("soak_shards_live", min(v[1] for v in views), 2, "shards"))
        return lines


def plot(rows: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = [r["workers"] for r in rows]
    base = rows[0]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.plot(ns, [r["env_steps_per_s"] for r in rows], "o-", label="measured")
    a.plot(
        ns, [base["env_steps_per_s"] * k / base["workers"] for k in ns], "--", color="gray", label="linear"
    )
    a.set(
        xlabel="actor workers",
        ylabel="env steps/s (all workers)",
        title=f"env steps, each worker paced at {RATE}/s",
    )
    a.legend()
    b.plot(ns, [r["updates_per_s"] for r in rows], "o-", color="C1")
    b.set(xlabel="actor workers", ylabel="learner updates/s", title="learner updates (2 shared cores)")
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="1,2,4,8,16,30", help="worker counts; the first is the baseline")
    p.add_argument("--window", type=float, default=45.0, help="seconds measured at each size")
    p.add_argument("--json", type=Path, help="also write the rows as JSON here")
    p.add_argument("--plot", type=Path, default=ROOT / "docs" / "images" / "scaling.png")
    p.add_argument("--soak", type=float, help="run --soak-workers workers this many seconds instead")
    p.add_argument("--soak-workers", type=int, default=30)
    args = p.parse_args()
    if args.soak:
        with tempfile.TemporaryDirectory(prefix="der-soak-") as tmp:
            for line in soak(args.soak_workers, args.soak, Path(tmp)):
                print(line)
        return 0
    sizes = [int(x) for x in args.sizes.split(",")]
    rows = []
    with tempfile.TemporaryDirectory(prefix="der-scaling-") as tmp:
        for n in sizes:
            print(f"measuring {n} workers ({args.window:g} s once training) ...", flush=True)
            row = measure(n, args.window, Path(tmp))
            rows.append(row)
            print(f"  {json.dumps(row)}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    plot(rows, args.plot)
    print(f"plot: {args.plot}")
    base = rows[0]
    for r in rows:
        n = r["workers"]
        print(
            bench_line(f"scaling_env_steps_{n}w", r["env_steps_per_s"], base["env_steps_per_s"], "steps/s", 1)
        )
        print(bench_line(f"scaling_updates_{n}w", r["updates_per_s"], base["updates_per_s"], "updates/s", 1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
