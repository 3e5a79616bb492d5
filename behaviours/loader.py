"""YAML file -> validated spec -> py_trees tree, with subtrees, scoping and static checks.

Everything that can be checked before anything moves is checked here, and reported as
``file:line:column: message`` lines in one :class:`TreeError`: syntax, unknown node types
(with a suggestion), unknown/missing/mistyped parameters, bad expressions, missing subtree
files, include cycles, duplicate names, and blackboard keys read before anything writes
them (in tick order).

Blackboard scoping, BehaviorTree.CPP style: a tree's keys live under its scope. The root
file's scope is ``/``; each subtree instance gets its own (``/<instance name>/``), so its
keys are isolated unless the caller remaps an argument to one of its own keys with
``args: {target: "{goal}"}``.
"""

from __future__ import annotations

import difflib
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import py_trees
from pydantic import BaseModel, ValidationError

from funnels.behaviours.conditions import Expression, ExpressionError
from funnels.behaviours.errors import Diagnostic, TreeError, display_path
from funnels.behaviours.registry import KEY_REF, REGISTRY, BuildContext, NodeType, Ref, Registry
from funnels.behaviours.source import YNode, read_yaml
from funnels.behaviours.spec import NODE_NAME_PATTERN, SubtreeParams, TreeFile

_NAME_RE = re.compile(NODE_NAME_PATTERN)
_RESERVED_KEYS = {"name", "children", "child"}


@dataclass
class BuiltTree:
    """A loaded tree: the py_trees root plus what the runner needs to run and report it."""

    root: py_trees.behaviour.Behaviour
    name: str
    description: str
    file: Path
    blackboard: dict[str, Any]  # absolute key -> initial value
    report: list[tuple[str, str, list[str]]]  # (label, absolute key, attribute path) for the summary
    backend: dict[str, dict[str, Any]] = field(default_factory=dict)  # per-backend settings
    sources: dict[str, str] = field(default_factory=dict)  # node name -> file:line:column

    def initialise_blackboard(self) -> None:
        """Clear the global blackboard and write the initial values."""
        py_trees.blackboard.Blackboard.clear()
        for key, value in self.blackboard.items():
            py_trees.blackboard.Blackboard.set(key, value)


@dataclass
class _Scope:
    prefix: str  # "" for the root file, "/name" for a subtree instance
    remap: dict[str, str] = field(default_factory=dict)  # local key -> absolute key
    # This file's args with a literal value in this instance (given, or the default): a
    # parameter fixed when the tree is built (retry.attempts) may take one as "{arg}".
    literals: dict[str, Any] = field(default_factory=dict)
    literal_at: dict[str, tuple[str, YNode]] = field(default_factory=dict)  # arg -> (file, YNode) of its literal
    args: set[str] = field(default_factory=set)  # every arg the file declares
    remapped_at: dict[str, tuple[str, Any]] = field(default_factory=dict)  # arg -> (file, YNode) of the remap

    def resolve(self, key: str) -> str:
        return self.remap.get(key) or f"{self.prefix}/{key}"


@dataclass
class _Pending:
    node: Any
    wanted: str | None  # the user's name (prefixed in subtrees), None for auto
    base: str  # auto-name stem
    where: Diagnostic


def load_tree(
    path: str | Path,
    *,
    overrides: dict[str, Any] | None = None,
    registry: Registry = REGISTRY,
) -> BuiltTree:
    """Load, validate and build the tree in ``path``.

    Args:
        path: the tree file.
        overrides: root-scope blackboard values that win over the file's (``--set``).
        registry: node types to build from.

    Raises:
        TreeError: with every problem found, each pointing at file:line:column.
    """
    return _Loader(registry).load(Path(path), overrides or {})


def validate_tree(path: str | Path, *, overrides: dict[str, Any] | None = None) -> list[Diagnostic]:
    """The problems in a tree file (empty when it is valid)."""
    try:
        load_tree(path, overrides=overrides)
    except TreeError as exc:
        return exc.diagnostics
    return []


class _Loader:
    def __init__(self, registry: Registry) -> None:
        self.registry = registry
        self.errors: list[Diagnostic] = []
        self.written: set[str] = set()
        self.initial: dict[str, Any] = {}
        self.pending: list[_Pending] = []
        self.stack: list[Path] = []
        self.scopes: set[str] = set()

    # ---------------------------------------------------------------- top level
    def load(self, path: Path, overrides: dict[str, Any]) -> BuiltTree:
        display = display_path(path)
        scope = _Scope("")
        for key, value in overrides.items():
            self.initial[scope.resolve(key)] = value
        tree_file = None
        root = None
        try:
            doc = read_yaml(path, display)
            # A subtree file run or validated on its own: its args are its defaults (or --set);
            # required ones count as given, so the file checks like it does when included.
            for arg, spec in (self.declared_args(doc) or {}).items():
                scope.args.add(arg)
                if arg in overrides:
                    scope.literals[arg] = overrides[arg]
                elif spec.get("required"):
                    self.written.add(scope.resolve(arg))
                else:
                    self.initial[scope.resolve(arg)] = scope.literals[arg] = spec.get("default")
            tree_file, root = self.load_file(path.resolve(), display, doc, scope, overrides)
        except TreeError as exc:
            self.errors.extend(exc.diagnostics)
        if not self.errors:
            self.assign_names()
        if self.errors or tree_file is None or root is None:
            raise TreeError(self.errors)
        return BuiltTree(
            root=root,
            name=tree_file.name,
            description=tree_file.description,
            file=path,
            blackboard=dict(self.initial),
            report=[(k, scope.resolve(k.split(".")[0]), k.split(".")[1:]) for k in tree_file.report],
            backend=tree_file.backend,
            sources={p.node.name: f"{p.where.file}:{p.where.line}:{p.where.column}" for p in self.pending},
        )

    def load_file(
        self, path: Path, display: str, doc: YNode, scope: _Scope, preset: dict[str, Any]
    ) -> tuple[TreeFile | None, Any]:
        """Validate one file's top level and build its root in ``scope``.

        ``preset`` holds keys the caller already set in this scope (overrides, args), which
        win over the file's own ``blackboard`` section.
        """
        if not isinstance(doc.value, dict):
            self.error(display, doc, f"expected a mapping with 'name' and 'root', found {_kind(doc.value)}")
            return None, None
        try:
            tree_file = TreeFile.model_validate(doc.plain())
        except ValidationError as exc:
            for err in exc.errors():
                loc = err["loc"]
                line, col = doc.at(loc)
                field_name = ".".join(str(p) for p in loc)
                if err["type"] == "missing":
                    self.errors.append(Diagnostic(display, line, col, f"missing top-level field '{field_name}'"))
                elif err["type"] == "extra_forbidden":
                    known = list(TreeFile.model_fields)
                    line, col = doc.key_marks.get(str(loc[0]), (line, col))
                    self.errors.append(Diagnostic(display, line, col, f"unknown top-level field '{field_name}'"
                                                  f"{_suggest(str(loc[0]), known)} (allowed: {', '.join(known)})"))
                else:
                    found = _kind(err.get("input"))
                    self.errors.append(Diagnostic(display, line, col,
                                                  f"'{field_name}' expects {_expected(err)}, found {found}"))
            self.errors.sort(key=lambda d: (d.file, d.line, d.column))
            return None, None
        bb = doc.value.get("blackboard")
        for key, value in tree_file.blackboard.items():
            if not KEY_REF.match("{" + key + "}"):
                self.error(display, bb, f"blackboard key '{key}' must be an identifier (letters, digits, _)", key=key)
                continue
            if key not in preset:
                self.initial[scope.resolve(key)] = value
        self.written.update(self.initial)
        self.stack.append(path)
        try:
            root = self.build(doc.value["root"], display, path.parent, scope)
        finally:
            self.stack.pop()
        return tree_file, root

    # ---------------------------------------------------------------- nodes
    def build(self, node: YNode, display: str, base: Path, scope: _Scope) -> Any:
        """Build one node (and its children); None when it has errors (already reported)."""
        if not isinstance(node.value, dict):
            self.error(display, node, f"expected a node (a one-key mapping such as 'sequence: [...]'), "
                                      f"found {_kind(node.value)}")
            return None
        if len(node.value) != 1:
            keys = ", ".join(f"'{k}'" for k in node.value) or "none"
            hint = " (put parameters under the node type, indented)" if node.value else ""
            self.error(display, node, f"a node is a mapping with exactly one key naming its type; found {keys}{hint}")
            return None
        (type_name, body), = node.value.items()
        kline, kcol = node.key_marks[type_name]
        where = Diagnostic(display, kline, kcol, "")
        if type_name == "subtree":
            return self.build_subtree(body, display, base, scope, where)
        node_type = self.registry.get(type_name)
        if node_type is None:
            known = self.registry.names() + ["subtree"]
            self.errors.append(Diagnostic(display, kline, kcol, f"unknown node type '{type_name}'"
                                          f"{_suggest(type_name, known)}; see `funnels list`"))
            return None
        return self.build_typed(node_type, body, display, base, scope, where)

    def build_typed(
        self, node_type: NodeType, body: YNode, display: str, base: Path, scope: _Scope, where: Diagnostic
    ) -> Any:
        name_node: YNode | None = None
        child_nodes: list[YNode] = []
        raw: dict[str, YNode] = {}
        tname = node_type.name
        if node_type.children == "many" and isinstance(body.value, list):
            child_nodes = body.value
        elif node_type.kind == "condition" and isinstance(body.value, str):
            raw = {"expr": body}
        elif body.value is None and node_type.children == "none":
            raw = {}
        elif isinstance(body.value, dict):
            raw = dict(body.value)
            name_node = raw.pop("name", None)
            if node_type.children == "many":
                children = raw.pop("children", None)
                if children is None:
                    self.errors.append(_at(where, f"'{tname}' needs 'children': a list of nodes"))
                    return None
                if not isinstance(children.value, list):
                    self.error(display, children, f"'{tname}.children' must be a list of nodes, found {_kind(children.value)}")
                    return None
                child_nodes = children.value
            elif node_type.children == "one":
                child = raw.pop("child", None)
                if child is None:
                    self.errors.append(_at(where, f"'{tname}' needs 'child': the node it decorates"))
                    return None
                child_nodes = [child]
            for reserved in ("children", "child"):
                if reserved in raw:
                    self.error(display, raw[reserved], f"'{tname}' takes no '{reserved}'", key=None)
                    return None
        else:
            expected = {
                "many": "a list of children or a mapping with 'children'",
                "one": "a mapping with 'child' and parameters",
            }.get(node_type.children, "a mapping of parameters" + (" or an expression string" if node_type.kind == "condition" else ""))
            self.error(display, body, f"'{tname}' expects {expected}, found {_kind(body.value)}")
            return None
        if node_type.children == "many" and not child_nodes:
            self.error(display, body, f"'{tname}' needs at least one child")
            return None

        wanted = self.node_name(name_node, display, scope)
        raw = self.fill_build_args(node_type, raw, display, scope)
        if raw is None:
            return None
        params = self.validate_params(node_type, raw, body, display, where)
        if params is None:
            return None

        refs: dict[str, str] = {}
        for field_name in node_type.inputs:
            value = getattr(params, field_name)
            if isinstance(value, Ref):
                path = scope.resolve(value.key)
                refs[field_name] = path
                self.check_read(path, value.key, display, raw.get(field_name, body), tname)
        expressions: list[tuple[Expression, YNode]] = []
        for field_name in ("expr", "condition") if node_type.kind == "condition" or tname == "until" else ():
            if field_name in type(params).model_fields:
                expr = self.parse_expression(getattr(params, field_name), raw.get(field_name, body), display)
                if expr is None:
                    return None
                expressions.append((expr, raw.get(field_name, body)))
        if tname != "until":
            for expr, at in expressions:
                self.check_expression_reads(expr, scope, display, at)

        children = [self.build(child, display, base, scope) for child in child_nodes]
        if any(c is None for c in children):
            return None
        if tname == "until":
            for expr, at in expressions:  # evaluated after the child ran
                self.check_expression_reads(expr, scope, display, at)
        if tname == "parallel" and params.policy == "success_on_selected":  # type: ignore[attr-defined]
            names = [p.wanted for p in self.pending if p.node in children]
            for sel in params.selected:  # type: ignore[attr-defined]
                if self.qualify(sel, scope) not in names:
                    self.error(display, raw.get("selected", body), f"'selected' names '{sel}', which is not a named child")
                    return None
        for field_name in node_type.outputs:
            value = getattr(params, field_name)
            refs[field_name] = scope.resolve(value.key)
            self.written.add(refs[field_name])

        ctx = BuildContext(
            name=wanted or f"{tname}#pending{len(self.pending)}",
            params=params,
            refs=refs,
            children=children,
            resolve=scope.resolve,
            source=f"{where.file}:{where.line}:{where.column}",
        )
        built = node_type.build(ctx)
        self.pending.append(_Pending(built, wanted, self.qualify(tname, scope), where))
        return built

    def build_subtree(self, body: YNode, display: str, base: Path, scope: _Scope, where: Diagnostic) -> Any:
        if not isinstance(body.value, dict):
            self.error(display, body, f"'subtree' expects a mapping with 'file' (and 'args'), found {_kind(body.value)}")
            return None
        try:
            spec = SubtreeParams.model_validate(body.plain())
        except ValidationError as exc:
            self.pydantic_errors(exc, body, display, "subtree", list(SubtreeParams.model_fields), None, where)
            return None
        file_node = body.value["file"]
        target = (base / spec.file).resolve()
        sub_display = display_path(target)
        if target in self.stack:
            chain = " -> ".join(display_path(p) for p in [*self.stack[self.stack.index(target):], target])
            self.error(display, file_node, f"include cycle: {chain}")
            return None
        if not target.is_file():
            self.error(display, file_node, f"subtree file '{spec.file}' not found (looked for {sub_display})")
            return None
        stem = spec.name or target.stem
        wanted = self.node_name(body.value.get("name"), display, scope) if spec.name else None
        instance = self.unique_scope(f"{scope.prefix}/{stem}")
        sub_scope = _Scope(instance)
        doc = read_yaml(target, sub_display)
        declared = self.declared_args(doc)
        sub_scope.args = set(declared or {})
        args_node = body.value.get("args")
        preset: dict[str, Any] = {}
        errors_before = len(self.errors)
        for arg, value in spec.args.items():
            at = args_node.value[arg] if args_node is not None else body
            if declared is not None and arg not in declared:
                self.error(display, at, f"'{spec.file}' has no argument '{arg}'{_suggest(arg, list(declared))}"
                                        f" (arguments: {', '.join(declared) or 'none'})", key=None)
                continue
            if isinstance(value, str) and (m := KEY_REF.match(value)):
                # A remap is two-way (BehaviorTree.CPP): reads inside the subtree are checked there.
                sub_scope.remap[arg] = scope.resolve(m.group(1))
                sub_scope.remapped_at[arg] = (display, at)
            else:
                self.initial[sub_scope.resolve(arg)] = sub_scope.literals[arg] = value
                sub_scope.literal_at[arg] = (display, at)
                preset[arg] = value
        for arg, spec_arg in (declared or {}).items():
            if arg in spec.args:
                continue
            if spec_arg.get("required"):
                self.error(display, body, f"subtree '{spec.file}' needs argument '{arg}'")
                continue
            self.initial[sub_scope.resolve(arg)] = sub_scope.literals[arg] = spec_arg.get("default")
            sub_scope.literal_at[arg] = (sub_display, _default_node(doc, arg))
            preset[arg] = spec_arg.get("default")
        if len(self.errors) > errors_before:
            return None
        _, root = self.load_file(target, sub_display, doc, sub_scope, preset)
        if root is None:
            return None
        if wanted is not None:  # the subtree node's name names its root
            for p in self.pending:
                if p.node is root:
                    p.wanted = wanted
        return root

    def fill_build_args(self, node_type: NodeType, raw: dict[str, YNode], display: str,
                        scope: _Scope) -> dict[str, YNode] | None:
        """A parameter fixed when the tree is built (not an input, so never read from the
        blackboard: retry.attempts, timeout.seconds) given as "{arg}", one of its file's
        args, takes that arg's literal value in this instance. None after an error."""
        filled = dict(raw)
        for field_name, node in raw.items():
            if field_name in node_type.inputs or field_name in node_type.outputs:
                continue
            m = KEY_REF.match(node.value) if isinstance(node.value, str) else None
            if m is None or m.group(1) not in scope.args:
                continue
            arg = m.group(1)
            if arg in scope.literals:
                value = scope.literals[arg]
                # A bad value is fixed where it was given (the caller's args, or the
                # default in this file's args), not at the "{arg}" that uses it.
                if problem := _field_problem(node_type, field_name, value):
                    where_file, at = scope.literal_at[arg]
                    self.error(where_file, at, f"argument '{arg}' sets '{node_type.name}.{field_name}' ({display}:"
                                               f"{node.line}), which expects {problem}, found {_show(value)}")
                    return None
                filled[field_name] = _node_of(value, node.line, node.column)
                continue
            if arg in scope.remapped_at:  # the caller's line: that is where the fix goes
                where_file, at = scope.remapped_at[arg]
                self.error(where_file, at, f"argument '{arg}' sets '{node_type.name}.{field_name}' ({display}:"
                                           f"{node.line}), which is fixed when the tree is built: give a literal "
                                           f"value, not the blackboard key '{at.value}'")
            else:
                self.error(display, node, f"'{node_type.name}.{field_name}' takes argument '{arg}', which has no "
                                          f"value here (a required argument: give a default, or --set {arg}=...)")
            return None
        return filled

    @staticmethod
    def declared_args(doc: YNode) -> dict[str, dict[str, Any]] | None:
        if not isinstance(doc.value, dict) or "args" not in doc.value:
            return {} if isinstance(doc.value, dict) else None
        args = doc.value["args"].plain()
        if not isinstance(args, dict):
            return None  # reported when the file itself is validated
        return {k: (v if isinstance(v, dict) else {}) for k, v in args.items()}

    def unique_scope(self, prefix: str) -> str:
        """A fresh blackboard scope: the second include of a file gets ``<stem>_2``."""
        candidate, n = prefix, 1
        while candidate in self.scopes:
            n += 1
            candidate = f"{prefix}_{n}"
        self.scopes.add(candidate)
        return candidate

    # ---------------------------------------------------------------- helpers
    def validate_params(self, node_type: NodeType, raw: dict[str, YNode], body: YNode, display: str,
                        where: Diagnostic) -> BaseModel | None:
        data = {k: v.plain() for k, v in raw.items()}
        try:
            return node_type.validator.model_validate(data)
        except ValidationError as exc:
            holder = YNode(raw, body.line, body.column, {k: (v.line, v.column) for k, v in raw.items()})
            if isinstance(body.value, dict):
                holder.key_marks = {k: body.key_marks.get(k, (v.line, v.column)) for k, v in raw.items()}
            self.pydantic_errors(exc, holder, display, node_type.name, list(node_type.params.model_fields),
                                 node_type, where)
            return None

    def pydantic_errors(self, exc: ValidationError, holder: YNode, display: str, tname: str,
                        known: list[str], node_type: NodeType | None = None,
                        where: Diagnostic | None = None) -> None:
        seen: set[str] = set()
        for err in exc.errors():
            loc = err["loc"]
            field_name = str(loc[0]) if loc else ""
            if field_name in seen:
                continue
            is_port = node_type is not None and field_name in node_type.inputs
            if is_port and len(loc) > 1 and "_parse_ref" in str(loc[1]):
                continue  # the {key} branch of an input: report the type's own error
            seen.add(field_name)
            line, col = holder.at(loc[:1])
            if err["type"] == "extra_forbidden":
                allowed = ", ".join(known) or "none"
                line, col = holder.key_marks.get(field_name, (line, col))
                self.errors.append(Diagnostic(display, line, col, f"unknown parameter '{field_name}' for '{tname}'"
                                              f"{_suggest(field_name, known)} (parameters: {allowed})"))
            elif err["type"] == "missing":
                line, col = (where.line, where.column) if where else (holder.line, holder.column)
                self.errors.append(Diagnostic(display, line, col, f"'{tname}' is missing parameter '{field_name}'"))
            else:
                line, col = holder.at(tuple(p for p in loc if not (isinstance(p, str) and "[" in p)))
                expected = _expected(err)
                if is_port:
                    expected += " or a {key}"
                elif node_type is not None and field_name in node_type.outputs:
                    expected = "a {key} naming the blackboard entry to write"
                found = err.get("input")
                self.errors.append(Diagnostic(display, line, col,
                                              f"'{tname}.{field_name}' expects {expected}, found {_show(found)}"))

    def parse_expression(self, source: str, at: YNode, display: str) -> Expression | None:
        try:
            return Expression(source)
        except ExpressionError as exc:
            offset = exc.column + (1 if at.style in ("'", '"') else 0)
            line, col = (at.line, at.column + offset) if at.style in (None, "'", '"') else (at.line, at.column)
            self.errors.append(Diagnostic(display, line, col, f"bad expression: {exc.message}"))
            return None

    def check_expression_reads(self, expr: Expression, scope: _Scope, display: str, at: YNode) -> None:
        for name, column in expr.names.items():
            path = scope.resolve(name)
            if path not in self.written:
                offset = column + (1 if at.style in ("'", '"') else 0)
                self.errors.append(Diagnostic(display, at.line, at.column + offset, _unwritten(name)))

    def check_read(self, path: str, key: str, display: str, at: YNode, tname: str) -> None:
        if path not in self.written:
            self.error(display, at, _unwritten(key))

    def node_name(self, name_node: YNode | None, display: str, scope: _Scope) -> str | None:
        if name_node is None:
            return None
        name = name_node.value
        if not isinstance(name, str) or not _NAME_RE.match(name):
            self.error(display, name_node, "node names are letters, digits, '_', '.' and '-' (not first), "
                                           f"found {_show(name)}")
            return None
        qualified = self.qualify(name, scope)
        for p in self.pending:
            if p.wanted == qualified:
                self.error(display, name_node, f"duplicate node name '{name}' (first used at {p.where.file}:"
                                               f"{p.where.line})")
                return None
        return qualified

    @staticmethod
    def qualify(name: str, scope: _Scope) -> str:
        return f"{scope.prefix.strip('/').replace('/', '.')}.{name}" if scope.prefix else name

    def assign_names(self) -> None:
        """Give auto-named nodes their type's name, numbered where it repeats."""
        taken = {p.wanted for p in self.pending if p.wanted}
        for p in self.pending:
            name = p.wanted
            if name is None:
                name, n = p.base, 1
                while name in taken:
                    n += 1
                    name = f"{p.base}_{n}"
                taken.add(name)
            p.node.name = name

    def error(self, display: str, at: YNode | None, message: str, key: str | None = None) -> None:
        if at is None:
            self.errors.append(Diagnostic(display, 1, 1, message))
            return
        line, col = at.key_marks.get(key, (at.line, at.column)) if key else (at.line, at.column)
        self.errors.append(Diagnostic(display, line, col, message))


def _field_problem(node_type: NodeType, field_name: str, value: Any) -> str | None:
    """What ``field_name`` of ``node_type`` expects, when ``value`` is not that; else None."""
    try:
        node_type.validator.model_validate({field_name: value})
    except ValidationError as exc:
        for err in exc.errors():
            if err["loc"][:1] == (field_name,):
                return _expected(err)
    return None


def _default_node(doc: YNode, arg: str) -> YNode:
    """The YNode of ``arg``'s default in a subtree file's ``args`` (the arg's own, if none)."""
    spec = doc.value["args"].value[arg]
    return spec.value.get("default", spec) if isinstance(spec.value, dict) else spec


def _node_of(value: Any, line: int, column: int) -> YNode:
    """Plain data as a YNode tree, every part at one position (where it was referred to)."""
    if isinstance(value, dict):
        return YNode({k: _node_of(v, line, column) for k, v in value.items()}, line, column,
                     {k: (line, column) for k in value})
    if isinstance(value, list):
        return YNode([_node_of(v, line, column) for v in value], line, column)
    return YNode(value, line, column)


def _at(where: Diagnostic, message: str) -> Diagnostic:
    return Diagnostic(where.file, where.line, where.column, message)


def _unwritten(key: str) -> str:
    return (f"blackboard key '{key}' is read before anything writes it (give it a value in 'blackboard:', "
            f"with --set {key}=..., or from an earlier node's output)")


def _suggest(word: str, known: list[str]) -> str:
    close = difflib.get_close_matches(word, known, n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _kind(value: Any) -> str:
    if value is None:
        return "nothing"
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list):
        return "a list"
    return f"{type(value).__name__} {_show(value)}"


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _expected(err: dict[str, Any]) -> str:
    """pydantic's message as what was expected: "Input should be a valid integer" -> "an integer"."""
    msg: str = err["msg"]
    for prefix in ("Input should be ", "Value error, "):
        if msg.startswith(prefix):
            msg = msg[len(prefix):]
    msg = msg.split(", unable to parse")[0]
    replacements = {"a valid number": "a number", "a valid integer": "an integer", "a valid boolean": "true or false",
                    "a valid string": "a string", "a valid dictionary": "a mapping", "a valid list": "a list"}
    msg = replacements.get(msg, msg)
    if msg.startswith(("greater", "less")):
        msg = "a value " + msg
    return msg
