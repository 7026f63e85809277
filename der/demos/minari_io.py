"""der-demo files <-> Minari datasets (Farama's standard for offline-RL data, https://minari.farama.org).

Export: demos of one env (the same task and env kwargs) become one dataset: per episode the
observations [T+1, D], actions [T, A], rewards, terminations, truncations and the reset seed, and for
the dataset the env spec (id and kwargs). The fields only der has (source, device, success, the
success rule, created, notes) ride along in each episode's metadata as ``der_meta`` (JSON), so
import(export(x)) == x.

Import: any Minari dataset with 1-D Box spaces. The env comes from the dataset's env spec (or
``task``), success from ``der_meta`` when present, else by a success rule (default auto: the last
``infos["is_success"]`` when the dataset has it, else terminated). Only successful episodes are kept
unless asked otherwise: they become human demos.

Minari is optional (``pip install 'der[minari]'``); datasets live under ``root`` or, as in Minari,
``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import json
import os
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from shared.demos.files import Demo, DemoError

# Minari's storage formats and the package each needs.
STORAGE_BACKENDS = {"hdf5": "h5py", "arrow": "pyarrow"}
INSTALL_HINT = "Minari is not installed: pip install 'der[minari]' (or pip install 'minari[hdf5]')"


class MinariError(ValueError):
    """A dataset that cannot be written or read as der demos; the message says why."""


def _minari() -> Any:
    try:
        import minari
    except ImportError:
        raise MinariError(INSTALL_HINT) from None
    return minari


@contextlib.contextmanager
def datasets_root(root: str | Path | None) -> Iterator[None]:
    """Minari reads its root from MINARI_DATASETS_PATH at each call: point it at `root` meanwhile."""
    if root is None:
        yield
        return
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(root).resolve())
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _env_spec(task: str, env_kwargs: dict[str, Any]) -> Any:
    import gymnasium as gym

    spec = gym.spec(task)
    return dataclasses.replace(spec, kwargs={**spec.kwargs, **env_kwargs})


def export_demos(demos: list[Demo], dataset_id: str, root: str | Path | None = None,
                 data_format: str = "hdf5", description: str | None = None) -> Path:  # fmt: skip
    """Write `demos` (one env) as the Minari dataset `dataset_id`; returns its directory."""
    if not demos:
        raise MinariError("no demos to export")
    envs = {(d.task, json.dumps(d.env_kwargs, sort_keys=True)) for d in demos}
    if len(envs) > 1:
        raise MinariError(
            f"a Minari dataset holds one env; these demos come from {len(envs)}: {sorted(envs)}"
        )
    minari = _minari()
    from minari.data_collector.episode_buffer import EpisodeBuffer

    backend = STORAGE_BACKENDS.get(data_format)
    if backend is None:
        raise MinariError(f"data format {data_format!r}: expected one of {sorted(STORAGE_BACKENDS)}")
    if importlib.util.find_spec(backend) is None:  # checked first: Minari would leave an empty dataset behind
        raise MinariError(f"the {data_format} format needs {backend}: pip install 'minari[{data_format}]'")
    task, env_kwargs = demos[0].task, demos[0].env_kwargs
    buffers = []
    for i, d in enumerate(demos):
        ends = np.zeros(d.steps, dtype=bool)
        term, trunc = ends.copy(), ends.copy()
        term[-1], trunc[-1] = d.terminated, d.truncated
        buffers.append(
            EpisodeBuffer(
                id=i,
                seed=d.seed,
                observations=d.obs,
                actions=d.action,
                rewards=d.reward,
                terminations=term,
                truncations=trunc,
                infos={},
            )  # fmt: skip
        )
    sources = sorted({d.source for d in demos})
    with datasets_root(root), warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # Minari warns about every metadata field left out
        try:
            dataset = minari.create_dataset_from_buffers(
                dataset_id, buffers, env=_env_spec(task, env_kwargs), data_format=data_format,
                algorithm_name=f"der demos ({', '.join(sources)})",
                description=description or f"{len(demos)} der demos of {task} {env_kwargs}",
            )  # fmt: skip
        except ValueError as e:  # an existing dataset, a malformed id
            raise MinariError(f"dataset {dataset_id!r}: {e}") from None
        dataset.storage.update_episode_metadata(
            [{"der_meta": json.dumps(d.meta())} for d in demos], episode_indices=range(len(demos))
        )
        return Path(dataset.storage.data_path).parent


def _open(ref: str, root: str | Path | None) -> Any:
    """A dataset by id (under the root) or by its directory (the one holding data/, or data/ itself)."""
    minari = _minari()
    path = Path(ref)
    for data in (path / "data", path):
        if (data / "metadata.json").is_file():
            try:
                return minari.MinariDataset(str(data))
            except ImportError as e:
                raise MinariError(f"dataset {ref!r}: {e}") from None
    with datasets_root(root):
        try:
            return minari.load_dataset(ref)
        except ImportError as e:  # a dataset in a format whose package is missing
            raise MinariError(f"dataset {ref!r}: {e}") from None
        except FileNotFoundError as e:
            raise MinariError(f"no Minari dataset {ref!r}: {e}") from None
        except ValueError as e:
            raise MinariError(f"dataset {ref!r}: {e}") from None


def _registered_defaults(task: str) -> dict[str, Any]:
    import gymnasium as gym

    return dict(gym.spec(task).kwargs) if task in gym.envs.registry else {}


def import_dataset(ref: str, root: str | Path | None = None, task: str | None = None,
                   rule: Any = None, keep_failures: bool = False) -> tuple[list[Demo], int]:  # fmt: skip
    """The episodes of a Minari dataset as Demos (successful ones unless keep_failures), and how many
    were left out. `rule` (a SuccessRule) decides success where the dataset has no der_meta."""
    from gymnasium import spaces

    from shared.envs.success import SuccessRule

    dataset = _open(ref, root)
    for what, space in (("observation", dataset.observation_space), ("action", dataset.action_space)):
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            raise MinariError(f"dataset {ref!r} has {what} space {space}; der needs 1-D Box spaces")
    spec = dataset.env_spec
    if task is None and spec is None:
        raise MinariError(f"dataset {ref!r} names no env (no env spec); pass the env's id (--task)")
    env_id = task or spec.id
    defaults = _registered_defaults(env_id)
    spec_kwargs = {k: v for k, v in (spec.kwargs if spec else {}).items() if defaults.get(k, object()) != v}
    rule = rule if rule is not None else SuccessRule("auto")
    ids = [int(i) for i in dataset.episode_indices]
    metas = list(dataset.storage.get_episode_metadata(ids))
    kept: list[Demo] = []
    for meta, episode in zip(metas, dataset.iterate_episodes(ids), strict=True):
        where = f"{ref} episode {episode.id}"
        try:
            demo = _demo(episode, meta, env_id, spec_kwargs, rule, dataset.id, where)
        except DemoError as e:
            raise MinariError(str(e)) from None
        if demo.success or keep_failures:
            kept.append(demo)
    return kept, len(ids) - len(kept)


def _demo(episode: Any, meta: dict[str, Any], env_id: str, env_kwargs: dict[str, Any], rule: Any,
          dataset_id: str, where: str) -> Demo:  # fmt: skip
    obs = np.asarray(episode.observations, dtype=np.float32)
    action = np.asarray(episode.actions, dtype=np.float32)
    reward = np.asarray(episode.rewards, dtype=np.float32)
    if action.ndim == 1:
        action = action[:, None]
    term = np.asarray(episode.terminations, dtype=bool)
    trunc = np.asarray(episode.truncations, dtype=bool)
    terminated = bool(term[-1]) if len(term) else False
    truncated = bool(trunc[-1]) and not terminated if len(trunc) else False
    arrays = {
        "obs": obs,
        "action": action,
        "reward": reward,
        "terminated": terminated,
        "truncated": truncated,
    }
    if "der_meta" in meta:  # exported by der: every field comes back as it was
        try:
            m = json.loads(str(meta["der_meta"]))
        except ValueError as e:
            raise DemoError(where, "der_meta", f"not JSON ({e})") from None
        fields = (
            "task",
            "env_kwargs",
            "source",
            "device",
            "seed",
            "success",
            "created",
            "notes",
            "success_rule",
        )
        if not isinstance(m, dict) or any(k not in m for k in fields):
            raise DemoError(where, "der_meta", f"expected the der-demo meta fields {list(fields)}")
        return Demo(**arrays, **{k: m[k] for k in fields})
    rule.reset()
    success_flags = episode.infos.get("is_success") if isinstance(episode.infos, dict) else None
    for t in range(len(reward)):
        info = {"is_success": bool(success_flags[t])} if success_flags is not None else None
        rule.update(float(reward[t]), bool(term[t]), bool(trunc[t]), info)
    seed = meta.get("seed")
    notes = (
        ""
        if seed is not None
        else f"Minari episode {episode.id} has no reset seed; replay cannot reproduce it"
    )
    return Demo(
        **arrays, task=env_id, env_kwargs=dict(env_kwargs), source="minari", device=f"minari:{dataset_id}",
        seed=int(seed) if seed is not None else 0, success=rule.success(), notes=notes,
        success_rule={"mode": rule.mode, "return_threshold": rule.return_threshold},
    )  # fmt: skip
