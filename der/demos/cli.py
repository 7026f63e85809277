"""`der demo ...`: generate, record, inspect, replay, import and export demonstration files (format:
shared/demos/files.py; recording: der/demos/record.py; Minari: der/demos/minari_io.py)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from shared.demos.files import Demo, DemoError, load, save, summary
from shared.envs.success import MODES as SUCCESS_MODES

TASKS = ("peg-in-hole", "lap-joint", "point-insertion")
MINARI_ROOT_HELP = "datasets directory (default: $MINARI_DATASETS_PATH or ~/.minari/datasets)"


def _env_kwargs(preset: str | None, pairs: list[str]) -> dict[str, Any]:
    import yaml

    kwargs: dict[str, Any] = {}
    if preset:
        kwargs["preset"] = preset
    for pair in pairs:
        if "=" not in pair:
            raise SystemExit(f"--env: expected KEY=VALUE, got {pair!r}")
        key, raw = pair.split("=", 1)
        kwargs[key.strip()] = yaml.safe_load(raw)
    return kwargs


def cmd_generate(args: argparse.Namespace) -> int:
    from shared.envs import resolve_env_id
    from shared.envs.demonstrators import generate

    kwargs = _env_kwargs(args.preset, args.env)
    if args.task == "point-insertion":
        kwargs.pop("preset", None)
    out = Path(args.out or f"demos/{args.task}")
    label = args.task + (f"-{kwargs['preset']}" if "preset" in kwargs else "")

    def progress(done: int, total: int) -> None:
        print(f"  demo {done}/{total} recorded", flush=True)

    print(
        f"generating {args.count} scripted demos of {resolve_env_id(args.task)} {kwargs} (seed {args.seed})"
    )
    demos = generate(
        args.task,
        args.count,
        args.seed,
        env_kwargs=kwargs,
        noise_std=args.noise,
        pause_prob=args.pause,
        progress=progress,
    )
    for i, demo in enumerate(demos):
        path = save(demo, out / f"{label}-{i:02d}.npz")
        print(f"  {path}: {demo.steps} steps, return {demo.episode_return:.2f}, seed {demo.seed}")
    return 0


def plot_demo(demo: Demo, path: Path, title: str) -> Path:
    """Trajectory (position, orientation) and force/torque over time, one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    obs = demo.obs.astype(np.float64)
    t = np.arange(obs.shape[0])
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    if obs.shape[1] >= 13:
        for k, name in enumerate("xyz"):
            axes[0].plot(t, 1000.0 * obs[:, k], label=name)
        axes[0].set_ylabel("position (mm)")
        yaw = np.degrees(2.0 * np.arctan2(obs[:, 5], obs[:, 6]))
        tilt = np.degrees(2.0 * np.arcsin(np.clip(np.hypot(obs[:, 3], obs[:, 4]), 0, 1)))
        axes[1].plot(t, yaw, label="yaw")
        axes[1].plot(t, tilt, label="tilt")
        axes[1].set_ylabel("angle (deg)")
        for k, name in enumerate(("fx", "fy", "fz")):
            axes[2].plot(t, obs[:, 7 + k], label=name)
        axes[2].set_ylabel("force on the piece (N)")
        for k, name in enumerate(("tx", "ty", "tz")):
            axes[3].plot(t, obs[:, 10 + k], label=name)
        axes[3].set_ylabel("torque (Nm)")
    else:
        for k in range(obs.shape[1]):
            axes[0].plot(t, obs[:, k], label=f"obs[{k}]")
        axes[1].plot(t[1:], demo.action)
        axes[2].plot(t[1:], demo.reward)
        axes[2].set_ylabel("reward")
    for ax in axes:
        if ax.lines:
            ax.legend(loc="upper right", fontsize="small", ncol=3)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("decision")
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def cmd_inspect(args: argparse.Namespace) -> int:
    try:
        demo = load(args.file)
    except DemoError as e:
        print(f"der demo inspect: {e}", file=sys.stderr)
        return 2
    info = summary(demo)
    width = max(len(k) for k in info)
    for k, v in info.items():
        print(f"{k:<{width}}  {json.dumps(v) if isinstance(v, dict | list) else v}")
    if not args.no_plot:
        path = Path(args.plot or Path(args.file).with_suffix(".png").name)
        plot_demo(demo, path, f"{Path(args.file).name}: {demo.task} {demo.env_kwargs}")
        print(f"plot: {path}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from der.demos.replay import Tolerance, replay

    tol = Tolerance(position_m=args.tolerance_m, orientation_rad=args.tolerance_rad, obs=args.tolerance_obs)
    bad = 0
    for f in args.files:
        try:
            demo = load(f)
        except DemoError as e:
            print(f"{f}: {e}", file=sys.stderr)
            bad += 1
            continue
        r = replay(demo)
        problems = r.problems(tol)
        outcome = (
            f"{'success' if r.success else 'no success'}, {r.ended} after {r.steps}/{r.recorded_steps} steps"
        )
        if problems:
            print(f"{f}: DIFFERS ({'; '.join(problems)}); {outcome}, {r.drift_text()}")
        else:
            print(f"{f}: reproduced ({outcome}, {r.drift_text()})")
        bad += bool(problems)
    return 1 if bad else 0


def _demo_files(sources: list[str]) -> list[Path]:
    files: list[Path] = []
    for src in map(Path, sources):
        files += sorted(src.glob("*.npz")) if src.is_dir() else [src]
    return files


def cmd_export(args: argparse.Namespace) -> int:
    from der.demos.minari_io import MinariError, export_demos

    files = _demo_files(args.sources)
    try:
        demos = [load(f) for f in files]
        path = export_demos(
            demos, args.dataset_id, root=args.root, data_format=args.data_format, description=args.description
        )
    except (DemoError, MinariError) as e:
        print(f"der demo export: {e}", file=sys.stderr)
        return 2
    steps = sum(d.steps for d in demos)
    print(
        f"exported {len(demos)} demos ({steps} steps) of {demos[0].task} as Minari dataset "
        f"{args.dataset_id}: {path}"
    )
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    from der.demos.minari_io import MinariError, import_dataset
    from shared.envs.success import SuccessRule
    from shared.service.preflight import demo_label

    try:
        rule = SuccessRule(args.success, args.return_threshold)
        demos, left_out = import_dataset(
            args.dataset, root=args.root, task=args.task, rule=rule, keep_failures=args.all
        )
    except (MinariError, ValueError) as e:
        print(f"der demo import: {e}", file=sys.stderr)
        return 2
    if not demos:
        print(
            f"der demo import: none of the {left_out} episodes of {args.dataset} succeeded by the rule "
            f"{args.success!r}; choose another --success or keep them all with --all",
            file=sys.stderr,
        )
        return 1
    out = Path(args.out or f"demos/{demo_label(demos[0].task)}")
    label = f"{demo_label(demos[0].task)}-{demo_label(args.dataset.rstrip('/').split('/')[-1])}"
    for i, d in enumerate(demos):
        save(d, out / f"{label}-{i:03d}.npz")
    print(
        f"imported {len(demos)} episodes of {demos[0].task} from {args.dataset} into {out}"
        + (f" ({left_out} unsuccessful ones left out)" if left_out else "")
    )
    return 0


def add_demo_commands(sub: Any) -> None:
    demo = sub.add_parser(
        "demo", help="demonstrations: generate, record, inspect, replay, import/export (Minari)"
    )
    dsub = demo.add_subparsers(dest="demo_command", required=True)

    gen = dsub.add_parser(
        "generate",
        help="record successful episodes of the task's scripted demonstrator (human-like noise and pauses)",
    )
    gen.add_argument("--task", required=True, choices=TASKS, help="which task")
    gen.add_argument(
        "--preset", choices=("fast", "paper"), default="fast", help="env preset (PyBullet tasks)"
    )
    gen.add_argument("--count", type=int, default=6, help="successful demos to keep (paper: 6)")
    gen.add_argument("--seed", type=int, default=0, help="seed of the episodes and of the noise")
    gen.add_argument("--noise", type=float, default=0.1, help="std of the Gaussian action noise")
    gen.add_argument("--pause", type=float, default=0.05, help="probability of a short pause per decision")
    gen.add_argument("--env", action="append", default=[], metavar="KEY=VALUE", help="extra env kwarg")
    gen.add_argument("--out", help="output directory (default demos/TASK); files TASK-PRESET-NN.npz")
    gen.set_defaults(func=cmd_generate)

    from der.demos.record import add_record_command

    add_record_command(dsub)

    exp = dsub.add_parser(
        "export",
        help="write der-demo files of one env as a Minari dataset",
        description="Write der-demo files (of one env: the same task and env kwargs) as a Minari dataset. "
        "Everything a demo holds comes back with der demo import. Needs Minari (pip install 'der[minari]').",
    )
    exp.add_argument("sources", nargs="+", help=".npz demo files or directories of them")
    exp.add_argument("--dataset-id", required=True, help="Minari dataset id, e.g. der/pendulum/controller-v0")
    exp.add_argument("--root", help=MINARI_ROOT_HELP)
    exp.add_argument("--data-format", choices=("hdf5", "arrow"), default="hdf5", help="Minari storage format")
    exp.add_argument("--description", help="dataset description")
    exp.set_defaults(func=cmd_export)

    imp = dsub.add_parser(
        "import",
        help="turn a Minari dataset's successful episodes into der-demo files",
        description="Read a Minari dataset (by id under --root, or by its directory) and write its "
        "successful episodes as der-demo files. Datasets exported by der keep every field; for others "
        "success follows --success (auto: the dataset's infos['is_success'], else terminated).",
    )
    imp.add_argument("dataset", help="dataset id (under --root) or the dataset's directory")
    imp.add_argument("--out", help="output directory (default demos/TASK)")
    imp.add_argument("--root", help=MINARI_ROOT_HELP)
    imp.add_argument("--task", help="env id, when the dataset names none")
    imp.add_argument(
        "--success",
        choices=SUCCESS_MODES,
        default="auto",
        help="success rule for datasets not made by der",
    )
    imp.add_argument("--return-threshold", type=float, help="episode return that counts as success")
    imp.add_argument("--all", action="store_true", help="keep unsuccessful episodes too")
    imp.set_defaults(func=cmd_import)

    ins = dsub.add_parser("inspect", help="print a demo's summary and plot its trajectory and forces")
    ins.add_argument("file", help="a .npz demo file")
    ins.add_argument("--plot", help="PNG to write (default: FILE's name with .png, in the current directory)")
    ins.add_argument("--no-plot", action="store_true", help="only print the summary")
    ins.set_defaults(func=cmd_inspect)

    rep = dsub.add_parser(
        "replay",
        help="re-execute demos' actions from their seeds; exit 1 unless each reproduces its episode",
        description="Re-execute each demo's actions from its recorded seed and compare: the outcome "
        "(success, length, how it ended) must match and the pose may drift at most the tolerance. Float "
        "results differ in the last bits between CPUs, so another machine shows a tiny drift; the same "
        "machine shows none.",
    )
    rep.add_argument("files", nargs="+", help=".npz demo files")
    rep.add_argument("--tolerance-m", type=float, default=1e-6, help="largest position drift (m)")
    rep.add_argument("--tolerance-rad", type=float, default=1e-6, help="largest orientation drift (rad)")
    rep.add_argument(
        "--tolerance-obs",
        type=float,
        default=1e-6,
        help="largest observation drift, for envs without der's pose observation (relative above 1)",
    )
    rep.set_defaults(func=cmd_replay)
