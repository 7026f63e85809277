"""Teleoperation: record demonstrations by driving a task with the keyboard or a gamepad (pygame).

An input source turns what the operator does into the env's 6-D action ``[vx, vy, vz, wx, wy, wz]`` in
[-1, 1] and into commands (quit, discard). ``PygameTeleop`` opens a window that shows the scene
(``render_mode="rgb_array"`` frames) and reads the keyboard, or the first gamepad when one is present;
it runs under any display, including a virtual one (Xvfb, or SDL's ``dummy`` video driver, which is
what the tests use, feeding key events through pygame's own event queue). ``ScriptedSource`` replays a
fixed list of inputs for tests. ``record(...)`` runs one episode and returns a ``Demo`` with
``source="teleop"`` and the device's name.

Keyboard (hold keys; Shift = fine, a quarter of the speed):
  W/S  +x/-x    A/D  +y/-y    R/F  up/down    Q/E  yaw +/-    I/K  pitch +/-    J/L  roll +/-
  Backspace  discard this episode    Esc  quit
Gamepad: left stick x/y, right stick vertical = z, right stick horizontal = yaw, triggers/shoulders
roll and pitch; Back = discard, Start = quit.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shared.demos.files import Demo

KEYMAP: dict[str, tuple[int, float]] = {
    "w": (0, 1.0), "s": (0, -1.0), "a": (1, 1.0), "d": (1, -1.0), "r": (2, 1.0), "f": (2, -1.0),
    "q": (5, 1.0), "e": (5, -1.0), "i": (4, 1.0), "k": (4, -1.0), "j": (3, 1.0), "l": (3, -1.0),
}  # fmt: skip
FINE = 0.25


class TeleopQuit(Exception):
    """The operator asked to stop recording (Esc, window closed, Start on a gamepad)."""


@dataclass
class Input:
    """One poll of an input source."""

    action: np.ndarray
    quit: bool = False
    discard: bool = False


def keys_to_action(pressed: Iterable[str], fine: bool = False) -> np.ndarray:
    """The action for a set of held keys (names as in KEYMAP)."""
    a = np.zeros(6, dtype=np.float64)
    for k in pressed:
        if k in KEYMAP:
            axis, sign = KEYMAP[k]
            a[axis] += sign
    a = np.clip(a, -1.0, 1.0) * (FINE if fine else 1.0)
    return a.astype(np.float32)


@dataclass
class ScriptedSource:
    """Inputs from a list: each item is a set of held key names, or "quit" / "discard"; then zeros."""

    script: list[Any]
    device: str = "scripted-input"
    position: int = field(default=0, init=False)

    def poll(self) -> Input:
        if self.position >= len(self.script):
            return Input(np.zeros(6, np.float32))
        item = self.script[self.position]
        self.position += 1
        if item == "quit":
            return Input(np.zeros(6, np.float32), quit=True)
        if item == "discard":
            return Input(np.zeros(6, np.float32), discard=True)
        keys = set(item)
        return Input(keys_to_action(keys - {"shift"}, fine="shift" in keys))

    def show(self, frame: np.ndarray | None, text: str) -> None:
        """No window."""

    def close(self) -> None:
        """Nothing to release."""


class PygameTeleop:
    """Keyboard (and gamepad, when one is connected) through a pygame window that shows the scene."""

    def __init__(self, size: tuple[int, int] = (640, 480), prefer: str = "auto") -> None:
        import os

        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import pygame

        if prefer not in ("auto", "keyboard", "gamepad"):
            raise ValueError(f"device must be auto, keyboard or gamepad, got {prefer!r}")
        self.pg = pygame
        pygame.display.init()
        pygame.font.init()
        pygame.joystick.init()
        self.screen = pygame.display.set_mode(size)
        pygame.display.set_caption("der demo record")
        self.size = size
        self.font = pygame.font.Font(None, 22)
        self.pressed: set[str] = set()
        self.shift = False
        self.pad = None
        if prefer != "keyboard" and pygame.joystick.get_count() > 0:
            self.pad = pygame.joystick.Joystick(0)
            self.pad.init()
        if prefer == "gamepad" and self.pad is None:
            pygame.quit()
            raise RuntimeError("no gamepad found (pygame sees 0 joysticks); use --device keyboard")
        self.device = f"gamepad:{self.pad.get_name()}" if self.pad is not None else "keyboard"

    def poll(self) -> Input:
        pg = self.pg
        quit_, discard = False, False
        for ev in pg.event.get():
            if ev.type == pg.QUIT:
                quit_ = True
            elif ev.type in (pg.KEYDOWN, pg.KEYUP):
                name = pg.key.name(ev.key)
                if ev.type == pg.KEYDOWN and name == "escape":
                    quit_ = True
                elif ev.type == pg.KEYDOWN and name == "backspace":
                    discard = True
                elif name in ("left shift", "right shift"):
                    self.shift = ev.type == pg.KEYDOWN
                elif ev.type == pg.KEYDOWN:
                    self.pressed.add(name)
                else:
                    self.pressed.discard(name)
            elif ev.type == pg.JOYBUTTONDOWN and self.pad is not None:
                if ev.button == 6:  # Back on XInput-style pads
                    discard = True
                elif ev.button == 7:  # Start
                    quit_ = True
        pad = self.pad is not None
        action = self._pad_action() if pad else keys_to_action(self.pressed, fine=self.shift)
        return Input(action, quit=quit_, discard=discard)

    def _pad_action(self) -> np.ndarray:
        p = self.pad
        n = p.get_numaxes()

        def axis(i: int) -> float:
            v = p.get_axis(i) if i < n else 0.0
            return 0.0 if abs(v) < 0.1 else float(v)  # dead zone

        a = np.array([-axis(1), -axis(0), -axis(4), 0.0, 0.0, -axis(3)], dtype=np.float64)
        if p.get_numbuttons() > 5:
            a[3] = float(p.get_button(5)) - float(p.get_button(4))
        a[4] = (axis(5) - axis(2)) / 2.0 if n > 5 else 0.0
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def show(self, frame: np.ndarray | None, text: str) -> None:
        pg = self.pg
        self.screen.fill((255, 255, 255))
        if frame is not None:
            surf = pg.surfarray.make_surface(np.ascontiguousarray(np.transpose(frame, (1, 0, 2))))
            self.screen.blit(pg.transform.smoothscale(surf, self.size), (0, 0))
        for i, line in enumerate(text.splitlines()):
            self.screen.blit(self.font.render(line, True, (20, 20, 20)), (8, 8 + 18 * i))
        pg.display.flip()

    def close(self) -> None:
        self.pg.quit()


class Discarded(Exception):
    """The operator discarded the episode (Backspace, Back on a gamepad)."""


class TeleopPolicy:
    """An input source as a policy for ``demonstrators.record``: polls, paces, shows the scene.

    The source's 6-D [-1, 1] action drives the first ``act_dim`` dimensions of any bounded Box action
    space (der's tasks use all six; for another env, dimension k follows the key pair of axis k:
    W/S, A/D, R/F, J/L, I/K, Q/E), mapped to the env's bounds (shared/actions.py).
    """

    def __init__(self, env: Any, source: Any, fps: float = 10.0, render_every: int = 1) -> None:
        from shared.actions import ActionScaler

        self.env, self.source = env, source
        self.scaler = ActionScaler.for_space(env.action_space)
        if self.scaler.dim > 6:
            raise ValueError(
                f"teleoperation drives at most 6 action dimensions; this env has {self.scaler.dim}"
            )
        self.period = 1.0 / fps if fps > 0 else 0.0
        self.render_every = max(1, render_every)
        self.reset()

    def reset(self) -> None:
        self.steps, self.episode_return = 0, 0.0
        self.next_t = time.monotonic()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        inp = self.source.poll()
        if inp.quit:
            raise TeleopQuit
        if inp.discard:
            raise Discarded
        return self.scaler.to_env(np.asarray(inp.action, np.float64)[: self.scaler.dim])

    def observe(self, obs: Any, reward: float, terminated: bool, truncated: bool, info: dict) -> None:
        self.steps += 1
        self.episode_return += float(reward)
        if self.steps % self.render_every == 0 or terminated or truncated:
            frame = self.env.render() if getattr(self.env, "render_mode", None) == "rgb_array" else None
            if "distance" in info:  # der's assembly tasks
                text = (f"step {self.steps}  distance {1000 * info['distance']:.1f} mm  "
                        f"force {info.get('contact_force', 0):.0f} N")  # fmt: skip
            else:
                text = f"step {self.steps}  return {self.episode_return:.1f}"
            self.source.show(frame, text)
        if self.period:
            self.next_t += self.period
            delay = self.next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                self.next_t = time.monotonic()


def record(env: Any, source: Any, seed: int, task: str, env_kwargs: dict[str, Any], *,
           fps: float = 10.0, render_every: int = 1, rule: Any = None) -> Demo | None:  # fmt: skip
    """One teleoperated episode; None when the operator discards it, TeleopQuit when they quit.

    The env steps at most ``fps`` decisions per second (0: as fast as the source answers) so that a
    human can follow; ``render_every`` refreshes the window every N decisions. Success is decided by
    ``rule`` (a SuccessRule; default auto).
    """
    from shared.envs.demonstrators import record as rollout

    policy = TeleopPolicy(env, source, fps=fps, render_every=render_every)
    try:
        return rollout(env, policy, seed, task, env_kwargs, source="teleop", device=source.device, rule=rule)
    except Discarded:
        return None
