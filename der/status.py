"""`der status`: the services of a run that are alive now (their liveliness tokens) and their stats."""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from typing import Any

from shared.config import ConfigError


# ---- der status ------------------------------------------------------------------------------------
def cmd_status(args: argparse.Namespace) -> int:
    from shared.bus.session import open_session, payload_bytes
    from shared.config import BusConfig, SecurityConfig
    from shared.protocol.keys import ALIVE_ROLES, Keys, alive_any_run
    from shared.protocol.messages import Stats, StatsRequest, decode_message
    from shared.protocol.wire import WireError
    from shared.security.flags import security_overrides
    from shared.security.session import SecurityError

    sec: dict[str, Any] = {}
    for item in security_overrides(args):
        key, _, value = item.removeprefix("bus.security.").partition("=")
        sec[key] = value == "true" if value in ("true", "false") else value
    from shared.security.certs import CERT_ROLES

    role = getattr(args, "as_role", "observer")
    expect = [tuple(e.split("/", 1)) for e in getattr(args, "expect", [])]
    bad = [e for e in expect if e[0] not in ALIVE_ROLES or (len(e) == 2 and not e[1])]
    if role not in CERT_ROLES or bad:
        what = (
            f"--as {role!r}: one of {', '.join(CERT_ROLES)}"
            if bad == []
            else (f"--expect {'/'.join(bad[0])!r}: ROLE[/INSTANCE] with ROLE one of {', '.join(ALIVE_ROLES)}")
        )
        print(f"error: der status: {what}", file=sys.stderr)
        return 2
    if role != "observer" and not args.run_id:
        print(f"error: der status: --as {role} watches one run only: give --run-id", file=sys.stderr)
        return 2
    try:
        bus = BusConfig(hub=args.hub, connect=args.connect, security=SecurityConfig(**sec))
        # With access control on, the status session's own rules cover every run (der/*/...) or the one asked.
        session = open_session(bus, role, args.run_id or "*")
    except (ConfigError, SecurityError, ValueError) as e:
        print(f"error: der status: {e}", file=sys.stderr)
        return 2
    try:
        time.sleep(args.wait)
        key = f"der/{args.run_id}/alive/**" if args.run_id else alive_any_run()
        members: list[tuple[str, str, str]] = []
        refused = 0
        for reply in session.liveliness().get(key, timeout=2.0):
            if reply.ok is None:
                continue
            # Anyone on the network may declare a token: only keys der declares are listed.
            parts = str(reply.ok.key_expr).split("/")
            parsed = None
            with contextlib.suppress(ValueError):  # a run id with key syntax
                parsed = Keys(parts[1]).parse_alive(str(reply.ok.key_expr)) if len(parts) > 1 else None
            if parsed is None:
                refused += 1
            else:
                members.append((parts[1], *parsed))
        if refused:
            print(f"note: ignored {refused} liveliness key(s) der does not declare", file=sys.stderr)
        if expect:
            return _expected_live(expect, members)
        if not members:
            hint = "" if bus.security.tls else " (services of a run with TLS on answer only with --certs DIR)"
            print("no live der services found" + (f" for run {args.run_id}" if args.run_id else "") + hint)
            return 1
        for run_id in sorted({m[0] for m in members}):
            print(f"run {run_id}")
            for _, role, inst in sorted(m for m in members if m[0] == run_id):
                line = f"  {role:<8} {inst:<12}"
                expected = Keys(run_id).stats(role, inst)
                for reply in session.get(expected, payload=StatsRequest().encode(), timeout=1.0):
                    if reply.ok is None or str(reply.ok.key_expr) != expected:
                        continue
                    try:
                        st = decode_message(payload_bytes(reply.ok), (Stats,))
                        line += "  " + _stats_brief(role, st.data)
                    except (WireError, TypeError, AttributeError) as e:
                        line += f"  (a bad stats reply: {str(e)[:80]})"
                print(line)
        return 0
    finally:
        session.close()


def _expected_live(expect: list[tuple[str, ...]], members: list[tuple[str, str, str]]) -> int:
    """--expect: 0 when every ROLE[/INSTANCE] asked for holds a token, else 1; one line either way."""
    live = {(role, inst) for _, role, inst in members}
    missing = [e for e in expect if not any(r == e[0] and (len(e) == 1 or i == e[1]) for r, i in live)]
    if missing:
        print("not live: " + ", ".join("/".join(e) for e in missing))
        return 1
    print("live: " + ", ".join("/".join(e) for e in expect))
    return 0


def _stats_brief(role: str, d: dict[str, Any]) -> str:
    """One line of a service's stats (values are shown as they came: this only reads, never computes),
    then what it refused, by kind, when it refused anything (its log says why)."""
    line = _role_brief(role, d)
    counts = [(k, v) for k, v in d.items() if k.startswith("rejected.") and isinstance(v, int) and v > 0]
    kinds = sorted(counts, key=lambda kv: -kv[1])
    if kinds:
        line += "  refused: " + ", ".join(f"{k.removeprefix('rejected.')} {v:,}" for k, v in kinds[:4])
    return line


def _role_brief(role: str, d: dict[str, Any]) -> str:

    def get(*path: str) -> Any:
        v: Any = d
        for p in path:
            v = v.get(p) if isinstance(v, dict) else None
        return v

    if role == "replay":
        zone = get("shard", "zone_by_source")
        return f"size {get('shard', 'size')}  zone {zone}  rejected {get('rejected') or 0}"
    if role == "pool":
        return (
            f"episodes {get('episodes')}  transitions {get('transitions')}  rejected {get('rejected') or 0}"
        )
    if role == "learner":
        return f"iteration {get('iteration')}  updates {get('updates')}  env_steps {get('env_steps')}"
    if role == "actor":
        return f"workers alive {get('workers_alive')}/{get('workers')}  restarts {get('restarts')}"
    if role == "worker":
        return (
            f"steps {get('steps')}  episodes {get('episodes')}  sent {get('sent')}  acked {get('acked')}"
            f"  weights v{get('weights_version')}  noise {get('noise_scale')}  rss {get('rss_mib')} MiB"
        )
    return ""
