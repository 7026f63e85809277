"""Soak: one long `der run` of point-insertion, the resident memory of every service sampled throughout.

Starts `der run configs/point-insertion.yaml` for SOAK_S seconds (no success stop, a small replay so the
shards fill early, a checkpoint a minute so periodic checkpoints happen during the soak) and every
SAMPLE_S seconds records VmRSS (with its anonymous, file and shared-memory parts, and PSS) of each of
the launcher's children (pool, replay-k, learner, actor-0) and of the actor's worker processes into
<run_dir>/soak_rss.csv. It also polls the shards'
stats (`der/<run>/replay/<k>/stats`) to find the moment every shard is full.

Then prints, per service, the RSS when the buffers became full and at the end, and the slope of a
least-squares line through the samples after that moment (MiB per hour): a process whose memory is
bounded should show ~0 once its buffer is full. A PNG plot goes to docs/images/soak_rss.png.

    nice -n 19 .venv/bin/python bench/soak.py [--seconds 1800] [--hub-port 17931]
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

SAMPLE_S = 15.0
MIB = 1024 * 1024


def proc_children(pid: int) -> list[int]:
    """Direct children of `pid` (from /proc/<pid>/task/*/children)."""
    out: list[int] = []
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                out += [int(x) for x in (task / "children").read_text().split()]
            except OSError:
                continue
    except OSError:
        return []
    return sorted(set(out))


def cmdline(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return []


_STATUS_FIELDS = {"VmRSS:": "rss_bytes", "RssAnon:": "anon_bytes", "RssFile:": "file_bytes",
                  "RssShmem:": "shmem_bytes"}  # fmt: skip


def memory(pid: int) -> dict[str, int] | None:
    """VmRSS and its parts (anonymous, file-backed, shared memory: Zenoh's pools and the learner's feed
    slots are shmem), and PSS, in bytes, of a live process; None once it is gone."""
    try:
        out = {}
        for ln in Path(f"/proc/{pid}/status").read_text().splitlines():
            key = _STATUS_FIELDS.get(ln.split(maxsplit=1)[0] if ln else "")
            if key:
                out[key] = int(ln.split()[1]) * 1024
        out["pss_bytes"] = next(
            int(ln.split()[1]) * 1024
            for ln in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()
            if ln.startswith("Pss:")
        )
    except (OSError, StopIteration):
        return None
    return out if len(out) == len(_STATUS_FIELDS) + 1 else None


def service_name(cmd: list[str]) -> str | None:
    """The launcher's name of a service process from its command line (python -m services.<role> ...)."""
    if "-m" not in cmd:
        return None
    module = cmd[cmd.index("-m") + 1] if cmd.index("-m") + 1 < len(cmd) else ""
    role = module.removeprefix("services.")
    if role == "replay" and "--shard-id" in cmd:
        return f"replay-{cmd[cmd.index('--shard-id') + 1]}"
    if role == "actor" and "--actor-id" in cmd:
        return f"actor-{cmd[cmd.index('--actor-id') + 1]}"
    return role if role in ("pool", "learner") else None


def service_pids(launcher_pid: int) -> dict[str, int]:
    """name -> pid for the launcher's services and the actors' worker processes (`actor-0.w<i>`, in
    start order; the multiprocessing resource tracker is left out)."""
    found: dict[str, int] = {}
    for pid in proc_children(launcher_pid):
        name = service_name(cmdline(pid))
        if name is None:
            continue
        found[name] = pid
        if name.startswith("actor-"):
            workers = [c for c in proc_children(pid) if "spawn_main" in " ".join(cmdline(c))]
            for i, c in enumerate(sorted(workers)):
                found[f"{name}.w{i}"] = c
    return found


def shard_sizes(session, run_id: str, num_shards: int) -> dict[int, tuple[int, int]]:
    """shard -> (size, capacity) from each shard's stats query; shards that do not answer are absent."""
    from shared.bus.session import payload_bytes
    from shared.protocol.messages import Stats, StatsRequest, decode_message

    out = {}
    for k in range(num_shards):
        for reply in session.get(
            f"der/{run_id}/replay/{k}/stats", payload=StatsRequest().encode(), timeout=2.0
        ):
            if reply.ok is None:
                continue
            d = decode_message(payload_bytes(reply.ok), (Stats,)).data
            out[k] = (int(d["shard"]["size"]), int(d["shard"]["capacity"]))
    return out


def slope_mib_per_h(t_s: np.ndarray, rss_b: np.ndarray) -> float:
    """Least-squares slope of RSS over time, MiB per hour."""
    if t_s.size < 2 or np.ptp(t_s) == 0:
        return float("nan")
    a, _ = np.polyfit(t_s / 3600.0, rss_b / MIB, 1)
    return float(a)


def plot(rows: list[dict], full_t: float | None, path: Path, title: str) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed: no plot", file=sys.stderr)
        return False
    fig, ax = plt.subplots(figsize=(9, 5))
    for name in sorted({r["service"] for r in rows}):
        pts = [(r["t_s"], r["rss_bytes"] / MIB) for r in rows if r["service"] == name]
        ax.plot([p[0] / 60 for p in pts], [p[1] for p in pts], marker=".", label=name)
    if full_t is not None:
        ax.axvline(full_t / 60, color="k", linestyle="--", linewidth=1, label="shards full")
    ax.set_xlabel("minutes since start")
    ax.set_ylabel("VmRSS (MiB)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=1800.0, help="stop.time_s of the run")
    ap.add_argument(
        "--capacity", type=int, default=100_000, help="replay.capacity_total (small: fills early)"
    )
    ap.add_argument("--checkpoint-every", type=float, default=60.0, help="persist.checkpoint_every_s")
    ap.add_argument("--hub-port", type=int, default=17931, help="bus.hub port of the soak's run")
    ap.add_argument("--out", default=str(ROOT / "runs"), help="parent of the run directory")
    ap.add_argument("--plot", default=str(ROOT / "docs" / "images" / "soak_rss.png"))
    args = ap.parse_args()

    run_id = time.strftime("soak-%Y%m%d-%H%M%S")
    hub = f"tcp/127.0.0.1:{args.hub_port}"
    run_dir = Path(args.out) / run_id
    run_dir.mkdir(parents=True, exist_ok=True)
    overrides = [
        f"run_id={run_id}", f"stop.time_s={args.seconds:g}", "stop.success_rate=null",
        f"replay.capacity_total={args.capacity}", f"persist.checkpoint_every_s={args.checkpoint_every:g}",
        f"bus.hub={hub}",
    ]  # fmt: skip
    cmd = [str(ROOT / ".venv" / "bin" / "der"), "run", str(ROOT / "configs" / "point-insertion.yaml")]
    for o in overrides:
        cmd += ["--set", o]
    cmd += ["--out", args.out]
    print("soak:", " ".join(cmd), flush=True)
    der_out = open(run_dir / "der_run.out", "wb")  # noqa: SIM115 - closed in finally
    launcher = subprocess.Popen(
        cmd, stdout=der_out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=ROOT
    )

    from shared.bus.session import open_session
    from shared.config import BusConfig, load_config

    cfg = load_config(str(ROOT / "configs" / "point-insertion.yaml"), overrides)
    num_shards = cfg.replay.num_shards
    session = None
    csv_path = run_dir / "soak_rss.csv"
    rows: list[dict] = []
    full_t: float | None = None
    first_seen: dict[str, int] = {}
    restarts: dict[str, list[int]] = {}
    t0 = time.monotonic()
    try:
        with open(csv_path, "w", newline="") as f:
            fields = ["t_s", "service", "pid", *_STATUS_FIELDS.values(), "pss_bytes", "shards_full"]
            w = csv.DictWriter(f, fieldnames=fields)
            w.writeheader()
            next_t = t0
            while launcher.poll() is None:
                now = time.monotonic()
                if now < next_t:
                    time.sleep(min(1.0, next_t - now))
                    continue
                next_t += SAMPLE_S
                t = now - t0
                pids = service_pids(launcher.pid)
                if session is None and "learner" in pids and t > 20:
                    # Connect only (hub None): never take the run's hub endpoint from the launcher.
                    session = open_session(BusConfig(hub=None, connect=[hub]))
                sizes = shard_sizes(session, run_id, num_shards) if session is not None else {}
                if full_t is None and len(sizes) == num_shards and all(s == c for s, c in sizes.values()):
                    full_t = t
                    print(f"[{t:7.0f} s] every shard is full: {sizes}", flush=True)
                for name, pid in pids.items():
                    if first_seen.setdefault(name, pid) != pid and pid not in restarts.setdefault(name, []):
                        restarts[name].append(pid)
                    m = memory(pid)
                    if m is None:
                        continue
                    row = {"t_s": round(t, 1), "service": name, "pid": pid, **m,
                           "shards_full": int(full_t is not None)}  # fmt: skip
                    rows.append(row)
                    w.writerow(row)
                f.flush()
                last = {r["service"]: r for r in rows if r["t_s"] == round(t, 1)}
                brief = "  ".join(f"{n}={r['rss_bytes'] / MIB:.0f}" for n, r in last.items())
                print(f"[{t:7.0f} s] sizes {sizes}  RSS MiB: {brief}", flush=True)
    finally:
        if launcher.poll() is None:
            launcher.terminate()
            try:
                launcher.wait(timeout=60)
            except subprocess.TimeoutExpired:
                launcher.kill()
                launcher.wait()
        der_out.close()
        if session is not None:
            session.close()

    print(f"der run exited with code {launcher.returncode}; samples in {csv_path}")
    print((run_dir / "der_run.out").read_text()[-1500:])
    if restarts:
        print(f"restarted during the soak (new pids): {restarts}")
    results = {}
    for name in sorted({r["service"] for r in rows}):
        mine = [r for r in rows if r["service"] == name]
        after = [r for r in mine if full_t is not None and r["t_s"] >= full_t]
        at_full = after[0]["rss_bytes"] / MIB if after else float("nan")
        end = mine[-1]["rss_bytes"] / MIB
        t = np.array([r["t_s"] for r in after], dtype=float)
        rss = np.array([r["rss_bytes"] for r in after], dtype=float)
        slope = slope_mib_per_h(t, rss)
        parts = {
            k.removesuffix("_bytes"): round(slope_mib_per_h(t, np.array([r[k] for r in after], float)), 2)
            for k in ("anon_bytes", "file_bytes", "shmem_bytes")
        }
        results[name] = {"rss_full_mib": round(at_full, 1), "rss_end_mib": round(end, 1),
                         "slope_mib_per_h": round(slope, 2), "slope_parts_mib_per_h": parts,
                         "samples_after_full": len(after),
                         "pss_end_mib": round(mine[-1]["pss_bytes"] / MIB, 1)}  # fmt: skip
        print(f"{name:<12} RSS when full {at_full:8.1f} MiB  at end {end:8.1f} MiB  "
              f"slope after full {slope:+8.2f} MiB/h over {len(after)} samples "
              f"(anon {parts['anon']:+.2f}, file {parts['file']:+.2f}, "
              f"shmem {parts['shmem']:+.2f})")  # fmt: skip
    for name, r in results.items():
        print(f"bench soak_{name}_rss_slope: ours={r['slope_mib_per_h']:.2f} baseline=0 ratio=n/a unit=MiB/h")
    summary = {"run_id": run_id, "seconds": args.seconds, "full_at_s": full_t,
               "der_exit": launcher.returncode, "restarts": restarts, "services": results}  # fmt: skip
    (run_dir / "soak_summary.json").write_text(json.dumps(summary, indent=2))
    if plot(rows, full_t, Path(args.plot), f"der run point-insertion soak ({run_id}): VmRSS per service"):
        print(f"plot: {args.plot}")
    return 0 if launcher.returncode == 0 and full_t is not None else 1


if __name__ == "__main__":
    sys.exit(main())
