"""der's environments: registers point-insertion, peg-in-hole and lap-joint; a validating ``make_env``.

Importing this package registers ``der/PointInsertion-v0``, ``der/PegInHole-v0`` and ``der/LapJoint-v0``
with gymnasium (once).
"""

from __future__ import annotations

import inspect
from typing import Any

import gymnasium as gym
from gymnasium import spaces

POINT_INSERTION_ID = "der/PointInsertion-v0"
LAP_JOINT_ID = "der/LapJoint-v0"
PEG_IN_HOLE_ID = "der/PegInHole-v0"

# Short names accepted by make_env (and so by configs) for registered gymnasium ids.
ALIASES: dict[str, str] = {
    "point-insertion": POINT_INSERTION_ID,
    "point_insertion": POINT_INSERTION_ID,
    "lap-joint": LAP_JOINT_ID,
    "lap_joint": LAP_JOINT_ID,
    "peg-in-hole": PEG_IN_HOLE_ID,
    "peg_in_hole": PEG_IN_HOLE_ID,
}


def _register() -> None:
    if POINT_INSERTION_ID not in gym.envs.registry:
        gym.register(
            id=POINT_INSERTION_ID,
            entry_point="shared.envs.point_insertion:PointInsertionEnv",
            # The env truncates itself at its max_episode_steps kwarg, so no TimeLimit wrapper here.
            max_episode_steps=None,
        )
    if LAP_JOINT_ID not in gym.envs.registry:
        gym.register(
            id=LAP_JOINT_ID,
            # Imported lazily by gymnasium, so pybullet is only needed when the env is made.
            entry_point="shared.envs.lap_joint:LapJointEnv",
            max_episode_steps=None,
        )
    if PEG_IN_HOLE_ID not in gym.envs.registry:
        gym.register(
            id=PEG_IN_HOLE_ID,
            entry_point="shared.envs.peg_in_hole:PegInHoleEnv",
            max_episode_steps=None,
        )


_register()


def resolve_env_id(env_id: str) -> str:
    """Map a short alias to its gymnasium id; registered ids pass through unchanged."""
    return ALIASES.get(env_id, env_id)


def registered_id(env_id: str) -> str:
    """The gymnasium id of an alias or id; ValueError naming the choices when it is not registered."""
    gym_id = resolve_env_id(env_id)
    if gym_id not in gym.envs.registry:
        raise ValueError(
            f"unknown environment {env_id!r}: not an alias ({', '.join(sorted(ALIASES))}) "
            "nor a registered gymnasium id"
        )
    return gym_id


def make_env(env_id: str, **kwargs) -> gym.Env:
    """Make an env by alias or gymnasium id; its observation and action spaces must be 1-D Boxes.

    Raises ValueError for an unknown id or for spaces der cannot handle (DDPG needs continuous 1-D actions).
    """
    gym_id = registered_id(env_id)
    env = gym.make(gym_id, **kwargs)
    for what, space in (("observation", env.observation_space), ("action", env.action_space)):
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            env.close()
            raise ValueError(
                f"environment {gym_id!r} has {what} space {space}; der needs a 1-D gymnasium.spaces.Box "
                f"{what} space (continuous control)"
            )
    return env


# Keyword arguments gymnasium.make itself takes (not passed on to the env's constructor).
MAKE_KWARGS = frozenset(
    p.name for p in inspect.signature(gym.make).parameters.values() if p.kind is p.POSITIONAL_OR_KEYWORD
) - {"id"}
# The envs with a scripted demonstrator (shared/envs/demonstrators.py).
SCRIPTED = frozenset({POINT_INSERTION_ID, PEG_IN_HOLE_ID, LAP_JOINT_ID})


def accepted_kwargs(env_id: str) -> frozenset[str] | None:
    """Names of the keyword arguments ``make_env(env_id, ...)`` accepts; None when it accepts any.

    Read from the registered entry point's signature, so nothing is constructed. Unknown ids raise
    ValueError (as make_env does).
    """
    gym_id = registered_id(env_id)
    entry = gym.envs.registry[gym_id].entry_point
    try:
        creator = gym.envs.registration.load_env_creator(entry) if isinstance(entry, str) else entry
        params = inspect.signature(creator).parameters.values()
    except (ImportError, AttributeError, ValueError, TypeError):
        return None  # cannot tell without making it: let make_env decide
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    names = {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    return frozenset(names | MAKE_KWARGS)


def split_kwargs(env_id: str, kwargs: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """(the kwargs ``env_id`` accepts, the names of those it does not)."""
    accepted = accepted_kwargs(env_id)
    if accepted is None:
        return dict(kwargs), []
    return {k: v for k, v in kwargs.items() if k in accepted}, sorted(k for k in kwargs if k not in accepted)


def has_scripted_demonstrator(env_id: str) -> bool:
    """Whether der can generate demos of this env itself (demos.source: scripted)."""
    return resolve_env_id(env_id) in SCRIPTED


__all__ = [
    "ALIASES",
    "LAP_JOINT_ID",
    "PEG_IN_HOLE_ID",
    "POINT_INSERTION_ID",
    "accepted_kwargs",
    "has_scripted_demonstrator",
    "make_env",
    "registered_id",
    "resolve_env_id",
    "split_kwargs",
]
