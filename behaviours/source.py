"""Safe YAML reading that remembers where every value came from.

PyYAML's SafeLoader forgets positions once it builds Python objects, and the tree format's
errors must point at a line and column, so this module composes the YAML node graph and
converts it into :class:`YNode` values that keep their marks. It also refuses what a tree
file never needs and an attacker might use: tags, anchors/aliases, huge files.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from funnels.behaviours.errors import Diagnostic, TreeError

MAX_FILE_BYTES = 1 << 20  # tree files are hand-written; anything this big is a mistake


@dataclass
class YNode:
    """A YAML value with its 1-based position. Mappings hold ``{key: YNode}`` and the
    keys' own positions in ``key_marks``; sequences hold ``[YNode]``."""

    value: Any
    line: int
    column: int
    key_marks: dict[str, tuple[int, int]] = field(default_factory=dict)
    style: str | None = None  # scalar quoting: None (plain), "'", '"', "|", ">"

    def plain(self) -> Any:
        """The value as plain Python data (dicts, lists, scalars)."""
        if isinstance(self.value, dict):
            return {k: v.plain() for k, v in self.value.items()}
        if isinstance(self.value, list):
            return [v.plain() for v in self.value]
        return self.value

    def at(self, loc: tuple[Any, ...]) -> tuple[int, int]:
        """The position of the value at a pydantic-style ``loc`` path, as deep as it goes."""
        return self._walk(loc)[1]

    def depth(self, loc: tuple[Any, ...]) -> int:
        """How many leading parts of ``loc`` this value holds."""
        return self._walk(loc)[0]

    def _walk(self, loc: tuple[Any, ...]) -> tuple[int, tuple[int, int]]:
        node: YNode = self
        pos = (self.line, self.column)
        n = 0
        for part in loc:
            if isinstance(node.value, dict) and isinstance(part, str) and part in node.value:
                node = node.value[part]
            elif isinstance(node.value, list) and isinstance(part, int) and part < len(node.value):
                node = node.value[part]
            else:
                break
            pos, n = (node.line, node.column), n + 1
        return n, pos


_STANDARD_TAG_PREFIX = "tag:yaml.org,2002:"
_PLAIN_TAGS = {
    _STANDARD_TAG_PREFIX + t
    for t in ("str", "int", "float", "bool", "null", "map", "seq", "timestamp")
}


def read_yaml(path: Path, display: str) -> YNode:
    """Read ``path`` as one YAML document of plain data, with positions.

    Raises:
        TreeError: for unreadable files, non-UTF-8 bytes, syntax errors, tabs, tags,
            anchors/aliases, duplicate keys, and files over :data:`MAX_FILE_BYTES`.
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise TreeError([Diagnostic(display, 1, 1, "file not found")]) from None
    except OSError as exc:
        raise TreeError([Diagnostic(display, 1, 1, f"cannot read file: {exc.strerror}")]) from None
    return parse_yaml(data, display)


def parse_yaml(data: bytes, display: str) -> YNode:
    """Parse YAML bytes (see :func:`read_yaml`)."""
    if len(data) > MAX_FILE_BYTES:
        raise TreeError(
            [Diagnostic(display, 1, 1, f"file is {len(data)} bytes; tree files are limited to {MAX_FILE_BYTES}")]
        )
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        column = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise TreeError(
            [Diagnostic(display, line, column, f"file is not UTF-8 text (byte 0x{data[exc.start]:02x})")]
        ) from None
    if text.startswith("\ufeff"):
        text = text[1:]
    _check_events(text, display)
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as exc:
        raise TreeError([_yaml_diagnostic(exc, display)]) from None
    if node is None:
        raise TreeError([Diagnostic(display, 1, 1, "file is empty; expected a mapping with 'name' and 'root'")])
    return _convert(node, display)


def _check_events(text: str, display: str) -> None:
    """Refuse anchors, aliases and explicit tags before anything is built from them."""
    try:
        for event in yaml.parse(text, Loader=yaml.SafeLoader):
            mark = event.start_mark
            if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None):
                raise TreeError(
                    [Diagnostic(display, mark.line + 1, mark.column + 1,
                                "anchors and aliases (& and *) are not allowed in tree files; "
                                "use a subtree to reuse a part")]
                )
            tag = getattr(event, "tag", None)
            if tag is not None and tag != "!" and tag not in _PLAIN_TAGS:
                raise TreeError(
                    [Diagnostic(display, mark.line + 1, mark.column + 1,
                                f"YAML tags are not allowed in tree files (found '{tag}')")]
                )
    except yaml.YAMLError as exc:
        raise TreeError([_yaml_diagnostic(exc, display)]) from None


def _yaml_diagnostic(exc: yaml.YAMLError, display: str) -> Diagnostic:
    mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
    line, column = (mark.line + 1, mark.column + 1) if mark else (1, 1)
    problem = getattr(exc, "problem", None) or str(exc)
    if "'\\t'" in problem or "\t" in problem:
        return Diagnostic(display, line, column, "tab character found; indent YAML with spaces")
    context = getattr(exc, "context", None)
    message = f"YAML syntax error: {problem}" + (f" ({context})" if context else "")
    return Diagnostic(display, line, column, message)


_SCALARS = yaml.SafeLoader("")  # only its scalar constructors are used


def _convert(node: yaml.Node, display: str) -> YNode:
    line, column = node.start_mark.line + 1, node.start_mark.column + 1
    if isinstance(node, yaml.MappingNode):
        out: dict[str, YNode] = {}
        marks: dict[str, tuple[int, int]] = {}
        for key_node, value_node in node.value:
            kline, kcol = key_node.start_mark.line + 1, key_node.start_mark.column + 1
            try:
                key = _SCALARS.construct_object(key_node) if isinstance(key_node, yaml.ScalarNode) else None
            except yaml.YAMLError:  # e.g. a bare '=' key, PyYAML's 'value' tag
                key = None
            if key is None or isinstance(key, (dict, list)):
                raise TreeError([Diagnostic(display, kline, kcol, "mapping keys must be plain strings")])
            key = str(key)
            if key in out:
                first = marks[key]
                raise TreeError(
                    [Diagnostic(display, kline, kcol, f"duplicate key '{key}' (first defined at line {first[0]})")]
                )
            out[key] = _convert(value_node, display)
            marks[key] = (kline, kcol)
        return YNode(out, line, column, marks)
    if isinstance(node, yaml.SequenceNode):
        return YNode([_convert(item, display) for item in node.value], line, column)
    try:
        value = _SCALARS.construct_object(node)
    except yaml.YAMLError as exc:
        raise TreeError([_yaml_diagnostic(exc, display)]) from None
    return YNode(value, line, column, style=node.style)
