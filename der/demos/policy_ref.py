"""`--policy MODULE:FUNCTION`: a user's controller (obs -> action) named on the command line.

MODULE is an importable module (the working directory is on the path, as with ``python -m``) or a
``.py`` file; FUNCTION is an attribute of it, dotted for nested ones. A class is instantiated once
with no arguments; its instances must be callable. Either may have ``reset()``, called before each
episode. The action is in the env's own units (a torque, a velocity), not der's [-1, 1].
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any


class PolicyRefError(ValueError):
    """A --policy reference that does not name a callable."""


def load_policy(ref: str) -> Callable[[Any], Any]:
    """The callable `ref` names; PolicyRefError says what is wrong with it."""
    module_name, sep, attr = ref.rpartition(":")
    if not sep or not module_name or not attr:
        raise PolicyRefError(f"{ref!r}: expected MODULE:FUNCTION (e.g. examples.controllers:pendulum)")
    module = _import(module_name, ref)
    obj: Any = module
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise PolicyRefError(f"{ref!r}: {module_name} has no attribute {attr!r}") from None
    if isinstance(obj, type):
        try:
            obj = obj()
        except Exception as e:
            raise PolicyRefError(f"{ref!r}: {attr}() failed: {type(e).__name__}: {e}") from None
    if not callable(obj):
        raise PolicyRefError(f"{ref!r}: {attr} is a {type(obj).__name__}, not a callable obs -> action")
    return obj


def _import(module_name: str, ref: str) -> Any:
    if module_name.endswith(".py"):
        path = Path(module_name)
        if not path.is_file():
            raise PolicyRefError(f"{ref!r}: file {path} not found")
        spec = importlib.util.spec_from_file_location(f"der_policy_{path.stem}", path)
        if spec is None or spec.loader is None:
            raise PolicyRefError(f"{ref!r}: cannot load {path}")
        module = importlib.util.module_from_spec(spec)
        try:
            spec.loader.exec_module(module)
        except Exception as e:
            raise PolicyRefError(f"{ref!r}: importing {path} failed: {type(e).__name__}: {e}") from None
        return module
    cwd = str(Path.cwd())
    if cwd not in sys.path:
        sys.path.insert(0, cwd)
    try:
        return importlib.import_module(module_name)
    except ImportError as e:
        raise PolicyRefError(f"{ref!r}: cannot import {module_name} ({e})") from None
    except Exception as e:
        raise PolicyRefError(f"{ref!r}: importing {module_name} failed: {type(e).__name__}: {e}") from None
