"""`der demo record`: successful episodes of any gymnasium env with Box spaces, from a controller you
name (`--policy MODULE:FUNCTION`) or by teleoperation (a pygame window, keyboard or gamepad).

Which env and which success rule come from `--config` (a run config: its env.id, env.kwargs,
env.success, env.return_threshold) and/or the flags, which win. Only episodes that succeed by that rule
are kept, so the files are what a run with `demos.source: files` preloads.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from shared.config import ConfigError, EnvConfig, load_config
from shared.demos.files import Demo, save
from shared.envs.success import MODES as SUCCESS_MODES


def record_env(args: argparse.Namespace) -> EnvConfig:
    """The env section the command line describes: --config/--set, then --task, --preset, --env, --success."""
    overrides = list(args.set)
    if args.task:
        overrides.append(f"env.id={args.task}")
    if args.preset:
        overrides.append(f"env.kwargs.preset={args.preset}")
    for pair in args.env:
        if "=" not in pair:
            raise ConfigError(f"--env: expected KEY=VALUE, got {pair!r}")
        overrides.append(f"env.kwargs.{pair}")
    if args.success:
        overrides.append(f"env.success={args.success}")
    if args.return_threshold is not None:
        overrides.append(f"env.return_threshold={args.return_threshold}")
    if not args.config and not args.task:
        raise ConfigError("name the env: --task ENV_ID, or --config CONFIG (its env section)")
    return load_config(args.config, overrides, generate_run_id=False).env


def _label(env_id: str, kwargs: dict[str, Any]) -> str:
    from shared.service.preflight import demo_label

    return demo_label(env_id) + (f"-{kwargs['preset']}" if "preset" in kwargs else "")


def _free_name(directory: Path, label: str, kind: str) -> Path:
    i = 0
    while (directory / f"{label}-{kind}-{i:02d}.npz").exists():
        i += 1
    return directory / f"{label}-{kind}-{i:02d}.npz"


def _made(env_cfg: EnvConfig, **extra: Any) -> tuple[Any, dict[str, Any]]:
    """The env, and the kwargs a demo records: with the preset named, so file selection can match it."""
    from shared.envs import accepted_kwargs, make_env

    accepted = accepted_kwargs(env_cfg.id)
    usable = {k: v for k, v in extra.items() if accepted is None or k in accepted}
    env = make_env(env_cfg.id, **env_cfg.kwargs, **usable)
    kwargs = dict(env_cfg.kwargs)
    preset = getattr(env.unwrapped, "preset", None)
    if preset is not None:
        kwargs.setdefault("preset", preset)
    return env, kwargs


def _kept(demo: Demo, out: Path, label: str, kind: str, kept: int, count: int) -> Path:
    path = save(demo, _free_name(out, label, kind))
    print(f"  {path}: {demo.steps} steps, return {demo.episode_return:.2f} ({kept}/{count})", flush=True)
    return path


def _no_success_hint(env_cfg: EnvConfig) -> str:
    if env_cfg.success in ("auto", "terminated"):
        return (
            f" (success rule {env_cfg.success!r}: does {env_cfg.id} terminate on success or set "
            "info['is_success']? If not, use --success return_threshold --return-threshold R)"
        )
    return f" (success rule {env_cfg.success!r}, return threshold {env_cfg.return_threshold})"


def record_with_policy(args: argparse.Namespace, env_cfg: EnvConfig) -> int:
    from der.demos.policy_ref import PolicyRefError, load_policy
    from shared.envs.demonstrators import record
    from shared.envs.success import SuccessRule

    try:
        policy = load_policy(args.policy)
    except PolicyRefError as e:
        print(f"der demo record: --policy {e}", file=sys.stderr)
        return 2
    count = args.count if args.count is not None else 6
    limit = args.max_episodes or 10 * count
    env, kwargs = _made(env_cfg)
    out = Path(args.out or f"demos/{_label(env_cfg.id, {})}")
    label = _label(env_cfg.id, kwargs)
    rule = SuccessRule.for_env(env_cfg)
    print(
        f"recording {count} successful episode(s) of {env_cfg.id} {kwargs} with {args.policy} "
        f"(success: {env_cfg.success}; at most {limit} episodes)",
        flush=True,
    )
    kept = 0
    try:
        for episode in range(limit):
            if kept >= count:
                break
            seed = args.seed + episode
            try:
                demo = record(
                    env,
                    policy,
                    seed,
                    env_cfg.id,
                    kwargs,
                    source="policy",
                    device=f"policy:{args.policy}",
                    rule=rule,
                )
            except ValueError as e:  # a bad action: the controller's bug, said once
                print(f"der demo record: --policy {args.policy}: {e}", file=sys.stderr)
                return 2
            if demo.success:
                kept += 1
                _kept(demo, out, label, "policy", kept, count)
            else:
                print(f"  episode seed {seed}: no success (return {demo.episode_return:.2f}), not kept")
    finally:
        env.close()
    if kept < count:
        print(
            f"der demo record: {kept} of {count} episodes succeeded in {limit} tries"
            + ("" if kept else _no_success_hint(env_cfg)),
            file=sys.stderr,
        )
        return 1
    return 0


def record_teleop(args: argparse.Namespace, env_cfg: EnvConfig) -> int:
    from der.demos.teleop import PygameTeleop, ScriptedSource, TeleopQuit, record
    from shared.envs.success import SuccessRule

    w, h = (int(v) for v in args.size.lower().split("x"))
    count = args.count if args.count is not None else 1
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
    env, kwargs = _made(env_cfg, render_mode="rgb_array", render_size=(w // 2, h // 2))
    out = Path(args.out or f"demos/{_label(env_cfg.id, {})}")
    label = _label(env_cfg.id, kwargs)
    rule = SuccessRule.for_env(env_cfg)
    kept, seed = 0, args.seed
    print(
        f"recording {count} demo(s) of {env_cfg.id} {kwargs} with {source.device}; "
        "Esc quits, Backspace discards (keys: see der/demos/teleop.py)"
    )
    try:
        while kept < count:
            try:
                demo = record(env, source, seed, env_cfg.id, kwargs, fps=args.fps, rule=rule)
            except TeleopQuit:
                print("  quit")
                break
            except ValueError as e:  # an env teleoperation cannot drive (more than 6 action dims)
                print(f"der demo record: {e}", file=sys.stderr)
                return 2
            seed += 1
            if demo is None:
                print(f"  episode {seed - 1}: discarded")
            elif not demo.success:
                print(f"  episode {demo.seed}: no success after {demo.steps} steps, not kept")
            else:
                kept += 1
                _kept(demo, out, label, "teleop", kept, count)
            if args.input_script and source.position >= len(source.script):
                break  # a scripted input is used once
    finally:
        source.close()
        env.close()
    return 0 if kept >= count else 1


def cmd_record(args: argparse.Namespace) -> int:
    try:
        env_cfg = record_env(args)
    except ConfigError as e:
        print(f"der demo record: {e}", file=sys.stderr)
        return 2
    from shared.service.preflight import PreflightError, check_env

    try:
        check_env(env_cfg)
    except PreflightError as e:
        print(f"der demo record: {e}", file=sys.stderr)
        return 2
    return record_with_policy(args, env_cfg) if args.policy else record_teleop(args, env_cfg)


def add_record_command(dsub: Any) -> None:
    rec = dsub.add_parser(
        "record",
        help="record successful episodes of any env: with a controller you name (--policy) or by "
        "teleoperation (keyboard or gamepad)",
        description="Record successful episodes as der-demo files. With --policy MODULE:FUNCTION a "
        "controller you write (obs -> action in the env's units; a class is instantiated once, reset() is "
        "called before each episode) drives the env; without it, a pygame window shows the scene and you "
        "drive it: hold keys to move the held piece (W/S x, A/D y, R/F z, Q/E yaw, I/K pitch, J/L roll, "
        "Shift fine; for another env, action dimension k follows the k-th of W/S A/D R/F J/L I/K Q/E), "
        "Backspace discards, Esc quits. Works on a virtual display (Xvfb, or SDL_VIDEODRIVER=dummy). Only "
        "episodes that succeed by the success rule (--success, or the config's env.success) are kept.",
    )
    rec.add_argument("--task", help="env: a der task alias or any gymnasium id with Box spaces")
    rec.add_argument("--config", help="take the env and its success rule from this run config")
    rec.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    rec.add_argument(
        "--policy",
        metavar="MODULE:FUNCTION",
        help="controller to record, e.g. examples.controllers:pendulum or path/to/file.py:fn",
    )
    rec.add_argument(
        "--success",
        choices=SUCCESS_MODES,
        help="success rule (default: the config's env.success, else auto)",
    )
    rec.add_argument("--return-threshold", type=float, help="episode return that counts as success")
    rec.add_argument("--count", type=int, help="successful demos to keep (default 6 with --policy, else 1)")
    rec.add_argument(
        "--max-episodes", type=int, help="--policy: give up after this many (default 10 x count)"
    )
    rec.add_argument("--seed", type=int, default=0, help="seed of the first episode (then +1 each)")
    rec.add_argument("--preset", choices=("fast", "paper"), help="env preset of der's PyBullet tasks")
    rec.add_argument("--env", action="append", default=[], metavar="KEY=VALUE", help="extra env kwarg")
    rec.add_argument(
        "--out", help="output directory (default demos/TASK); files TASK[-PRESET]-{policy,teleop}-NN.npz"
    )
    rec.add_argument(
        "--device",
        choices=("auto", "keyboard", "gamepad"),
        default="auto",
        help="teleoperation input (auto: the first gamepad if any, else the keyboard)",
    )
    rec.add_argument("--fps", type=float, default=10.0, help="teleoperation: decisions per second at most")
    rec.add_argument("--size", default="640x480", help="teleoperation window size WxH")
    rec.add_argument(
        "--input-script", metavar="JSON", help="drive with a scripted input (a JSON list of held-key lists)"
    )
    rec.set_defaults(func=cmd_record)
