"""`der render`: an animated GIF (or a PNG still) of one episode of a PyBullet task, headless."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

RENDERABLE = ("peg-in-hole", "lap-joint")


def _policy_from_checkpoint(path: str, env: Any):
    """A greedy policy (obs -> action) from a learner checkpoint, checked against the env's spaces."""
    from der.evaluate.checkpoint_policy import load_checkpoint_policy

    try:
        policy = load_checkpoint_policy(path)
        policy.check_spaces(env)
    except ValueError as e:
        raise SystemExit(f"der render: {e}") from None
    return policy


def render_episode(env: Any, policy: Any, seed: int, actions: np.ndarray | None, every: int,
                   max_frames: int) -> tuple[list[np.ndarray], dict[str, Any]]:  # fmt: skip
    """Frames of one episode (every `every` decisions, first and last always) and its final info."""
    obs, info = env.reset(seed=seed)
    if hasattr(policy, "reset"):
        policy.reset()
    frames = [env.render()]
    steps = 0
    while True:
        action = actions[steps] if actions is not None else policy(obs)
        obs, _, term, trunc, info = env.step(action)
        steps += 1
        done = term or trunc or (actions is not None and steps >= len(actions))
        if steps % every == 0 or done:
            frames.append(env.render())
        if done or len(frames) >= max_frames:
            break
    info = dict(info, steps=steps)
    return frames, info


def save_frames(frames: list[np.ndarray], out: Path, fps: float) -> Path:
    from PIL import Image

    out.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    if out.suffix.lower() == ".png":  # the first and the last frame side by side
        first, last = images[0], images[-1]
        sheet = Image.new("RGB", (first.width + last.width, first.height), "white")
        sheet.paste(first, (0, 0))
        sheet.paste(last, (first.width, 0))
        sheet.save(out)
    else:
        images[0].save(out, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0,
                       optimize=True)  # fmt: skip
    return out


def cmd_render(args: argparse.Namespace) -> int:
    from shared.demos.files import DemoError, load
    from shared.envs import make_env, resolve_env_id

    out = Path(args.out)
    if out.suffix.lower() not in (".gif", ".png"):
        print(
            "der render: --out must end in .gif (animation) or .png (first and last frame)", file=sys.stderr
        )
        return 2
    kwargs: dict[str, Any] = {}
    actions = None
    seed = args.seed
    task = args.task
    if args.demo:
        try:
            demo = load(args.demo)
        except DemoError as e:
            print(f"der render: {e}", file=sys.stderr)
            return 2
        if task and resolve_env_id(task) != demo.task:
            print(f"der render: {args.demo} is a demo of {demo.task}, not {task}", file=sys.stderr)
            return 2
        task, kwargs, actions, seed = demo.task, dict(demo.env_kwargs), demo.action, demo.seed
    if not task:
        print("der render: --task is needed (or --demo FILE)", file=sys.stderr)
        return 2
    if resolve_env_id(task) not in {resolve_env_id(t) for t in RENDERABLE}:
        print(f"der render: {task} has no renderer; renderable: {', '.join(RENDERABLE)}", file=sys.stderr)
        return 2
    if args.preset and not args.demo:
        kwargs["preset"] = args.preset
    w, h = (int(v) for v in args.size.lower().split("x"))
    env = make_env(task, render_mode="rgb_array", render_size=(w, h), **kwargs)
    try:
        if actions is not None:
            policy, what = None, f"demo {args.demo}"
        elif args.policy:
            policy, what = _policy_from_checkpoint(args.policy, env), f"policy {args.policy}"
        else:
            from shared.envs.demonstrators import scripted_policy

            policy, what = scripted_policy(env, seed=seed), "scripted demonstrator"
        every = args.every or max(1, env.unwrapped.max_episode_steps // 100)
        frames, info = render_episode(env, policy, seed, actions, every, args.max_frames)
    finally:
        env.close()
    save_frames(frames, out, args.fps)
    verdict = (
        "success" if info.get("is_success") else ("safety stop" if info.get("safety_stop") else "no success")
    )
    print(f"{out}: {len(frames)} frames of {resolve_env_id(task)} {kwargs} ({what}, seed {seed}): "
          f"{verdict} after {info['steps']} decisions")  # fmt: skip
    return 0


def add_render_command(sub: Any) -> None:
    r = sub.add_parser(
        "render",
        help="animate one episode of a PyBullet task to a GIF (scripted, a checkpoint's policy, or a demo)",
        description="Render one episode headless (TinyRenderer). Without --policy or --demo the task's "
        "scripted demonstrator acts.",
    )
    r.add_argument("--task", choices=RENDERABLE, help="task (taken from the file with --demo)")
    src = r.add_mutually_exclusive_group()
    src.add_argument(
        "--policy", metavar="CHECKPOINT", help="a learner checkpoint (runs/ID/checkpoints/final.pt)"
    )
    src.add_argument("--demo", metavar="FILE", help="replay a demo file's actions")
    r.add_argument(
        "--out", required=True, help="FILE.gif (animation) or FILE.png (first and last frame side by side)"
    )
    r.add_argument("--preset", choices=("fast", "paper"), help="env preset (default: the env's, fast)")
    r.add_argument("--seed", type=int, default=0, help="episode seed (ignored with --demo)")
    r.add_argument("--every", type=int, default=0, help="a frame every N decisions (default: ~100 frames)")
    r.add_argument("--max-frames", type=int, default=400, help="stop after this many frames")
    r.add_argument("--fps", type=float, default=10.0, help="GIF frame rate")
    r.add_argument("--size", default="320x240", help="frame size WxH")
    r.set_defaults(func=cmd_render)
