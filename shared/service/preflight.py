"""The checks every service's command line runs before it starts (and `der run` before it starts any):
the env can be made and driven, and the security material of a role is usable. Each role adds its own
(services/<role>/checks.py); der/run/preflight.py composes them for `der run`. A failed check raises
PreflightError, which names the config key, so a run that cannot work fails in seconds with the reason,
not minutes later in a service's log (issue 6).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from shared.config import EnvConfig, RunConfig
from shared.spec import EnvInfo


class PreflightError(ValueError):
    """A run that cannot work as configured; `key` is the config key to change."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key}: {reason}")
        self.key, self.reason = key, reason


def demo_label(env_id: str) -> str:
    """A file and folder name for an env's demos (der/PegInHole-v0 -> der_PegInHole-v0)."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", env_id)


def no_demos_help(env_id: str, structure: str, count: int, found: str) -> str:
    """The one error for demos that are needed and cannot be had: names the env and the ways in."""
    out = f"demos/{demo_label(env_id)}"
    return (
        f"replay.structure {structure!r} preloads {count} human demo(s) of {env_id}, and {found}. "
        f"Three ways to get demos of {env_id}:\n"
        f"  1. a controller you write (obs -> action):  der demo record --task {env_id} "
        f"--policy MODULE:FUNCTION --count {count} --out {out}\n"
        f"  2. teleoperation (keyboard or gamepad):    der demo record --task {env_id} --count {count} "
        f"--out {out}\n"
        f"  3. a Minari dataset:                        der demo import DATASET_ID --out {out}\n"
        f"then train with --set demos.source=files --set demos.path={out}; "
        "or train without human demos: --set replay.structure=none"
    )


def check_env(env: EnvConfig) -> EnvInfo:
    """The env can be made with these kwargs and has spaces der can drive."""
    from shared.envs import MAKE_KWARGS, accepted_kwargs, registered_id, split_kwargs
    from shared.spec import env_info

    try:
        gym_id = registered_id(env.id)
    except ValueError as e:
        raise PreflightError("env.id", str(e)) from None
    _, foreign = split_kwargs(gym_id, env.kwargs)
    if foreign:
        takes = sorted((accepted_kwargs(gym_id) or frozenset()) - MAKE_KWARGS)
        raise PreflightError(
            "env.kwargs",
            f"{gym_id} does not take {', '.join(foreign)} (it takes: {', '.join(takes) or 'none'})",
        )
    try:
        info = env_info(env)
    except ValueError as e:  # make_env's verdict on the spaces
        raise PreflightError("env.id", str(e)) from None
    except Exception as e:  # whatever the env's own constructor raises
        raise PreflightError(
            "env", f"{gym_id} {env.kwargs} could not be made: {type(e).__name__}: {e}"
        ) from None
    try:
        info.actions  # noqa: B018 - raises for unbounded action spaces
    except ValueError as e:
        raise PreflightError("env.id", f"{gym_id}: {e}") from None
    return info


def describe_env(cfg: RunConfig, info: EnvInfo) -> str:
    """The one line that says what der will drive: spaces, bounds and episode length."""
    low, high = np.array(info.act_low), np.array(info.act_high)
    bounds = f"[{low.min():g}, {high.max():g}]" if info.act_dim > 1 else f"[{low[0]:g}, {high[0]:g}]"
    return (
        f"env {info.gym_id} {cfg.env.kwargs or ''}".rstrip()
        + f": obs {info.obs_dim}, act {info.act_dim} in {bounds}, at most {info.max_episode_steps} steps"
    )


def available_memory_bytes() -> int | None:
    """MemAvailable of /proc/meminfo (None where there is none)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def check_security(cfg: RunConfig, roles: tuple[str, ...]) -> list[str]:
    """With bus.security on: each role's certificate (readable, signed for that role, not expired) and its
    usrpwd line; one line saying what is on. `der run` also checks the observer's (its own session)."""
    sec = cfg.bus.security
    if not (sec.tls or sec.usrpwd_file):
        return []
    from shared.security.certs import CertError, check_role_cert
    from shared.security.session import SecurityError, acl_enabled, cert_paths, read_password

    for role in roles:
        try:
            if sec.tls:
                check_role_cert(cert_paths(cfg.bus, role), role)
            if sec.usrpwd_file:
                read_password(sec.usrpwd_file, role)
        except CertError as e:
            raise PreflightError("bus.security.tls", str(e)) from None
        except SecurityError as e:
            raise PreflightError(
                "bus.security.usrpwd_file", str(e).removeprefix("bus.security.usrpwd_file ")
            ) from None
    on = [name for name, flag in (("mutual TLS", sec.tls), ("usrpwd", bool(sec.usrpwd_file)),
                                   ("access control", acl_enabled(cfg.bus))) if flag]  # fmt: skip
    where = f" (certificates in {sec.certs_dir})" if sec.tls else ""
    return [f"security: {', '.join(on)}{where}"]
