"""der-demo <-> Minari (der/demos/minari_io.py): a round trip keeps everything; datasets made with Minari's
own tools import by a success rule; wrong inputs are refused with the reason."""

from __future__ import annotations

import json

import numpy as np
import pytest

from der.demos.minari_io import MinariError, export_demos, import_dataset
from shared.demos.files import Demo, load, save
from shared.envs.success import SuccessRule

pytestmark = pytest.mark.unit


def _pendulum_demo(seed: int, steps: int = 6, **kw) -> Demo:
    rng = np.random.default_rng(seed)
    base = dict(
        obs=rng.normal(size=(steps + 1, 3)).astype(np.float32),
        action=rng.uniform(-2, 2, size=(steps, 1)).astype(np.float32),
        reward=rng.normal(size=steps).astype(np.float32),
        task="Pendulum-v1", env_kwargs={"g": 9.81}, source="policy", device="policy:ctrl:pendulum",
        seed=seed, success=True, terminated=False, truncated=True, notes=f"n{seed}",
        success_rule={"mode": "return_threshold", "return_threshold": -200.0},
    )  # fmt: skip
    base.update(kw)
    return Demo(**base)


def test_export_then_import_gives_the_same_demos(tmp_path):
    demos = [_pendulum_demo(s) for s in range(3)]
    demos[2] = _pendulum_demo(2, steps=4, terminated=True, truncated=False)
    path = export_demos(demos, "der/pendulum/test-v0", root=tmp_path)
    assert (path / "data" / "metadata.json").is_file()
    back, left_out = import_dataset("der/pendulum/test-v0", root=tmp_path)
    assert left_out == 0 and len(back) == 3
    for a, b in zip(demos, back, strict=True):
        for k in ("obs", "action", "reward"):
            assert np.array_equal(getattr(a, k), getattr(b, k)) and getattr(b, k).dtype == np.float32, k
        assert a.meta() == b.meta()
    # Through files too: import(export(x)) == x byte for byte in every array and field.
    save(back[0], tmp_path / "x.npz")
    assert load(tmp_path / "x.npz").meta() == demos[0].meta()


def test_a_dataset_made_with_minaris_own_tools_imports_by_the_success_rule(tmp_path, monkeypatch):
    import gymnasium as gym
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    buffers = []
    for i, total in enumerate((-150.0, -900.0)):  # one good episode, one bad
        steps = 5
        buffers.append(EpisodeBuffer(
            id=i, seed=10 + i, observations=np.zeros((steps + 1, 3), np.float32),
            actions=np.full((steps, 1), 0.5, np.float32), rewards=np.full(steps, total / steps),
            terminations=np.zeros(steps, bool), truncations=np.r_[np.zeros(steps - 1, bool), True],
            infos={},
        ))  # fmt: skip
    with pytest.warns(UserWarning):
        minari.create_dataset_from_buffers("pendulum/foreign-v0", buffers, env=gym.spec("Pendulum-v1"))
    rule = SuccessRule("return_threshold", -200.0)
    demos, left_out = import_dataset("pendulum/foreign-v0", rule=rule)
    assert left_out == 1 and len(demos) == 1
    d = demos[0]
    assert d.task == "Pendulum-v1" and d.env_kwargs == {} and d.seed == 10 and d.truncated
    assert d.source == "minari" and d.device == "minari:pendulum/foreign-v0"
    assert d.success_rule == {"mode": "return_threshold", "return_threshold": -200.0}
    assert d.episode_return == pytest.approx(-150.0)
    every, _ = import_dataset("pendulum/foreign-v0", rule=rule, keep_failures=True)
    assert [x.success for x in every] == [True, False]
    # By directory as well as by id.
    assert len(import_dataset(str(tmp_path / "pendulum" / "foreign-v0"), rule=rule)[0]) == 1


def test_refusals_say_why(tmp_path):
    with pytest.raises(MinariError, match="one env"):
        export_demos([_pendulum_demo(0), _pendulum_demo(1, env_kwargs={})], "der/mixed-v0", root=tmp_path)
    export_demos([_pendulum_demo(0)], "der/once-v0", root=tmp_path)
    with pytest.raises(MinariError, match="already exists"):
        export_demos([_pendulum_demo(0)], "der/once-v0", root=tmp_path)
    with pytest.raises(MinariError, match="no Minari dataset 'der/absent-v0'"):
        import_dataset("der/absent-v0", root=tmp_path)
    with pytest.raises(MinariError, match="no demos"):
        export_demos([], "der/empty-v0", root=tmp_path)
    # A corrupt der_meta names the episode and the field.
    import minari

    data = tmp_path / "der" / "once-v0" / "data"
    loaded = minari.MinariDataset(str(data))
    loaded.storage.update_episode_metadata([{"der_meta": json.dumps({"task": "x"})}], episode_indices=[0])
    with pytest.raises(MinariError, match="episode 0: der_meta"):
        import_dataset(str(data.parent))


def test_a_storage_format_without_its_package_is_refused_before_anything_is_written(tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "pyarrow" else real(name, *a)
    )
    with pytest.raises(MinariError, match="needs pyarrow"):
        export_demos([_pendulum_demo(0)], "der/arrow-v0", root=tmp_path, data_format="arrow")
    assert not (tmp_path / "der" / "arrow-v0").exists()
    with pytest.raises(MinariError, match="data format 'csv'"):
        export_demos([_pendulum_demo(0)], "der/csv-v0", root=tmp_path, data_format="csv")
