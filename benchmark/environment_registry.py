"""The names of the registered environments and what each is registered as.

Apart from ``benchmark.environments`` (the adapters' interface and ``get_environment``) so that
the schema can check an environment's name against the registry itself: this module imports
nothing of ours but ``errors``, while the interface names, for type checkers, modules that use
the schema.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

from benchmark.errors import BenchError

DEFAULT_ENVIRONMENT = "craftworld"
"""the environment of a suite that names none"""

BUILT_IN: dict[str, str] = {
    "craftworld": "benchmark.craftworld.harness:CraftWorld",
    "navigation": "benchmark.navigation.harness:Navigation",
}
"""name -> "module:adapter class" of the environments this package ships"""

Factory = Callable[[], Any]
"""an adapter class, or a function making adapters (benchmark.environments.Environment)"""

_REGISTERED: dict[str, Factory | str] = dict(BUILT_IN)
_NAME = re.compile(r"[a-z][a-z0-9-]*")


def register_environment(name: str, adapter: Factory | str) -> None:
    """Register ``adapter`` (an adapter class, a factory of adapters, or "module:attribute"
    naming one) under ``name``; a name already taken is an error."""
    if not _NAME.fullmatch(name):
        raise BenchError(f"environment name {name!r}: use lower-case letters, digits and '-'")
    if name in _REGISTERED:
        raise BenchError(f"environment {name!r} is already registered")
    _REGISTERED[name] = adapter


def unregister_environment(name: str) -> None:
    """Remove an environment registered with ``register_environment`` (built-ins stay)."""
    if name in BUILT_IN:
        raise BenchError(f"environment {name!r} is built in")
    _REGISTERED.pop(name, None)


def environment_names() -> tuple[str, ...]:
    """The registered environments, the default first."""
    return (DEFAULT_ENVIRONMENT, *sorted(set(_REGISTERED) - {DEFAULT_ENVIRONMENT}))


def check_environment(name: str) -> str:
    """``name`` if it is registered; BenchError naming the registered ones otherwise."""
    if name not in _REGISTERED:
        raise BenchError(f"unknown environment {name!r}; allowed: "
                         f"{', '.join(environment_names())}")
    return name


def registered_adapter(name: str) -> Factory | str:
    """What ``name`` is registered as; BenchError naming the registered ones when nothing."""
    return _REGISTERED[check_environment(name)]
