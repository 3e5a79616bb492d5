"""Name -> node type, with typed parameters and declared blackboard ports.

A behaviour is registered once, with a pydantic model of its parameters::

    class WaitParams(BaseModel):
        seconds: float = Input(1.0, description="how long to wait, on the run's clock")

    @register("wait", params=WaitParams)
    class Wait(FunnelsBehaviour): ...

Fields made with :func:`Input` may be given a literal or a ``"{key}"`` blackboard
reference; fields made with :func:`Output` must be a ``"{key}"`` the behaviour writes.
The loader validates files against these models and the JSON Schema is generated from
them, so a new behaviour is documented, validated and autocompleted once registered.
Other distributions add behaviours through the ``funnels.behaviours`` entry point group:
each entry point names a module that registers its behaviours when imported.
"""

from __future__ import annotations

import importlib
import re
import sys
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Annotated, Any, Callable, Literal, Union

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, WithJsonSchema, create_model
from pydantic.fields import FieldInfo

KEY_REF = re.compile(r"^\{([A-Za-z_][A-Za-z0-9_]*)\}$")
ENTRY_POINT_GROUP = "funnels.behaviours"
# This distribution's own node types; third-party ones come through the entry point group.
BUILTIN_MODULES: list[str] = [
    "funnels.behaviours.builtin",
    "funnels.skills.canonicalize",
    "funnels.skills.fold",
    "funnels.skills.iron",
    "funnels.skills.slide",
    "funnels.skills.episode",
    "funnels.skills.keypoints",
]


@dataclass(frozen=True)
class Ref:
    """A ``{key}`` blackboard reference: ``key`` as written, ``path`` once scoped."""

    key: str
    path: str = ""

    def __str__(self) -> str:
        return "{" + self.key + "}"


def _parse_ref(value: Any) -> Ref:
    if isinstance(value, Ref):
        return value
    if isinstance(value, str) and (m := KEY_REF.match(value)):
        return Ref(m.group(1))
    raise ValueError("not a {key} reference")


RefType = Annotated[
    Ref,
    BeforeValidator(_parse_ref),
    WithJsonSchema({"type": "string", "pattern": KEY_REF.pattern, "description": "a {key} on the blackboard"}),
]


def Input(default: Any = ..., *, description: str = "") -> Any:  # noqa: N802 (reads like a type)
    """A parameter that may also be read from the blackboard with ``"{key}"``."""
    return Field(default, description=description, json_schema_extra={"port": "input"})


def Output(default: Any = ..., *, description: str = "") -> Any:  # noqa: N802
    """A ``"{key}"`` the behaviour writes its result to."""
    return Field(default, description=description, json_schema_extra={"port": "output"})


def port_of(info: FieldInfo) -> str | None:
    extra = info.json_schema_extra
    return extra.get("port") if isinstance(extra, dict) else None  # type: ignore[return-value]


class NoParams(BaseModel):
    model_config = ConfigDict(extra="forbid")


@dataclass
class NodeType:
    """Everything the loader, the schema and ``funnels list`` need to know of a node.

    ``children`` is ``"none"``, ``"one"`` (decorators) or ``"many"`` (composites).
    ``build(ctx)`` returns the py_trees behaviour for a :class:`BuildContext`.
    """

    name: str
    kind: str  # behaviour | condition | composite | decorator | subtree
    params: type[BaseModel]
    doc: str
    build: Callable[..., Any]
    children: str = "none"
    validator: type[BaseModel] = field(init=False)
    inputs: tuple[str, ...] = field(init=False)
    outputs: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        self.inputs = tuple(n for n, f in self.params.model_fields.items() if port_of(f) == "input")
        self.outputs = tuple(n for n, f in self.params.model_fields.items() if port_of(f) == "output")
        self.validator = _port_model(self.params, self.inputs, self.outputs)


def _port_model(params: type[BaseModel], inputs: tuple[str, ...], outputs: tuple[str, ...]) -> type[BaseModel]:
    """The params model with inputs widened to ``Ref | T`` and outputs narrowed to ``Ref``."""
    if not inputs and not outputs:
        return params
    overrides: dict[str, Any] = {}
    for name in inputs:
        info = params.model_fields[name]
        widened = Union[RefType, info.annotation]  # noqa: UP007 (runtime union of types)
        overrides[name] = (
            widened,
            Field(info.default if not info.is_required() else ..., description=info.description,
                  union_mode="left_to_right", json_schema_extra=info.json_schema_extra),
        )
    for name in outputs:
        info = params.model_fields[name]
        overrides[name] = (RefType, Field(info.default if not info.is_required() else ...,
                                          description=info.description, validate_default=True,
                                          json_schema_extra=info.json_schema_extra))
    return create_model(params.__name__, __base__=params, **overrides)


@dataclass
class BuildContext:
    """What the loader hands a node type's ``build``: the node's unique name, validated
    parameters, its ``{key}`` fields resolved to absolute blackboard paths, built
    children, a resolver for names in expressions, and its ``file:line:column``."""

    name: str
    params: BaseModel
    refs: dict[str, str]
    children: list[Any]
    resolve: Callable[[str], str]
    source: str


class Registry:
    """All node types by name. The module-level :data:`REGISTRY` is the one in use."""

    def __init__(self) -> None:
        self._types: dict[str, NodeType] = {}
        self._plugins_loaded = False
        self.plugin_errors: list[str] = []

    def add(self, node_type: NodeType) -> None:
        if node_type.name in self._types:
            raise ValueError(f"node type '{node_type.name}' is registered twice")
        self._types[node_type.name] = node_type

    def get(self, name: str) -> NodeType | None:
        self.load_plugins()
        return self._types.get(name)

    def all(self) -> list[NodeType]:
        self.load_plugins()
        return sorted(self._types.values(), key=lambda t: (t.kind, t.name))

    def names(self) -> list[str]:
        self.load_plugins()
        return sorted(self._types)

    def load_plugins(self) -> None:
        """Import the modules named in the ``funnels.behaviours`` entry point group once."""
        if self._plugins_loaded:
            return
        self._plugins_loaded = True
        for module in BUILTIN_MODULES:  # always there, installed or not
            importlib.import_module(module)
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            try:
                importlib.import_module(ep.value.split(":")[0])
            except Exception as exc:  # a broken plugin must not break every other tree
                message = f"funnels: plugin '{ep.name}' ({ep.value}) failed to load: {exc}"
                self.plugin_errors.append(message)
                print(message, file=sys.stderr)


REGISTRY = Registry()


def register(
    name: str,
    *,
    params: type[BaseModel] = NoParams,
    doc: str | None = None,
    kind: Literal["behaviour", "condition"] = "behaviour",
) -> Callable[[type], type]:
    """Class decorator: make a :class:`FunnelsBehaviour` subclass available as ``name``."""

    def decorate(cls: type) -> type:
        text = doc or (cls.__doc__ or "").strip().splitlines()[0] if (doc or cls.__doc__) else ""
        cls.node_type_name = name
        REGISTRY.add(
            NodeType(
                name=name,
                kind=kind,
                params=params,
                doc=text,
                build=lambda ctx: _build_leaf(cls, ctx),
            )
        )
        return cls

    return decorate


def _build_leaf(cls: type, ctx: BuildContext) -> Any:
    node = cls(name=ctx.name, params=ctx.params, refs=ctx.refs)
    node.source = ctx.source
    return node
