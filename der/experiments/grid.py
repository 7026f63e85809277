"""Experiment grids (`der experiment`): a base config, common overrides and a grid of config keys whose
every combination is one `der run` with its own run directory; pure (no processes, no Zenoh).

A grid file (YAML):

    base: configs/point-insertion.yaml       # the run config every run starts from
    out: runs/experiments/point-insertion    # optional; default runs/experiments/<grid file name>
    set: [stop.time_s=300]                   # optional overrides for every run
    grid:                                    # every combination of these values is one run
      replay.structure: [none, all_shots_all]
      der.enabled: [true, false]
      seed: [0, 1, 2]

`grid` may also be a list of such blocks over the same keys: the runs are the union of each block's
combinations (a combination listed by two blocks runs once). A one-factor-at-a-time study, e.g.:

    grid:
      - {replay.num_shards: [2], der.refresh_interval: [250, 1000, 4000], seed: [0, 1, 2]}
      - {replay.num_shards: [1, 4], der.refresh_interval: [1000], seed: [0, 1, 2]}

The results directory holds one run directory per combination (named from its values, e.g.
`replay.structure-none_der.enabled-true_seed-0`), its log beside it, and `index.json`: every run with its
values and status. A run is done once its summary.json names a stop rule; one that has a learner
checkpoint but no such summary was interrupted and can be resumed (`der run --resume`).

`der experiment --reuse OTHER_RESULTS_DIR` copies a done run of another results directory instead of
running one whose config is the same (`reusable_run`): every key equal but the run's identity (run_id,
out_dir, bus.hub) and stop limits that bound neither run (e.g. stop.time_s 1800 against 3600 for a run
that stopped at 0.9 success after 1,500 s). The copy's `reused.json` names its source. Only the config is
compared, so reuse runs made by the same code.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import shutil
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from shared.config import SUCCESS_STOP, ConfigError, load_config

MAX_RUNS = 10_000
INDEX = "index.json"
REUSED = "reused.json"
IDENTITY_KEYS = ("run_id", "out_dir", "bus.hub")  # differ between any two runs, never change what they do
STOP_LIMITS = {"stop.time_s": "time_s", "stop.env_steps": "env_steps", "stop.iterations": "iterations"}
STATUSES = ("pending", "running", "done", "failed", "interrupted")


class GridError(ValueError):
    """A grid file that cannot be run; the message names the field."""


class GridFile(BaseModel):
    model_config = ConfigDict(extra="forbid")

    base: str = Field(description="run config YAML every run starts from")
    out: str | None = Field(None, description="results directory (default runs/experiments/<grid name>)")
    set: list[str] = Field(default_factory=list, description="KEY=VALUE overrides for every run")
    grid: dict[str, list[Any]] | list[dict[str, list[Any]]] = Field(
        description="config key -> values, every combination a run; or a list of such blocks over the same "
        "keys, whose runs are the union of theirs"
    )

    @field_validator("set")
    @classmethod
    def _overrides(cls, v: list[str]) -> list[str]:
        bad = [s for s in v if "=" not in s]
        if bad:
            raise ValueError(f"expected KEY=VALUE, got {bad[0]!r}")
        return v

    @field_validator("grid")
    @classmethod
    def _grid(cls, v: dict[str, list[Any]] | list[dict[str, list[Any]]]) -> list[dict[str, list[Any]]]:
        blocks = [v] if isinstance(v, dict) else v
        if not blocks:
            raise ValueError("needs at least one block of keys with lists of values")
        for i, block in enumerate(blocks):
            where = f"block {i + 1}: " if isinstance(v, list) else ""
            if not block:
                raise ValueError(f"{where}needs at least one key with a list of values")
            if list(block) != list(blocks[0]):
                raise ValueError(f"{where}has keys {list(block)}, block 1 has {list(blocks[0])}: every block "
                                 "names the same keys in the same order")  # fmt: skip
            for key, values in block.items():
                if not values:
                    raise ValueError(f"{where}{key}: needs at least one value")
                if len({_text(x) for x in values}) != len(values):
                    raise ValueError(f"{where}{key}: a value is listed twice")
        return blocks


def _text(value: Any) -> str:
    """A value as `--set` takes it (YAML flow style for lists and maps, lower-case booleans)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, (list, dict)):
        return yaml.safe_dump(value, default_flow_style=True).strip()
    return str(value)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", text).strip("-")[:60] or "x"


class Run(BaseModel):
    """One combination: its name (the run directory's), its grid values and every override it needs."""

    name: str
    params: dict[str, Any]
    overrides: list[str]


class Grid(BaseModel):
    path: str
    base: Path
    out: Path
    common: list[str]
    keys: list[str]
    runs: list[Run]


def run_names(keys: list[str], combos: list[tuple[Any, ...]]) -> list[str]:
    """A directory name per combination: `<key>-<value>` joined by `_`, e.g.
    `replay.structure-none_der.enabled-true_seed-0`."""
    names = ["_".join(f"{_slug(k)}-{_slug(_text(v))}" for k, v in zip(keys, c, strict=True)) for c in combos]
    if len(set(names)) != len(names):  # values that differ only in characters a directory name drops
        names = [f"{n}_{i:04d}" for i, n in enumerate(names)]
    return names


def load_grid(path: str | Path, out: str | None = None, check: bool = True) -> Grid:
    """The grid file as runs; GridError naming the field (or the run and the config key) otherwise.
    With `check`, every run's config is resolved now, so a bad key or value stops the grid before any run
    starts."""
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except OSError as e:
        raise GridError(f"{path}: cannot read: {e.strerror or e}") from None
    except yaml.YAMLError as e:
        raise GridError(f"{path}: not YAML: {e}") from None
    if not isinstance(raw, dict):
        raise GridError(f"{path}: expected a mapping with base and grid, got {type(raw).__name__}")
    try:
        g = GridFile.model_validate(raw)
    except ValidationError as e:
        err = e.errors()[0]
        loc = ".".join(str(x) for x in err["loc"]) or "grid file"
        raise GridError(f"{path}: {loc}: {err['msg']}") from None
    base = Path(g.base)
    if not base.is_file() and (path.parent / g.base).is_file():
        base = path.parent / g.base
    if not base.is_file():
        raise GridError(f"{path}: base: {g.base} not found (relative to here or to the grid file)")
    base = Path(os.path.normpath(base))
    keys = list(g.grid[0])
    combos, seen = [], set()
    for block in g.grid:  # the union of the blocks' combinations, each once, in the order listed
        for combo in itertools.product(*(block[k] for k in keys)):
            if (text := tuple(_text(x) for x in combo)) not in seen:
                seen.add(text)
                combos.append(combo)
    if len(combos) > MAX_RUNS:
        raise GridError(f"{path}: grid: {len(combos)} runs, more than {MAX_RUNS}")
    reserved = {"out_dir", "run_id"} & {*keys, *(s.split("=", 1)[0].strip() for s in g.set)}
    if reserved:
        raise GridError(f"{path}: {sorted(reserved)[0]} is set by der experiment for each run; leave it out")
    runs = []
    for name, combo in zip(run_names(keys, combos), combos, strict=True):
        params = dict(zip(keys, combo, strict=True))
        overrides = [*g.set, *(f"{k}={_text(v)}" for k, v in params.items())]
        if check:
            try:
                load_config(str(base), overrides, warn=lambda _: None)
            except ConfigError as e:
                raise GridError(f"{path}: run {name}: {e}") from None
        runs.append(Run(name=name, params=params, overrides=overrides))
    out_dir = Path(out or g.out or Path("runs") / "experiments" / path.stem)
    return Grid(path=str(path), base=base, out=out_dir, common=list(g.set), keys=keys, runs=runs)


def run_state(run_dir: Path) -> str:
    """`done` (its summary names a stop rule), `resumable` (a learner checkpoint, no final summary),
    `started` (a directory with neither) or `absent`."""
    if not run_dir.exists():
        return "absent"
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        summary = None
    if isinstance(summary, dict) and summary.get("reason") not in (None, "stopped"):
        return "done"
    ckpt = run_dir / "checkpoints"
    if (run_dir / "config.yaml").is_file() and (
        (ckpt / "latest.pt").is_file() or (ckpt / "final.pt").is_file() or any(ckpt.glob("iter_*.pt"))
    ):
        return "resumable"
    return "started"


def run_result(run_dir: Path) -> dict[str, Any]:
    """What the index keeps of a finished run: its summary's stop reason and headline numbers."""
    try:
        s = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(s, dict):
        return {}
    keep = ("reason", "env_steps", "iterations", "learner_updates", "final_success_rate", "best_success_rate",
            "time_s", "replay_ratio")  # fmt: skip
    out = {k: s[k] for k in keep if k in s}
    try:
        source = json.loads((run_dir / REUSED).read_text()).get("from")
    except (OSError, ValueError, AttributeError):
        source = None
    return out | ({"reused_from": source} if isinstance(source, str) else {})


def _flat(data: Any, prefix: str = "") -> dict[str, Any]:
    """A nested mapping as dotted keys (`bus.hub`); other values as they are."""
    if not isinstance(data, dict):
        return {prefix: data}
    out: dict[str, Any] = {}
    for k, v in data.items():
        out |= _flat(v, f"{prefix}.{k}" if prefix else str(k))
    return out


def _below(value: Any, limit: Any) -> bool:
    """`value` is a number under `limit` (None: no limit)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return False
    return limit is None or (isinstance(limit, (int, float)) and value < limit)


def config_differences(new: dict[str, Any], old: dict[str, Any], old_summary: dict[str, Any]
                       ) -> tuple[list[str], list[str]]:  # fmt: skip
    """(keys whose difference makes the old run a different one, keys that differ and change nothing: stop
    limits that bound the old run under neither value: it stopped below the new one, and below the old one
    or at its success target), comparing two configs as `model_dump` gives them;
    the run identity keys are left out."""
    a, b, missing = _flat(new), _flat(old), object()
    differ = sorted(
        k for k in a.keys() | b.keys() if k not in IDENTITY_KEYS and a.get(k, missing) != b.get(k, missing)
    )
    # The success rule is checked before every limit, so a run that stopped at its target was not stopped
    # by any limit, even one its last iteration also met.
    at_target = str(old_summary.get("reason", "")).split(" ", 1)[0] == SUCCESS_STOP
    harmless = [
        k for k in differ
        if k in STOP_LIMITS and k in a and k in b
        and _below(reached := old_summary.get(STOP_LIMITS[k]), a[k])
        and (at_target or _below(reached, b[k]))
    ]  # fmt: skip
    return [k for k in differ if k not in harmless], harmless


def reusable_run(config: dict[str, Any], sources: list[Path]) -> tuple[Path, list[str]] | None:
    """The first done run in the `sources` results directories whose config equals `config` (a run's
    resolved config as `model_dump(mode="json")` gives it) up to config_differences' harmless keys, with
    those keys; None when there is none. Unreadable run directories are passed over."""
    for source in sources:
        if not source.is_dir():
            continue
        for run_dir in sorted(p for p in source.iterdir() if p.is_dir()):
            if run_state(run_dir) != "done":
                continue
            try:
                old = yaml.safe_load((run_dir / "config.yaml").read_text())
                summary = json.loads((run_dir / "summary.json").read_text())
            except (OSError, ValueError, yaml.YAMLError):
                continue
            if not isinstance(old, dict) or not isinstance(summary, dict):
                continue
            blocking, harmless = config_differences(config, old, summary)
            if not blocking:
                return run_dir, harmless
    return None


def reuse_run(source: Path, dest: Path, harmless: list[str]) -> None:
    """Copy the done run `source` (and its log beside it) to `dest`, marked with `reused.json`."""
    tmp = dest.with_name(dest.name + ".copying")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(source, tmp, symlinks=True)
    (tmp / REUSED).write_text(json.dumps({"from": str(source), "differs_harmlessly": harmless}) + "\n")
    tmp.rename(dest)  # a copy cut short is never taken for a done run
    log = source.with_name(source.name + ".log")
    if log.is_file():
        shutil.copyfile(log, dest.with_name(dest.name + ".log"))


def read_index(out: Path) -> dict[str, Any] | None:
    """The results directory's index, or None when it has none; GridError when it is unreadable."""
    path = out / INDEX
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise GridError(f"{path}: not a readable index ({e}); move it away to start afresh") from None
    if not isinstance(data, dict) or not isinstance(data.get("runs"), list):
        raise GridError(f"{path}: expected an object with a runs list")
    return data


def write_index(out: Path, grid: Grid, status: dict[str, dict[str, Any]]) -> Path:
    """index.json: the grid and each run's values, status and result (atomic: written, then renamed)."""
    out.mkdir(parents=True, exist_ok=True)
    data = {
        "grid": grid.path,
        "base": str(grid.base),
        "set": grid.common,
        "keys": grid.keys,
        "runs": [
            {
                "name": r.name,
                "run_dir": r.name,
                "params": r.params,
                "overrides": r.overrides,
                **status.get(r.name, {"status": "pending"}),
            }  # fmt: skip
            for r in grid.runs
        ],
    }
    tmp = out / (INDEX + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=str) + "\n")
    tmp.replace(out / INDEX)
    return out / INDEX
