"""Funnel policies: ``act(observation, target, ...) -> Action``, chosen by name in a tree.

``policy: expert`` or ``policy: {value_maps: {checkpoint: shirt.pt}}``: the key names a
registered factory, the mapping is its options.
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any, Callable, Protocol, Sequence

from funnels.robots.base import Action, Observation, Pose2D

PRIMITIVES = ("fling", "pick_place")


class Policy(Protocol):
    """What ``canonicalize_align`` asks for each step.

    ``refused`` holds the actions the backend refused since the last successful one, so a
    policy can offer another; ``feasible``, where the backend has a dry run
    (``backend.check``), says why an action would be refused (None: it would start), so a
    policy can rank its candidates before acting; ``last_info`` describes the last choice
    for the log.
    """

    name: str
    last_info: dict[str, Any]

    def act(self, obs: Observation, target: Pose2D, *, primitives: Sequence[str],
            refused: Sequence[Action] = (), feasible: Callable[[Action], str | None] | None = None) -> Action: ...


_POLICIES: dict[str, str] = {
    "expert": "funnels.skills.policies.expert:ExpertPolicy",
    "coverage_fling": "funnels.skills.policies.coverage:CoverageFlingPolicy",
    "value_maps": "funnels.skills.policies.value_maps:ValueMapPolicy",
}


# Option checks that need not import the policy's module (value_maps': torch, 3-4 s).
_CHECKS: dict[str, str] = {
    "value_maps": "funnels.skills.policies.value_map_config:parse_options",
}


class PolicySpecError(ValueError):
    """A policy spec names no known policy or gives it bad options."""


def policy_names() -> list[str]:
    return sorted(_POLICIES)


def _spec(spec: str | dict[str, Any]) -> tuple[str, Any]:
    """(name, options) of a tree's policy spec naming a known policy."""
    if isinstance(spec, str):
        name, options = spec, {}
    elif isinstance(spec, dict) and len(spec) == 1:
        (name, options), = spec.items()
        options = options or {}
    else:
        raise PolicySpecError(f"expected a policy name or {{name: {{options}}}}, found {spec!r}")
    if name not in _POLICIES:
        raise PolicySpecError(f"unknown policy '{name}' (known: {', '.join(policy_names())})")
    return name, options


def _load(path: str) -> Any:
    module, _, attr = path.partition(":")
    return getattr(importlib.import_module(module), attr)


def _factory(spec: str | dict[str, Any]) -> tuple[str, Callable[..., Policy], Any]:
    """(name, factory, options) of a tree's policy spec."""
    name, options = _spec(spec)
    return name, _load(_POLICIES[name]), options


def check_policy(spec: str | dict[str, Any]) -> None:
    """Refuse a spec :func:`make_policy` would refuse, without building the policy (no
    checkpoint read): for a tree's load and ``funnels validate``."""
    name, options = _spec(spec)
    if name in _CHECKS:
        _load(_CHECKS[name])(options)
        return
    factory = _load(_POLICIES[name])
    if not isinstance(options, dict):
        raise PolicySpecError(f"policy '{name}': expected a mapping of options, found {options!r}")
    try:
        inspect.signature(factory).bind(**options)
    except TypeError as exc:
        raise PolicySpecError(f"policy '{name}': {exc}") from None


def make_policy(spec: str | dict[str, Any]) -> Policy:
    """Build a policy from its tree spec (a name, or ``{name: {options}}``)."""
    name, factory, options = _factory(spec)
    if hasattr(factory, "from_options"):
        return factory.from_options(options)  # type: ignore[attr-defined]
    try:
        return factory(**options)
    except TypeError as exc:
        raise PolicySpecError(f"policy '{name}': {exc}") from None
