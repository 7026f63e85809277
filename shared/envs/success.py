"""Deciding whether an episode of any env was a success."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

MODES = ("auto", "info", "terminated", "return_threshold")


class SuccessRule:
    """Episode success, fed one step at a time.

    Modes:
      * ``"info"``: the last ``info["is_success"]`` the env reported (False if it never set the key);
      * ``"terminated"``: the episode ended with ``terminated`` and not ``truncated``;
      * ``"return_threshold"``: the undiscounted episode return is >= ``return_threshold``;
      * ``"auto"``: ``"info"`` when the env set ``info["is_success"]`` during the episode, else
        ``"terminated"``.

    Call :meth:`update` after every step, :meth:`success` at the episode's end, :meth:`reset` before the next.
    """

    def __init__(self, mode: str = "auto", return_threshold: float | None = None) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown success mode {mode!r}; choose one of {', '.join(MODES)}")
        if mode == "return_threshold":
            if return_threshold is None:
                raise ValueError("success mode 'return_threshold' needs a return_threshold")
            try:
                return_threshold = float(return_threshold)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"return_threshold must be a number, got {return_threshold!r}") from exc
            if math.isnan(return_threshold):
                raise ValueError("return_threshold must not be NaN")
        elif return_threshold is not None:
            raise ValueError(f"return_threshold is only used by mode 'return_threshold', not {mode!r}")
        self.mode = mode
        self.return_threshold = return_threshold
        self.reset()

    @classmethod
    def for_env(cls, env: Any) -> SuccessRule:
        """The rule of a config's env section (shared.config.EnvConfig): env.return_threshold only counts
        with env.success return_threshold, so a config may keep a threshold while trying another rule."""
        threshold = env.return_threshold if env.success == "return_threshold" else None
        return cls(env.success, threshold)

    def reset(self) -> None:
        self.episode_return = 0.0
        self.steps = 0
        self._info_seen = False
        self._info_success = False
        self._terminated = False
        self._truncated = False

    def update(
        self, reward: float, terminated: bool, truncated: bool, info: Mapping[str, Any] | None
    ) -> None:
        self.episode_return += float(reward)
        self.steps += 1
        self._terminated = bool(terminated)
        self._truncated = bool(truncated)
        if info is not None and "is_success" in info:
            self._info_seen = True
            self._info_success = bool(info["is_success"])

    def success(self) -> bool:
        mode = self.mode
        if mode == "auto":
            mode = "info" if self._info_seen else "terminated"
        if mode == "info":
            return self._info_success
        if mode == "terminated":
            return self._terminated and not self._truncated
        return self.episode_return >= self.return_threshold  # type: ignore[operator]

    def __repr__(self) -> str:
        return f"SuccessRule(mode={self.mode!r}, return_threshold={self.return_threshold!r})"
