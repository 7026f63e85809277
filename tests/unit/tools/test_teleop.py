"""Teleoperation recorder: key mapping, pygame keyboard input on SDL's dummy (virtual) display, recording."""

from __future__ import annotations

import json

import numpy as np
import pytest

from der.cli import main
from der.demos.replay import replay
from der.demos.teleop import PygameTeleop, ScriptedSource, TeleopQuit, keys_to_action, record
from shared.demos.files import load
from shared.envs.lap_joint import LapJointEnv

pytestmark = pytest.mark.unit

NOMINAL = {"ground_xy_range": 0.0, "ground_yaw_range": (0.0, 0.0)}


def test_keys_map_to_axes_and_shift_is_fine():
    assert keys_to_action({"w", "a", "r"}).tolist() == [1, 1, 1, 0, 0, 0]
    assert keys_to_action({"s", "d", "f", "q", "i", "j"}).tolist() == [-1, -1, -1, 1, 1, 1]
    assert keys_to_action({"w", "s"}).tolist() == [0] * 6  # opposite keys cancel
    assert keys_to_action({"f"}, fine=True)[2] == pytest.approx(-0.25)
    assert keys_to_action({"x", "space"}).tolist() == [0] * 6


def test_scripted_input_records_a_successful_teleop_demo(tmp_path):
    env = LapJointEnv(**NOMINAL)
    try:
        demo = record(env, ScriptedSource([["f"]] * 300), seed=4, task="lap-joint", env_kwargs=NOMINAL, fps=0)
    finally:
        env.close()
    assert demo is not None and demo.success and demo.source == "teleop" and demo.device == "scripted-input"
    assert np.all(demo.action[:, 2] == -1.0) and demo.steps < 300
    # Discard and quit.
    env = LapJointEnv(**NOMINAL)
    try:
        assert record(env, ScriptedSource([["f"], "discard"]), 0, "lap-joint", NOMINAL, fps=0) is None
        with pytest.raises(TeleopQuit):
            record(env, ScriptedSource([["f"], "quit"]), 0, "lap-joint", NOMINAL, fps=0)
    finally:
        env.close()


def test_pygame_keyboard_on_a_virtual_display(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setenv("SDL_AUDIODRIVER", "dummy")
    import pygame

    tele = PygameTeleop((160, 120), prefer="keyboard")
    try:
        assert tele.device == "keyboard"
        post = pygame.event.post
        post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_f))
        post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_w))
        assert tele.poll().action.tolist() == [1, 0, -1, 0, 0, 0]
        assert tele.poll().action.tolist() == [1, 0, -1, 0, 0, 0]  # held keys stay held
        post(pygame.event.Event(pygame.KEYUP, key=pygame.K_w))
        post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_LSHIFT))
        assert tele.poll().action.tolist() == [0, 0, -0.25, 0, 0, 0]
        post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_BACKSPACE))
        assert tele.poll().discard
        post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_ESCAPE))
        assert tele.poll().quit
        tele.show(np.zeros((60, 80, 3), np.uint8), "step 1\nline 2")  # draws on the virtual display
        # A whole episode driven through pygame's event queue: F held from the start.
        post(pygame.event.Event(pygame.KEYUP, key=pygame.K_LSHIFT))
        env = LapJointEnv(render_mode="rgb_array", render_size=(64, 48), **NOMINAL)
        try:
            demo = record(env, tele, seed=1, task="lap-joint", env_kwargs=NOMINAL, fps=0, render_every=20)
        finally:
            env.close()
        assert demo is not None and demo.success and demo.device == "keyboard"
    finally:
        tele.close()


def test_gamepad_requested_without_one_is_a_clear_error(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    with pytest.raises(RuntimeError, match="no gamepad found"):
        PygameTeleop((64, 48), prefer="gamepad")


def test_cli_record_with_a_scripted_input(tmp_path, capsys):
    script = tmp_path / "keys.json"
    script.write_text(json.dumps([["f"]] * 300))
    out = tmp_path / "demos"
    nominal = ["--env", "ground_xy_range=0", "--env", "ground_yaw_range=[0, 0]"]
    args = ["demo", "record", "--task", "lap-joint", "--input-script", str(script), "--out", str(out),
            "--fps", "0", "--size", "128x96", *nominal]  # fmt: skip
    assert main(args) == 0
    files = sorted(out.glob("*.npz"))
    assert [f.name for f in files] == ["lap-joint-fast-teleop-00.npz"]
    demo = load(files[0])
    assert demo.source == "teleop" and demo.success
    assert replay(demo).problems() == []
    # A script that never reaches the goal keeps nothing and exits 1.
    script.write_text(json.dumps([["r"]] * 5))
    assert main(args) == 1
    assert "not kept" in capsys.readouterr().out


def test_teleoperation_drives_any_bounded_box_env():
    """Pendulum's one torque follows W/S, scaled to its bounds [-2, 2]; success by the given rule."""
    import gymnasium as gym

    from shared.envs.success import SuccessRule

    env = gym.make("Pendulum-v1")
    try:
        source = ScriptedSource([["w"]] * 3 + [["s", "shift"]] * 2)
        demo = record(env, source, seed=4, task="Pendulum-v1", env_kwargs={}, fps=0,
                      rule=SuccessRule("return_threshold", -1e9))  # fmt: skip
    finally:
        env.close()
    assert demo is not None and demo.steps == 200 and demo.truncated and demo.success
    assert demo.action[:5, 0].tolist() == [2.0, 2.0, 2.0, -0.5, -0.5]  # full torque, then a quarter
    assert np.all(demo.action[5:] == 0.0)  # no key held: no torque
