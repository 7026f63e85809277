"""Demo file format (shared/demos/files.py), scripted generation, the shipped demos and `der demo ...`."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from der.cli import main
from der.demos.replay import ReplayResult, Tolerance, drift, quaternion_angle, replay
from shared.demos.files import Demo, DemoError, load, load_dir, save, summary
from shared.envs.demonstrators import generate
from tests.support.paths import REPO as ROOT

pytestmark = pytest.mark.unit

SHIPPED = sorted((ROOT / "demos").glob("*/*.npz"))


def _demo(**kw) -> Demo:
    t = 5
    base = {
        "obs": np.zeros((t + 1, 13), np.float32),
        "action": np.zeros((t, 6), np.float32),
        "reward": np.full(t, -0.1, np.float32),
        "task": "der/PegInHole-v0",
        "env_kwargs": {"preset": "fast"},
        "source": "scripted",
        "device": "script",
        "seed": 3,
        "success": True,
        "terminated": True,
        "truncated": False,
    }
    base.update(kw)
    return Demo(**base)


def _rewrite(path: Path, **entries) -> None:
    """Rewrite a demo archive with some entries replaced (None drops the entry)."""
    with np.load(path, allow_pickle=False) as a:
        data = {k: a[k] for k in a.files}
    for k, v in entries.items():
        if v is None:
            data.pop(k, None)
        else:
            data[k] = v
    np.savez(path, **data)


def test_round_trip_keeps_arrays_and_metadata(tmp_path):
    d = _demo(notes="hello")
    path = save(d, tmp_path / "one")  # .npz is appended
    assert path.name == "one.npz"
    back = load(path)
    for k in ("obs", "action", "reward"):
        assert np.array_equal(getattr(back, k), getattr(d, k)) and getattr(back, k).dtype == np.float32
    assert back.meta() == d.meta()
    assert back.steps == 5 and back.episode_return == pytest.approx(-0.5)
    ep = back.episode()
    assert ep["terminated"] is True and ep["obs"].shape == (6, 13)


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"obs": np.zeros((5, 13), np.float32)}, "obs"),  # T rows instead of T + 1
        ({"action": np.zeros((5, 6), np.float64)}, "action"),  # float64
        ({"reward": np.array([0, 0, np.nan, 0, 0], np.float32)}, "reward"),
        (
            {
                "reward": np.zeros((0,), np.float32),
                "obs": np.zeros((1, 13), np.float32),
                "action": np.zeros((0, 6), np.float32),
            },
            "reward",
        ),  # fmt: skip
        ({"source": "dream"}, "source"),
        ({"seed": 1.5}, "seed"),
        ({"success": "yes"}, "success"),
        ({"terminated": True, "truncated": True}, "terminated/truncated"),
        ({"env_kwargs": ["fast"]}, "env_kwargs"),
    ],
)
def test_bad_episodes_are_refused_naming_the_field(kw, field):
    with pytest.raises(DemoError) as e:
        _demo(**kw)
    assert e.value.field == field


def test_bad_files_are_refused_naming_file_and_field(tmp_path):
    good = save(_demo(), tmp_path / "good.npz")
    cases = {
        "missing": ({"reward": None}, "file"),
        "version": ({"meta": np.array(json.dumps({**_demo().meta(), "version": 99}))}, "meta.version"),
        "format": ({"meta": np.array(json.dumps({**_demo().meta(), "format": "other"}))}, "meta.format"),
        "nojson": ({"meta": np.array("{not json")}, "meta"),
        "fields": ({"meta": np.array(json.dumps({"format": "der-demo", "version": 1}))}, "meta"),
        "shape": ({"action": np.zeros((4, 6), np.float32)}, "action"),
    }
    for name, (entries, field) in cases.items():
        path = tmp_path / f"{name}.npz"
        path.write_bytes(good.read_bytes())
        _rewrite(path, **entries)
        with pytest.raises(DemoError) as e:
            load(path)
        assert e.value.field == field, name
        assert str(path) in str(e.value)
    # Not an archive at all, a truncated archive, a missing file.
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"\x00garbage" * 10)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[:100])
    for path in (junk, cut, tmp_path / "absent.npz"):
        with pytest.raises(DemoError) as e:
            load(path)
        assert e.value.field == "file"
    assert zipfile.is_zipfile(good)


def test_load_dir_orders_counts_and_complains(tmp_path):
    for i in (2, 0, 1):
        save(_demo(seed=i), tmp_path / f"d-{i}.npz")
    assert [d.seed for d in load_dir(tmp_path)] == [0, 1, 2]
    assert [d.seed for d in load_dir(tmp_path, 2)] == [0, 1]
    with pytest.raises(DemoError, match="3 demos, 4 requested"):
        load_dir(tmp_path, 4)
    with pytest.raises(DemoError, match="not found"):
        load_dir(tmp_path / "nope")


def test_generate_is_deterministic_and_successful():
    a = generate("peg-in-hole", 2, seed=5)
    b = generate("peg-in-hole", 2, seed=5)
    assert all(d.success and d.terminated for d in a)
    assert [d.seed for d in a] == [d.seed for d in b]
    assert all(
        np.array_equal(x.obs, y.obs) and np.array_equal(x.action, y.action) for x, y in zip(a, b, strict=True)
    )
    assert a[0].task == "der/PegInHole-v0" and a[0].source == "scripted"


def test_six_shipped_demos_per_task_and_preset_all_replay_to_success():
    """Same outcome and a pose within 1e-6 m / 1e-6 rad on any CPU: floats from physics differ in the
    last bits between an Intel and an AMD machine (9.1e-13 m seen, issue 6), so no exact comparison."""
    by_group: dict[tuple[str, str], int] = {}
    for path in SHIPPED:
        d = load(path)
        assert d.success and d.terminated, path
        group = (d.task, d.env_kwargs.get("preset", ""))
        by_group[group] = by_group.get(group, 0) + 1
        r = replay(d)
        assert r.success and r.steps == d.steps and r.ended == "terminated", (path, r)
        assert r.problems(Tolerance(position_m=1e-6, orientation_rad=1e-6)) == [], (path, r)
    assert by_group == {
        ("der/PegInHole-v0", "fast"): 6,
        ("der/PegInHole-v0", "paper"): 6,
        ("der/LapJoint-v0", "fast"): 6,
        ("der/LapJoint-v0", "paper"): 6,
    }


@pytest.mark.parametrize("name", ["peg-in-hole/peg-in-hole-paper-00.npz", "lap-joint/lap-joint-fast-00.npz"])
def test_replay_is_bit_identical_within_one_process(name):
    """Within one machine and process, re-execution is deterministic to the last bit."""
    d = load(ROOT / "demos" / name)
    first, second = replay(d), replay(d)
    assert first.obs.shape == (d.steps + 1, 13)
    assert np.array_equal(first.obs, second.obs)


def test_quaternion_angle_against_acos_reference():
    rng = np.random.default_rng(0)
    q1 = rng.normal(size=(200, 4))
    q1 /= np.linalg.norm(q1, axis=1, keepdims=True)
    q2 = rng.normal(size=(200, 4))
    q2 /= np.linalg.norm(q2, axis=1, keepdims=True)
    naive = 2.0 * np.arccos(np.clip(np.abs(np.sum(q1 * q2, axis=1)), 0.0, 1.0))
    np.testing.assert_allclose(quaternion_angle(q1, q2), naive, atol=1e-9)
    np.testing.assert_allclose(quaternion_angle(q1, -q1), 0.0, atol=1e-12)  # q and -q: one rotation
    assert np.all(quaternion_angle(q1, q1) == 0.0)


def test_replay_problems_judge_outcome_and_drift():
    rec = np.zeros((4, 13), np.float32)
    rec[:, 6] = 1.0  # identity quaternion
    moved = rec.copy()
    moved[2, 0] += 5e-7  # 0.5 um
    half_deg = np.radians(0.5)
    moved[3, 5], moved[3, 6] = np.sin(half_deg / 2), np.cos(half_deg / 2)
    pos, ang, _ = drift(rec, moved)
    assert pos == pytest.approx(5e-7, rel=1e-3) and ang == pytest.approx(half_deg, rel=1e-3)
    generic = drift(rec[:, :3], moved[:, :3])
    assert generic[:2] == (None, None) and generic[2] == pytest.approx(5e-7, rel=1e-3)
    d = _demo(obs=rec[:4], action=np.zeros((3, 6), np.float32), reward=np.zeros(3, np.float32))
    r = ReplayResult(
        success=True, steps=3, ended="terminated", recorded_success=d.success, recorded_steps=d.steps,
        recorded_ended="terminated", position_drift_m=pos, orientation_drift_rad=ang, obs_drift=0.0,
        obs=moved,
    )  # fmt: skip
    problems = r.problems(Tolerance(position_m=1e-6, orientation_rad=1e-6))
    assert problems == [f"orientation drift {ang:.3g} rad > 1e-06 rad"]
    assert r.problems(Tolerance(position_m=1e-6, orientation_rad=0.01)) == []
    assert "position drift" in r.problems(Tolerance(position_m=1e-7, orientation_rad=0.01))[0]
    r.success, r.steps = False, 2
    assert len(r.problems(Tolerance(1.0, 1.0))) == 2


def test_summary_reports_forces():
    obs = np.zeros((4, 13), np.float32)
    obs[2, 9] = 30.0
    s = summary(_demo(obs=obs, action=np.zeros((3, 6), np.float32), reward=np.zeros(3, np.float32)))
    assert s["max_force_N"] == 30.0 and s["steps_in_contact"] == 1 and s["ended"] == "terminated"


def test_cli_generate_inspect_replay(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "demos"
    assert main(["demo", "generate", "--task", "lap-joint", "--count", "2", "--out", str(out)]) == 0
    files = sorted(out.glob("*.npz"))
    assert [f.name for f in files] == ["lap-joint-fast-00.npz", "lap-joint-fast-01.npz"]
    assert main(["demo", "inspect", str(files[0])]) == 0
    text = capsys.readouterr().out
    assert "der/LapJoint-v0" in text and "max_force_N" in text
    png = tmp_path / "lap-joint-fast-00.png"
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    assert main(["demo", "replay", *map(str, files)]) == 0
    out = capsys.readouterr().out
    assert out.count("reproduced (success, terminated after") == 2 and "pose drift 0 m, 0 rad" in out
    # A demo whose actions no longer solve the task: replay says so and exits 1.
    d = load(files[0])
    bad = save(_demo(task=d.task, env_kwargs=d.env_kwargs, seed=d.seed, obs=d.obs[:4], action=d.action[:3],
                     reward=d.reward[:3], success=True), tmp_path / "short.npz")  # fmt: skip
    assert main(["demo", "replay", str(bad)]) == 1
    assert "DIFFERS (success False, recorded True; cut after 3 steps" in capsys.readouterr().out
    (tmp_path / "broken.npz").write_bytes(b"nope")
    assert main(["demo", "inspect", str(tmp_path / "broken.npz")]) == 2


def test_policy_references_load_functions_classes_and_files(tmp_path, monkeypatch):
    from der.demos.policy_ref import PolicyRefError, load_policy

    (tmp_path / "ctrl_mod.py").write_text(
        "import numpy as np\n"
        "def zero(obs):\n    return np.zeros(1)\n"
        "class Counter:\n    def __init__(self):\n        self.n = 0\n"
        "    def __call__(self, obs):\n        self.n += 1\n        return np.ones(1)\n"
        "NOT_CALLABLE = 3\n"
    )
    monkeypatch.chdir(tmp_path)
    assert load_policy("ctrl_mod:zero")(None).tolist() == [0.0]
    assert load_policy("ctrl_mod:Counter")(None).tolist() == [1.0]  # a class is instantiated once
    assert load_policy(f"{tmp_path / 'ctrl_mod.py'}:zero")(None).tolist() == [0.0]
    for ref, match in (("ctrl_mod", "MODULE:FUNCTION"), ("ctrl_mod:nope", "no attribute 'nope'"),
                       ("ctrl_mod:NOT_CALLABLE", "not a callable"), ("no_such_mod:f", "cannot import"),
                       ("missing.py:f", "not found")):  # fmt: skip
        with pytest.raises(PolicyRefError, match=match):
            load_policy(ref)


def test_record_checks_and_clips_the_policys_actions():
    import gymnasium as gym

    from shared.envs.demonstrators import record
    from shared.envs.success import SuccessRule

    env = gym.make("Pendulum-v1")
    try:
        d = record(env, lambda obs: np.array([5.0]), 0, "Pendulum-v1", {}, source="policy", device="t",
                   rule=SuccessRule("return_threshold", -1e9))  # fmt: skip
        assert (
            d.steps == 200 and d.truncated and d.success and np.all(d.action == 2.0)
        )  # clipped to the bound
        assert d.success_rule == {"mode": "return_threshold", "return_threshold": -1e9}
        with pytest.raises(ValueError, match="shape"):
            record(env, lambda obs: np.zeros(2), 0, "Pendulum-v1", {})
        with pytest.raises(ValueError, match="non-finite"):
            record(env, lambda obs: np.array([np.nan]), 0, "Pendulum-v1", {})
    finally:
        env.close()
