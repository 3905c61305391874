"""Behaviours by name: the `sonqld.behaviours` entry points (the packaging convention).

sonqld's own (URIS target following, the mountain car, the external behaviour) are declared
in its pyproject.toml like anyone else's; a package of one's own adds a behaviour with

    [project.entry-points."sonqld.behaviours"]
    my_task = "my_package.module:MyBehaviour"

and a config file names it (`kind = "my_task"`, default: the `behavior` name).
"""

from __future__ import annotations

from importlib.metadata import entry_points

from sonqld.contract import Behaviour

GROUP = "sonqld.behaviours"


class BehaviourNotFoundError(LookupError):
    """No behaviour of that name is installed, or its entry point does not load."""


def available() -> list[str]:
    """The names of the installed behaviours."""
    return sorted(ep.name for ep in entry_points(group=GROUP))


def find(name: str) -> type[Behaviour]:
    """The behaviour class installed as `name` (its module is imported only now)."""
    matches = [ep for ep in entry_points(group=GROUP) if ep.name == name]
    if not matches:
        known = ", ".join(available()) or "none"
        raise BehaviourNotFoundError(
            f"no behaviour {name!r} is installed (entry point group {GROUP}; installed: {known})"
        )
    try:
        cls = matches[0].load()
    except Exception as exc:  # a user's broken package: say which, never crash later
        raise BehaviourNotFoundError(
            f"behaviour {name!r} ({matches[0].value}) does not load: {exc}"
        ) from exc
    if not (isinstance(cls, type) and issubclass(cls, Behaviour)):
        raise BehaviourNotFoundError(
            f"behaviour {name!r} ({matches[0].value}) is not a sonqld.contract.Behaviour"
        )
    return cls
