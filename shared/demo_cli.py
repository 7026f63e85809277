"""`der demo ...`: generate, inspect and replay demonstration files (format: shared/demos.py)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from shared.demos import Demo, DemoError, load, save, summary

TASKS = ("peg-in-hole", "lap-joint", "point-insertion")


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
    demos = generate(args.task, args.count, args.seed, env_kwargs=kwargs, noise_std=args.noise,
                     pause_prob=args.pause, progress=progress)  # fmt: skip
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
    from shared.demo_replay import Tolerance, replay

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


def cmd_record(args: argparse.Namespace) -> int:
    from shared.envs import make_env
    from shared.teleop import PygameTeleop, ScriptedSource, TeleopQuit, record

    kwargs = _env_kwargs(args.preset, args.env)
    w, h = (int(v) for v in args.size.lower().split("x"))
    if args.input_script:
        script = json.loads(Path(args.input_script).read_text())
        if not isinstance(script, list):
            print("der demo record: --input-script must hold a JSON list of key lists", file=sys.stderr)
            return 2
        source: Any = ScriptedSource(script)
    else:
        try:
            source = PygameTeleop((w, h), prefer=args.device)
        except Exception as e:  # no display, no gamepad, no pygame
            print(f"der demo record: cannot open the teleoperation window: {e}", file=sys.stderr)
            return 2
    env = make_env(args.task, render_mode="rgb_array", render_size=(w // 2, h // 2), **kwargs)
    out = Path(args.out or f"demos/{args.task}")
    label = args.task + (f"-{kwargs['preset']}" if "preset" in kwargs else "")
    kept, seed = 0, args.seed
    print(f"recording {args.count} demo(s) of {args.task} {kwargs} with {source.device}; "
          "Esc quits, Backspace discards (keys: see shared/teleop.py)")  # fmt: skip
    try:
        while kept < args.count:
            try:
                demo = record(env, source, seed, args.task, kwargs, fps=args.fps)
            except TeleopQuit:
                print("  quit")
                break
            seed += 1
            if demo is None:
                print(f"  episode {seed - 1}: discarded")
            elif not demo.success:
                print(f"  episode {demo.seed}: no success after {demo.steps} steps, not kept")
            else:
                path = save(demo, _free_name(out, label))
                kept += 1
                print(f"  {path}: {demo.steps} steps, return {demo.episode_return:.2f} ({kept}/{args.count})")
            if args.input_script and source.position >= len(source.script):
                break  # a scripted input is used once
    finally:
        source.close()
        env.close()
    return 0 if kept >= args.count else 1


def _free_name(directory: Path, label: str) -> Path:
    i = 0
    while (directory / f"{label}-teleop-{i:02d}.npz").exists():
        i += 1
    return directory / f"{label}-teleop-{i:02d}.npz"


def add_demo_commands(sub: Any) -> None:
    demo = sub.add_parser("demo", help="demonstrations: generate, record, inspect, replay")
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

    rec = dsub.add_parser(
        "record",
        help="teleoperate the task (keyboard, or a gamepad through pygame) and keep successful episodes",
        description="Opens a window showing the scene; hold keys to move the held piece (W/S x, A/D y, "
        "R/F z, Q/E yaw, I/K pitch, J/L roll, Shift fine), Backspace discards, Esc quits. Works on a "
        "virtual display (Xvfb, or SDL_VIDEODRIVER=dummy).",
    )
    rec.add_argument("--task", required=True, choices=TASKS[:2], help="which task")
    rec.add_argument("--preset", choices=("fast", "paper"), default="fast", help="env preset")
    rec.add_argument("--count", type=int, default=1, help="successful demos to keep")
    rec.add_argument("--seed", type=int, default=0, help="seed of the first episode (then +1 each)")
    rec.add_argument("--device", choices=("auto", "keyboard", "gamepad"), default="auto",
                     help="input device (auto: the first gamepad if any, else the keyboard)")  # fmt: skip
    rec.add_argument("--fps", type=float, default=10.0, help="decisions per second at most")
    rec.add_argument("--size", default="640x480", help="window size WxH")
    rec.add_argument("--env", action="append", default=[], metavar="KEY=VALUE", help="extra env kwarg")
    rec.add_argument("--out", help="output directory (default demos/TASK); files TASK-PRESET-teleop-NN.npz")
    rec.add_argument(
        "--input-script", metavar="JSON", help="drive with a scripted input (a JSON list of held-key lists)"
    )
    rec.set_defaults(func=cmd_record)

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
        "--tolerance-obs", type=float, default=1e-6,
        help="largest observation drift, for envs without der's pose observation (relative above 1)",
    )  # fmt: skip
    rep.set_defaults(func=cmd_replay)
