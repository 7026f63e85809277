"""Demonstration files: one whole episode per file, versioned, validated on load.

Format (``der-demo`` version 1)
-------------------------------
A NumPy ``.npz`` archive (``numpy.savez_compressed``; plain arrays only, loaded with
``allow_pickle=False``) holding:

============  ==================  ==========================================================================
key           dtype, shape        meaning
============  ==================  ==========================================================================
``obs``       float32 [T+1, D]    raw observations (not normalised), from ``reset`` to the last ``step``
``action``    float32 [T, A]      actions in the env's action units (der's tasks: [-1, 1])
``reward``    float32 [T]         rewards as the env returned them
``meta``      str (0-d)           JSON object, below
============  ==================  ==========================================================================

``meta`` fields: ``format`` ("der-demo"), ``version`` (1), ``task`` (gymnasium id, e.g.
"der/PegInHole-v0"), ``env_kwargs`` (object; e.g. {"preset": "fast"}), ``source`` ("scripted",
"teleop", "policy" or "minari"), ``device`` (e.g. "script", "keyboard", "gamepad",
"policy:mymodule:controller", "minari:DATASET_ID"), ``seed`` (the env's reset seed, int), ``success``
(bool), ``terminated``, ``truncated`` (bool: how the episode ended), ``created`` (ISO 8601 UTC), and
optionally ``notes`` and ``success_rule`` (the rule ``success`` was decided by, as in the run config's
``env.success``: ``{"mode": "auto" | "info" | "terminated" | "return_threshold", "return_threshold":
number or null}``; files without it were decided by "auto"). Every value is checked on load; a bad file
raises ``DemoError`` naming the file, the field and what is wrong.
"""

from __future__ import annotations

import datetime as _dt
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.envs.success import MODES

FORMAT = "der-demo"
VERSION = 1
SOURCES = ("scripted", "teleop", "policy", "minari")
MAX_STEPS = 1_000_000


class DemoError(ValueError):
    """A demo file or episode that breaks the format; the message names the file and the field."""

    def __init__(self, where: str, field_name: str, reason: str) -> None:
        super().__init__(f"{where}: {field_name}: {reason}")
        self.where, self.field, self.reason = where, field_name, reason


@dataclass
class Demo:
    """One demonstration episode (raw arrays) and its metadata."""

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    task: str
    env_kwargs: dict[str, Any]
    source: str
    device: str
    seed: int
    success: bool
    terminated: bool
    truncated: bool
    created: str = field(
        default_factory=lambda: _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    )
    notes: str = ""
    success_rule: dict[str, Any] = field(default_factory=lambda: {"mode": "auto", "return_threshold": None})

    def __post_init__(self) -> None:
        validate(self, "demo")

    @property
    def steps(self) -> int:
        return int(self.reward.shape[0])

    @property
    def episode_return(self) -> float:
        return float(np.sum(self.reward, dtype=np.float64))

    def meta(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "task": self.task,
            "env_kwargs": self.env_kwargs,
            "source": self.source,
            "device": self.device,
            "seed": self.seed,
            "success": self.success,
            "terminated": self.terminated,
            "truncated": self.truncated,
            "created": self.created,
            "notes": self.notes,
            "success_rule": self.success_rule,
        }

    def rule(self):
        """A fresh SuccessRule as this demo's ``success`` was decided (shared/envs/success.py)."""
        from shared.envs.success import SuccessRule

        return SuccessRule(self.success_rule["mode"], self.success_rule.get("return_threshold"))

    def episode(self) -> dict[str, Any]:
        """The raw-episode dict the replay shards preload (obs, action, reward, terminated)."""
        return {
            "obs": self.obs,
            "action": self.action,
            "reward": self.reward,
            "terminated": self.terminated,
            "truncated": self.truncated,
            "seed": self.seed,
            "success": self.success,
        }


def validate(demo: Demo, where: str) -> None:
    """Raise DemoError unless the arrays and metadata follow the format."""
    arrays = {}
    for name, ndim in (("obs", 2), ("action", 2), ("reward", 1)):
        arr = getattr(demo, name)
        if not isinstance(arr, np.ndarray):
            raise DemoError(where, name, f"expected a numpy array, got {type(arr).__name__}")
        if arr.dtype != np.float32:
            raise DemoError(where, name, f"dtype {arr.dtype}, expected float32")
        if arr.ndim != ndim:
            raise DemoError(where, name, f"shape {arr.shape}, expected {ndim} dimensions")
        if not np.all(np.isfinite(arr)):
            raise DemoError(where, name, "contains NaN or infinite values")
        arrays[name] = arr
    t = arrays["reward"].shape[0]
    if not 1 <= t <= MAX_STEPS:
        raise DemoError(where, "reward", f"{t} steps, expected 1 to {MAX_STEPS}")
    if arrays["obs"].shape[0] != t + 1:
        raise DemoError(where, "obs", f"{arrays['obs'].shape[0]} rows, expected steps + 1 = {t + 1}")
    if arrays["action"].shape[0] != t:
        raise DemoError(where, "action", f"{arrays['action'].shape[0]} rows, expected steps = {t}")
    if arrays["obs"].shape[1] < 1 or arrays["action"].shape[1] < 1:
        raise DemoError(where, "obs/action", "need at least one column")
    for name in ("task", "source", "device", "created", "notes"):
        if not isinstance(getattr(demo, name), str):
            raise DemoError(where, name, f"expected a string, got {type(getattr(demo, name)).__name__}")
    if not demo.task:
        raise DemoError(where, "task", "empty")
    if demo.source not in SOURCES:
        raise DemoError(where, "source", f"{demo.source!r}, expected one of {list(SOURCES)}")
    if not isinstance(demo.env_kwargs, dict):
        raise DemoError(where, "env_kwargs", f"expected an object, got {type(demo.env_kwargs).__name__}")
    if isinstance(demo.seed, bool) or not isinstance(demo.seed, int):
        raise DemoError(where, "seed", f"expected an integer, got {demo.seed!r}")
    for name in ("success", "terminated", "truncated"):
        if not isinstance(getattr(demo, name), bool):
            raise DemoError(where, name, f"expected true or false, got {getattr(demo, name)!r}")
    if demo.terminated and demo.truncated:
        raise DemoError(where, "terminated/truncated", "an episode cannot end both ways")
    _validate_rule(demo.success_rule, where)


def _validate_rule(rule: Any, where: str) -> None:
    if not isinstance(rule, dict) or set(rule) - {"mode", "return_threshold"} or "mode" not in rule:
        raise DemoError(where, "success_rule", f"expected {{mode, return_threshold}}, got {rule!r}")
    mode, threshold = rule["mode"], rule.get("return_threshold")
    if mode not in MODES:
        raise DemoError(where, "success_rule.mode", f"{mode!r}, expected one of {list(MODES)}")
    field_name = "success_rule.return_threshold"
    if mode == "return_threshold":
        number = isinstance(threshold, int | float) and not isinstance(threshold, bool)
        if not number or not np.isfinite(threshold):
            raise DemoError(where, field_name, f"expected a finite number, got {threshold!r}")
    elif threshold is not None:
        raise DemoError(where, field_name, f"only used by mode return_threshold, got {threshold!r}")


def save(demo: Demo, path: str | Path) -> Path:
    """Write one demo to ``path`` (``.npz`` appended when missing); returns the path written."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    validate(demo, str(path))
    np.savez_compressed(
        path, obs=demo.obs, action=demo.action, reward=demo.reward, meta=np.array(json.dumps(demo.meta()))
    )
    return path


def load(path: str | Path) -> Demo:
    """Read and validate one demo file; DemoError says which file and field are wrong."""
    where = str(path)
    try:
        archive = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise DemoError(where, "file", "not found") from None
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
        raise DemoError(where, "file", f"not a readable .npz archive ({e})") from None
    with archive:
        missing = [k for k in ("obs", "action", "reward", "meta") if k not in archive.files]
        if missing:
            raise DemoError(where, "file", f"missing entries {missing}")
        try:
            arrays = {k: archive[k] for k in ("obs", "action", "reward", "meta")}
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
            raise DemoError(where, "file", f"corrupt entry ({e})") from None
    try:
        meta = json.loads(str(arrays["meta"][()]))
    except (ValueError, TypeError) as e:
        raise DemoError(where, "meta", f"not a JSON string ({e})") from None
    if not isinstance(meta, dict):
        raise DemoError(where, "meta", "expected a JSON object")
    if meta.get("format") != FORMAT:
        raise DemoError(where, "meta.format", f"{meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise DemoError(where, "meta.version", f"{meta.get('version')!r}, this der reads version {VERSION}")
    required = ("task", "env_kwargs", "source", "device", "seed", "success", "terminated", "truncated")
    absent = [k for k in required if k not in meta]
    if absent:
        raise DemoError(where, "meta", f"missing fields {absent}")
    return _build(where, arrays, meta)


def _build(where: str, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Demo:
    keys = ("task", "env_kwargs", "source", "device", "seed", "success", "terminated", "truncated")
    try:
        return Demo(
            obs=arrays["obs"], action=arrays["action"], reward=arrays["reward"], **{k: meta[k] for k in keys},
            created=meta.get("created", ""), notes=meta.get("notes", ""),
            success_rule=meta.get("success_rule", {"mode": "auto", "return_threshold": None}),
        )  # fmt: skip
    except DemoError as e:  # name the file, not "demo"
        raise DemoError(where, e.field, e.reason) from None


def load_dir(directory: str | Path, count: int | None = None) -> list[Demo]:
    """The ``*.npz`` demos of a directory in name order (the first ``count`` when given)."""
    d = Path(directory)
    if not d.is_dir():
        raise DemoError(str(d), "directory", "not found")
    files = sorted(d.glob("*.npz"))
    if not files:
        raise DemoError(str(d), "directory", "holds no .npz demo files")
    if count is not None:
        if len(files) < count:
            raise DemoError(str(d), "directory", f"holds {len(files)} demos, {count} requested")
        files = files[:count]
    return [load(f) for f in files]


def summary(demo: Demo) -> dict[str, Any]:
    """Figures `der demo inspect` prints: length, return, how it ended, force peaks."""
    obs = demo.obs
    out: dict[str, Any] = {
        "task": demo.task,
        "env_kwargs": demo.env_kwargs,
        "source": demo.source,
        "device": demo.device,
        "seed": demo.seed,
        "success": demo.success,
        "ended": "terminated" if demo.terminated else ("truncated" if demo.truncated else "cut"),
        "steps": demo.steps,
        "return": round(demo.episode_return, 4),
        "created": demo.created,
    }
    if obs.shape[1] == 13:  # der's assembly contract: position, quaternion, force, torque
        force = np.linalg.norm(obs[:, 7:10].astype(np.float64), axis=1)
        torque = np.linalg.norm(obs[:, 10:13].astype(np.float64), axis=1)
        out["start_position"] = [round(float(v), 5) for v in obs[0, :3]]
        out["final_position"] = [round(float(v), 5) for v in obs[-1, :3]]
        out["max_force_N"] = round(float(force.max()), 3)
        out["max_torque_Nm"] = round(float(torque.max()), 4)
        out["steps_in_contact"] = int(np.sum(force > 1e-6))
    return out
