"""A small, safe expression language for blackboard conditions.

``iou >= 0.8 and not (steps > 10)``, ``metrics.r_ca < 0.05``, ``keypoints['left_sleeve'][2] < 0.1``.
Parsed by hand into a tiny AST and evaluated by walking it: nothing reaches Python's
``eval``, names can only read blackboard values, attribute access refuses private names,
and only a handful of pure functions exist. Hand-written because the usual libraries either
wrap ``eval`` or cannot report the column of an error.
"""

from __future__ import annotations

import math
import operator
import re
from dataclasses import dataclass
from typing import Any, Callable

FUNCTIONS: dict[str, Callable[..., Any]] = {
    "abs": abs,
    "min": min,
    "max": max,
    "len": len,
    "round": round,
    "sqrt": math.sqrt,
}
LITERALS = {"true": True, "false": False, "null": None, "True": True, "False": False, "None": None}
KEYWORDS = {"and", "or", "not", "in"}


class ExpressionError(Exception):
    """A syntax or evaluation error, with the 0-based column inside the expression."""

    def __init__(self, message: str, column: int) -> None:
        super().__init__(message)
        self.message = message
        self.column = column

    def __reduce__(self):  # rebuilt from its own arguments when it crosses to another process
        return type(self), (self.message, self.column)


class MissingKey(ExpressionError):
    """A name in the expression is not (yet) on the blackboard."""


# ------------------------------------------------------------------------------ lexer
_TOKEN = re.compile(
    r"""
    (?P<ws>\s+)
  | (?P<number>(?:\d+\.\d*|\.\d+|\d+)(?:[eE][+-]?\d+)?)
  | (?P<string>'(?:[^'\\]|\\.)*'|"(?:[^"\\]|\\.)*")
  | (?P<name>[A-Za-z_][A-Za-z0-9_]*)
  | (?P<op>==|!=|<=|>=|[<>+\-*/%().\[\],])
    """,
    re.VERBOSE,
)


@dataclass(frozen=True)
class Token:
    kind: str  # number | string | name | op | end
    text: str
    column: int


def tokenize(source: str) -> list[Token]:
    tokens: list[Token] = []
    pos = 0
    while pos < len(source):
        match = _TOKEN.match(source, pos)
        if match is None:
            raise ExpressionError(f"unexpected character '{source[pos]}'", pos)
        kind = match.lastgroup or ""
        if kind != "ws":
            tokens.append(Token(kind, match.group(), pos))
        pos = match.end()
    tokens.append(Token("end", "", len(source)))
    return tokens


# -------------------------------------------------------------------------------- AST
@dataclass(frozen=True)
class Node:
    column: int


@dataclass(frozen=True)
class Literal(Node):
    value: Any


@dataclass(frozen=True)
class Name(Node):
    name: str


@dataclass(frozen=True)
class Attribute(Node):
    target: Node
    attr: str


@dataclass(frozen=True)
class Index(Node):
    target: Node
    index: Node


@dataclass(frozen=True)
class Call(Node):
    function: str
    args: tuple[Node, ...]


@dataclass(frozen=True)
class Unary(Node):
    op: str
    operand: Node


@dataclass(frozen=True)
class Binary(Node):
    op: str
    left: Node
    right: Node


@dataclass(frozen=True)
class Compare(Node):
    ops: tuple[str, ...]
    operands: tuple[Node, ...]


@dataclass(frozen=True)
class ListLiteral(Node):
    items: tuple[Node, ...]


# ----------------------------------------------------------------------------- parser
class _Parser:
    def __init__(self, source: str) -> None:
        self.tokens = tokenize(source)
        self.pos = 0

    @property
    def tok(self) -> Token:
        return self.tokens[self.pos]

    def take(self) -> Token:
        tok = self.tokens[self.pos]
        self.pos += 1
        return tok

    def accept(self, text: str) -> Token | None:
        if self.tok.text == text and self.tok.kind in ("op", "name"):
            return self.take()
        return None

    def expect(self, text: str, what: str) -> Token:
        tok = self.accept(text)
        if tok is None:
            raise ExpressionError(f"expected '{text}' {what}, found {self.describe(self.tok)}", self.tok.column)
        return tok

    @staticmethod
    def describe(tok: Token) -> str:
        return "end of expression" if tok.kind == "end" else f"'{tok.text}'"

    def parse(self) -> Node:
        if self.tok.kind == "end":
            raise ExpressionError("empty expression", 0)
        node = self.parse_or()
        if self.tok.kind != "end":
            raise ExpressionError(f"unexpected {self.describe(self.tok)} after a complete expression", self.tok.column)
        return node

    def parse_or(self) -> Node:
        node = self.parse_and()
        while (tok := self.accept("or")) is not None:
            node = Binary(tok.column, "or", node, self.parse_and())
        return node

    def parse_and(self) -> Node:
        node = self.parse_not()
        while (tok := self.accept("and")) is not None:
            node = Binary(tok.column, "and", node, self.parse_not())
        return node

    def parse_not(self) -> Node:
        if (tok := self.accept("not")) is not None:
            return Unary(tok.column, "not", self.parse_not())
        return self.parse_comparison()

    _COMPARE = ("==", "!=", "<", "<=", ">", ">=")

    def parse_comparison(self) -> Node:
        first = self.parse_arith()
        ops: list[str] = []
        operands = [first]
        while True:
            tok = self.tok
            if tok.kind == "op" and tok.text in self._COMPARE:
                self.take()
                ops.append(tok.text)
            elif tok.kind == "name" and tok.text == "in":
                self.take()
                ops.append("in")
            elif tok.kind == "name" and tok.text == "not" and self.tokens[self.pos + 1].text == "in":
                self.pos += 2
                ops.append("not in")
            else:
                break
            operands.append(self.parse_arith())
        if not ops:
            return first
        return Compare(first.column, tuple(ops), tuple(operands))

    def parse_arith(self) -> Node:
        node = self.parse_term()
        while self.tok.kind == "op" and self.tok.text in "+-":
            tok = self.take()
            node = Binary(tok.column, tok.text, node, self.parse_term())
        return node

    def parse_term(self) -> Node:
        node = self.parse_unary()
        while self.tok.kind == "op" and self.tok.text in ("*", "/", "%"):
            tok = self.take()
            node = Binary(tok.column, tok.text, node, self.parse_unary())
        return node

    def parse_unary(self) -> Node:
        if self.tok.kind == "op" and self.tok.text in "+-":
            tok = self.take()
            return Unary(tok.column, tok.text, self.parse_unary())
        return self.parse_postfix()

    def parse_postfix(self) -> Node:
        node = self.parse_atom()
        while True:
            if (tok := self.accept(".")) is not None:
                name = self.take()
                if name.kind != "name" or name.text in KEYWORDS:
                    raise ExpressionError(f"expected an attribute name after '.', found {self.describe(name)}", name.column)
                if name.text.startswith("_"):
                    raise ExpressionError(f"private attribute '{name.text}' is not accessible", name.column)
                node = Attribute(tok.column, node, name.text)
            elif (tok := self.accept("[")) is not None:
                index = self.parse_or()
                self.expect("]", "to close the index")
                node = Index(tok.column, node, index)
            else:
                return node

    def parse_atom(self) -> Node:
        tok = self.tok
        if tok.kind == "number":
            self.take()
            text = tok.text
            value: Any = float(text) if any(c in text for c in ".eE") else int(text)
            return Literal(tok.column, value)
        if tok.kind == "string":
            self.take()
            body = tok.text[1:-1]
            return Literal(tok.column, re.sub(r"\\(.)", r"\1", body))
        if tok.kind == "name":
            if tok.text in KEYWORDS:
                raise ExpressionError(f"expected a value, found '{tok.text}'", tok.column)
            self.take()
            if tok.text in LITERALS:
                return Literal(tok.column, LITERALS[tok.text])
            if self.tok.text == "(" and self.tok.kind == "op":
                if tok.text not in FUNCTIONS:
                    raise ExpressionError(
                        f"unknown function '{tok.text}' (available: {', '.join(sorted(FUNCTIONS))})", tok.column
                    )
                self.take()
                args: list[Node] = []
                if self.accept(")") is None:
                    args.append(self.parse_or())
                    while self.accept(",") is not None:
                        args.append(self.parse_or())
                    self.expect(")", "to close the call")
                return Call(tok.column, tok.text, tuple(args))
            return Name(tok.column, tok.text)
        if tok.kind == "op" and tok.text == "(":
            self.take()
            node = self.parse_or()
            self.expect(")", "to close '('")
            return node
        if tok.kind == "op" and tok.text == "[":
            self.take()
            items: list[Node] = []
            if self.accept("]") is None:
                items.append(self.parse_or())
                while self.accept(",") is not None:
                    items.append(self.parse_or())
                self.expect("]", "to close the list")
            return ListLiteral(tok.column, tuple(items))
        raise ExpressionError(f"expected a value, found {self.describe(tok)}", tok.column)


# ---------------------------------------------------------------------------- public
_BINARY: dict[str, Callable[[Any, Any], Any]] = {
    "+": operator.add,
    "-": operator.sub,
    "*": operator.mul,
    "/": operator.truediv,
    "%": operator.mod,
}
_COMPARE_FN: dict[str, Callable[[Any, Any], Any]] = {
    "==": operator.eq,
    "!=": operator.ne,
    "<": operator.lt,
    "<=": operator.le,
    ">": operator.gt,
    ">=": operator.ge,
    "in": lambda a, b: a in b,
    "not in": lambda a, b: a not in b,
}


class Expression:
    """A parsed condition. ``names`` are the blackboard keys it reads (with columns)."""

    def __init__(self, source: str) -> None:
        self.source = source
        self.tree = _Parser(source).parse()
        self.names: dict[str, int] = {}
        self._collect(self.tree)

    def _collect(self, node: Node) -> None:
        if isinstance(node, Name):
            self.names.setdefault(node.name, node.column)
        for child in vars(node).values():
            if isinstance(child, Node):
                self._collect(child)
            elif isinstance(child, tuple):
                for item in child:
                    if isinstance(item, Node):
                        self._collect(item)

    def evaluate(self, lookup: Callable[[str], Any]) -> Any:
        """Evaluate with ``lookup(name)`` giving a blackboard value (raise KeyError if absent)."""
        return self._eval(self.tree, lookup)

    def _eval(self, node: Node, lookup: Callable[[str], Any]) -> Any:
        try:
            return self._eval_inner(node, lookup)
        except ExpressionError:
            raise
        except KeyError as exc:
            if isinstance(node, Name):
                raise MissingKey(f"blackboard key '{node.name}' is not set", node.column) from None
            raise ExpressionError(f"no entry {exc} in the value", node.column) from None
        except (TypeError, ValueError, ZeroDivisionError, IndexError, AttributeError) as exc:
            raise ExpressionError(str(exc), node.column) from None

    def _eval_inner(self, node: Node, lookup: Callable[[str], Any]) -> Any:
        ev = self._eval
        if isinstance(node, Literal):
            return node.value
        if isinstance(node, Name):
            return lookup(node.name)
        if isinstance(node, Attribute):
            target = ev(node.target, lookup)
            if isinstance(target, dict):
                if node.attr not in target:
                    raise ExpressionError(f"no entry '{node.attr}' in the value", node.column)
                return target[node.attr]
            if not hasattr(target, node.attr):
                raise ExpressionError(f"{type(target).__name__} has no attribute '{node.attr}'", node.column)
            return getattr(target, node.attr)
        if isinstance(node, Index):
            return ev(node.target, lookup)[ev(node.index, lookup)]
        if isinstance(node, Call):
            return FUNCTIONS[node.function](*(ev(a, lookup) for a in node.args))
        if isinstance(node, ListLiteral):
            return [ev(item, lookup) for item in node.items]
        if isinstance(node, Unary):
            value = ev(node.operand, lookup)
            if node.op == "not":
                return not bool(value)
            return -value if node.op == "-" else +value
        if isinstance(node, Binary):
            left = ev(node.left, lookup)
            if node.op == "and":
                return ev(node.right, lookup) if bool(left) else left
            if node.op == "or":
                return left if bool(left) else ev(node.right, lookup)
            return _BINARY[node.op](left, ev(node.right, lookup))
        if isinstance(node, Compare):
            left = ev(node.operands[0], lookup)
            for op, operand in zip(node.ops, node.operands[1:]):
                right = ev(operand, lookup)
                if not bool(_COMPARE_FN[op](left, right)):
                    return False
                left = right
            return True
        raise ExpressionError("unsupported expression", node.column)  # unreachable by construction
