"""The YAML tree format as pydantic models, and its JSON Schema generated from the registry.

A tree file::

    # yaml-language-server: $schema=funnels.schema.json
    name: fold_shirt
    description: Funnel a crumpled shirt, then fold it.
    blackboard: {attempts: 0}          # initial values
    args: {}                           # parameters when used as a subtree
    report: [fold.success]             # blackboard keys (or key.field) printed in the summary
    backend: {sim: {scene: table}}     # settings per backend, used when that one runs
    root:
      sequence:
        - wait: {seconds: 0.5}
        - condition: "attempts < 3"

Nodes are one-key maps: the key is a node type from the registry (composite, decorator,
condition, behaviour) or ``subtree``; see ``funnels list``.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from funnels.behaviours.registry import KEY_REF, Registry

NODE_NAME_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$"


class ArgSpec(BaseModel):
    """A parameter of a tree used as a subtree: ``{key}`` inside it reads the argument."""

    model_config = ConfigDict(extra="forbid")
    default: Any = Field(None, description="value when the caller gives none")
    required: bool = Field(False, description="the caller must give it")
    description: str = ""


class TreeFile(BaseModel):
    """The top level of a tree file (``root`` is checked node by node by the loader)."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(description="the tree's name (used for the log file)", min_length=1)
    description: str = Field("", description="what the tree does, for `funnels list --trees`")
    blackboard: dict[str, Any] = Field(default_factory=dict, description="initial blackboard values")
    args: dict[str, ArgSpec] = Field(default_factory=dict, description="parameters when used as a subtree")
    report: list[str] = Field(default_factory=list, description="blackboard keys (or key.field) printed in the summary")
    backend: dict[str, dict[str, Any]] = Field(
        default_factory=dict,
        description="per-backend settings this tree needs, e.g. {sim: {scene: ironing}}; --config overrides them",
    )
    root: Any = Field(description="the root node")


class SubtreeParams(BaseModel):
    """``subtree: {file: subtrees/x.yaml, args: {...}}``."""

    model_config = ConfigDict(extra="forbid")
    file: str = Field(description="tree file, relative to the including file")
    args: dict[str, Any] = Field(default_factory=dict, description="values or {key} remaps for the file's args")
    name: str | None = Field(None, description="node name (prefix of the subtree's node names)")


# --------------------------------------------------------------------------- schema
def json_schema(registry: Registry) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of tree files, one branch per registered node."""
    defs: dict[str, Any] = {}
    branches: list[dict[str, Any]] = []
    node_ref = {"$ref": "#/$defs/node"}
    name_prop = {"type": "string", "pattern": NODE_NAME_PATTERN, "description": "unique node name"}
    build_arg = {"type": "string", "pattern": KEY_REF.pattern, "description": "an argument of this file, \"{arg}\""}

    def model_schema(model: type[BaseModel]) -> dict[str, Any]:
        schema = model.model_json_schema(ref_template="#/$defs/{model}")
        defs.update(schema.pop("$defs", {}))
        schema.setdefault("properties", {})["name"] = name_prop
        schema["additionalProperties"] = False
        return schema

    for node_type in registry.all():
        body = model_schema(node_type.validator)
        body["description"] = node_type.doc
        for field_name, prop in body["properties"].items():  # fixed at build time: a literal or "{arg}"
            if field_name != "name" and field_name not in node_type.inputs and field_name not in node_type.outputs:
                body["properties"][field_name] = {"anyOf": [prop, build_arg], "description": prop.get("description", "")}
        if node_type.children == "many":
            body["properties"]["children"] = {"type": "array", "items": node_ref}
            body.setdefault("required", []).append("children")
            value: dict[str, Any] = {"oneOf": [{"type": "array", "items": node_ref}, body]}
        elif node_type.children == "one":
            body["properties"]["child"] = node_ref
            body.setdefault("required", []).append("child")
            value = body
        elif node_type.kind == "condition":
            value = {"oneOf": [{"type": "string", "description": node_type.doc}, body]}
        elif body.get("required"):
            value = body
        else:
            value = {"oneOf": [{"type": "null"}, body]}
        key = f"node_{node_type.name}"
        defs[key] = {
            "type": "object",
            "properties": {node_type.name: value},
            "required": [node_type.name],
            "additionalProperties": False,
            "description": node_type.doc,
        }
        branches.append({"$ref": f"#/$defs/{key}"})

    subtree = model_schema(SubtreeParams)
    defs["node_subtree"] = {
        "type": "object",
        "properties": {"subtree": subtree},
        "required": ["subtree"],
        "additionalProperties": False,
        "description": "include another tree file with arguments",
    }
    branches.append({"$ref": "#/$defs/node_subtree"})
    defs["node"] = {"oneOf": branches}

    top = TreeFile.model_json_schema(ref_template="#/$defs/{model}")
    defs.update(top.pop("$defs", {}))
    top["properties"]["root"] = node_ref
    top["additionalProperties"] = False
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": "https://funnels.dev/schema/tree.json",
        "title": "funnels behaviour tree",
        **top,
        "$defs": defs,
    }
