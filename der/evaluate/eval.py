"""`der eval CHECKPOINT`: the deterministic policy of a learner checkpoint over N episodes of its run's env
and success rule: success rate with a Wilson 95% interval, mean return with a t-interval, episode length,
contact-force peaks and safety stops (PyBullet tasks), and on request an animation of the first episode."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

Z95 = 1.959963984540054


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a proportion (stays inside [0, 1], sane at 0/n and n/n)."""
    if n <= 0:
        return float("nan"), float("nan")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def t_interval(values: list[float]) -> tuple[float, float]:
    """(mean, 95% half-width) by Student's t (der.results.load' quantiles); nan half-width for one value."""
    from der.results.load import t_quantile

    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan")
    if v.size == 1:
        return float(v[0]), float("nan")
    return float(v.mean()), float(t_quantile(v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))


def run_episode(env: Any, policy: Any, actions: Any, rule: Any, seed: int) -> dict[str, Any]:
    """One episode of the greedy policy: return, length, success by the run's rule, force peak, stop."""
    obs, info = env.reset(seed=seed)
    rule.reset()
    ret, steps, peak, safety = 0.0, 0, None, False  # peak: None for an env that reports no contact force
    while True:
        obs, reward, term, trunc, info = env.step(actions.to_env(policy(np.asarray(obs))))
        rule.update(float(reward), bool(term), bool(trunc), info)
        ret, steps = ret + float(reward), steps + 1
        if "contact_force" in info:
            peak = max(peak or 0.0, float(info["contact_force"]))
        safety = safety or bool(info.get("safety_stop", False))
        if term or trunc:
            break
    return {"seed": seed, "return": ret, "length": steps, "success": bool(rule.success()),
            "contact_force_peak": peak, "safety_stop": safety}  # fmt: skip


def evaluate(policy: Any, cfg: Any, episodes: int, seed: int) -> dict[str, Any]:
    """The report of `episodes` episodes (seeds seed, seed + 1, ...) on the run's env."""
    from shared.envs import make_env
    from shared.envs.success import SuccessRule
    from shared.spec import env_info

    env = make_env(cfg.env.id, **cfg.env.kwargs)
    try:
        policy.check_spaces(env)
        actions, rule = env_info(cfg.env).actions, SuccessRule.for_env(cfg.env)
        eps = [run_episode(env, policy, actions, rule, seed + i) for i in range(episodes)]
    finally:
        env.close()
    wins = sum(e["success"] for e in eps)
    low, high = wilson(wins, len(eps))
    ret, ret_half = t_interval([e["return"] for e in eps])
    peaks = [e["contact_force_peak"] for e in eps if e["contact_force_peak"] is not None]
    return {
        "checkpoint": policy.path, "env": cfg.env.id, "env_kwargs": dict(cfg.env.kwargs),
        "success_rule": cfg.env.success, "episodes": len(eps), "successes": wins,
        "success_rate": wins / len(eps), "success_ci95": [low, high],
        "return_mean": ret, "return_ci95_half": ret_half,
        "length_mean": float(np.mean([e["length"] for e in eps])),
        "contact_force_peak_mean": float(np.mean(peaks)) if peaks else None,
        "contact_force_peak_max": float(np.max(peaks)) if peaks else None,
        "safety_stops": sum(e["safety_stop"] for e in eps), "per_episode": eps,
    }  # fmt: skip


def _config(policy: Any, path: str | None, sets: list[str]) -> Any:
    """The run config: --config's, else the one the checkpoint holds; --set applies to either."""
    import tempfile

    import yaml

    from shared.config import load_config

    if path:
        return load_config(path, sets, warn=lambda _: None)
    if not policy.config:
        raise ValueError(f"{policy.path} holds no run config; give the run's config.yaml with --config")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d) / "config.yaml"
        tmp.write_text(yaml.safe_dump(policy.config))
        return load_config(str(tmp), sets, warn=lambda _: None)


def cmd_eval(args: argparse.Namespace) -> int:
    from der.evaluate.checkpoint_policy import load_checkpoint_policy
    from shared.config import ConfigError

    if args.episodes < 1:
        print(f"error: --episodes: expected >= 1, got {args.episodes}", file=sys.stderr)
        return 2
    try:
        policy = load_checkpoint_policy(args.checkpoint)
        cfg = _config(policy, args.config, args.set)
        report = evaluate(policy, cfg, args.episodes, args.seed)
    except (ValueError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    r = report
    low, high = r["success_ci95"]
    last = args.seed + r["episodes"] - 1
    print(f"{r['checkpoint']}: {r['episodes']} episodes of {r['env']} {r['env_kwargs']} (seeds {args.seed}.."
          f"{last}, deterministic policy, success by {r['success_rule']})")  # fmt: skip
    print(f"  success rate   {r['success_rate']:.3f}  (95% Wilson {low:.3f}..{high:.3f}, "
          f"{r['successes']}/{r['episodes']})")  # fmt: skip
    print(f"  return         {r['return_mean']:.3f} ± {r['return_ci95_half']:.3f} (95% t)")
    print(f"  length         {r['length_mean']:.1f} steps")
    if r["contact_force_peak_max"] is not None:
        mean, top = r["contact_force_peak_mean"], r["contact_force_peak_max"]
        print(f"  contact force  peak {mean:.1f} N mean, {top:.1f} N max; safety stops {r['safety_stops']}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.json}")
    if args.render:
        return _render(args, policy, cfg)
    return 0


def _render(args: argparse.Namespace, policy: Any, cfg: Any) -> int:
    from der.evaluate.render import RENDERABLE, render_episode, save_frames
    from shared.envs import make_env, resolve_env_id

    if resolve_env_id(cfg.env.id) not in {resolve_env_id(t) for t in RENDERABLE}:
        print(f"error: --render: {cfg.env.id} has no renderer (renderable: {', '.join(RENDERABLE)})",
              file=sys.stderr)  # fmt: skip
        return 2
    env = make_env(cfg.env.id, render_mode="rgb_array", **cfg.env.kwargs)
    try:
        from shared.spec import env_info

        actions = env_info(cfg.env).actions
        frames, info = render_episode(env, lambda o: actions.to_env(policy(o)), args.seed, None,
                                      max(1, env.unwrapped.max_episode_steps // 100), 400)  # fmt: skip
    finally:
        env.close()
    out = save_frames(frames, Path(args.render), 10.0)
    print(f"wrote {out}: {len(frames)} frames of the episode with seed {args.seed}")
    return 0


def add_eval_command(sub: Any) -> None:
    p = sub.add_parser(
        "eval",
        help="a checkpoint's deterministic policy over N episodes: success rate with a CI, return, forces",
        description=__doc__ + " The env and success rule are the run's (from the checkpoint, or --config).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("checkpoint", help="a learner checkpoint, e.g. runs/ID/checkpoints/final.pt")
    p.add_argument("--episodes", type=int, default=20, help="episodes to run (default 20)")
    p.add_argument("--seed", type=int, default=10_000, help="seed of the first episode (then +1 each)")
    p.add_argument("--config", help="run config YAML to take the env from instead of the checkpoint's")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    p.add_argument("--json", metavar="FILE", help="also write the report (and every episode) as JSON")
    p.add_argument("--render", metavar="OUT.gif", help="animate the first episode (PyBullet tasks)")
    p.set_defaults(func=cmd_eval)
