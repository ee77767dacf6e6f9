"""Parse constraint and property-expression strings (docs/language.md) into a syntax tree.

The tree keeps the position of every node inside its string so that the type checker can point
at the offending token; it knows nothing about models, fields or observations.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import lark
from lark import Lark, Token, Transformer, v_args

RELATIONS = (
    "before",
    "after",
    "meets",
    "met-by",
    "overlaps",
    "overlapped-by",
    "starts",
    "started-by",
    "during",
    "contains",
    "finishes",
    "finished-by",
    "equals",
)

_UNICODE_CMP = {"≤": "<=", "≥": ">=", "≠": "!="}

#: The tokens lark reports as expected, named the way a model author reads them.
_TOKEN_NAMES = {
    "CMP": "a comparison (< <= > >= == !=)",
    "NAME": "a name",
    "NUMBER": "a number",
    "INT": "an integer",
    "LPAR": "'('",
    "RPAR": "')'",
    "LSQB": "'['",
    "RSQB": "']'",
    "COMMA": "','",
    "DOT": "'.'",
    "MINUS": "'-'",
    "PLUS": "'+'",
    "STAR": "'*'",
    "SLASH": "'/'",
    "COLON": "':'",
    "UNIT": "a unit (steps, s, ms)",
    "ALLEN": "an Allen relation like [overlaps]",
    "_AND": "AND",
    "_OR": "OR",
    "_NOT": "NOT",
    "_ARC": ".Arc(",
    "_FUZZY": ".Fuzzy(",
    "$END": "the end of the text",
}


class SyntaxProblem(Exception):
    """A constraint string does not parse; `line`/`column` are 1-based inside the string."""

    def __init__(self, message: str, line: int, column: int):
        super().__init__(message)
        self.message = message
        self.line = line
        self.column = column


@dataclass(frozen=True)
class Node:
    line: int
    column: int


@dataclass(frozen=True)
class Num(Node):
    value: float
    unit: str | None  # "steps", "s", "ms" or None


@dataclass(frozen=True)
class Name(Node):
    name: str


@dataclass(frozen=True)
class Attr(Node):
    target: Node
    attr: str


@dataclass(frozen=True)
class Subscript(Node):
    target: Node
    index: tuple  # of int | slice


@dataclass(frozen=True)
class Call(Node):
    func: str
    args: tuple[Node, ...]


@dataclass(frozen=True)
class Vector(Node):
    items: tuple[Node, ...]


@dataclass(frozen=True)
class BinOp(Node):
    op: str  # + - * /
    left: Node
    right: Node


@dataclass(frozen=True)
class Neg(Node):
    operand: Node


@dataclass(frozen=True)
class Compare(Node):
    op: str  # < <= > >= == !=
    left: Node
    right: Node


@dataclass(frozen=True)
class Allen(Node):
    relation: str
    left: str
    right: str


@dataclass(frozen=True)
class Bound:
    op: str
    value: float


@dataclass(frozen=True)
class Trajectory(Node):
    instance: str
    arc: tuple[Bound, Bound, Bound] | None
    fuzzy: tuple[tuple[Bound, ...], ...] | None  # 26 entries of one or two bounds


@dataclass(frozen=True)
class Logic(Node):
    op: str  # and / or
    left: Node
    right: Node


@dataclass(frozen=True)
class Not(Node):
    operand: Node


def _pos(tok_or_tree) -> tuple[int, int]:
    if isinstance(tok_or_tree, Token):
        return tok_or_tree.line, tok_or_tree.column
    if isinstance(tok_or_tree, Node):
        return tok_or_tree.line, tok_or_tree.column
    meta = getattr(tok_or_tree, "meta", None)
    if meta is not None and not getattr(meta, "empty", True):
        return meta.line, meta.column
    return 1, 1


def _cmp(tok: Token) -> str:
    return _UNICODE_CMP.get(str(tok), str(tok))


def _meta_and_children(cls):
    """Each rule's callback below takes (meta, children). lark 1.x passes them in that order
    under v_args(meta=True), lark-parser 0.x (lark's old name, which the ROS 2 wheels require
    and which installs over lark's module) in the other; a tree carries both in either."""
    for name, method in list(vars(cls).items()):
        if callable(method) and not name.startswith("_"):
            setattr(cls, name, _from_tree(method))
    return v_args(tree=True)(cls)


def _from_tree(method):
    def callback(self, tree):
        return method(self, tree.meta, tree.children)

    return callback


@_meta_and_children
class _Build(Transformer):
    def number(self, meta, children):
        tok = children[0]
        unit = str(children[1]).lower() if len(children) > 1 and children[1] is not None else None
        return Num(tok.line, tok.column, float(tok), unit)  # (units are keywords: any case)

    def name(self, meta, children):
        tok = children[0]
        return Name(tok.line, tok.column, str(tok))

    def call(self, meta, children):
        tok = children[0]
        args = tuple(c for c in children[1:] if c is not None)
        return Call(tok.line, tok.column, str(tok), args)

    def vector(self, meta, children):
        line, col = _pos(meta)
        return Vector(line, col, tuple(children))

    def attribute(self, meta, children):
        target, tok = children
        return Attr(*_pos(target), target, str(tok))

    def subscript(self, meta, children):
        target, *index = children
        return Subscript(*_pos(target), target, tuple(index))

    def signed_int(self, meta, children):
        value = int(children[-1])
        return -value if len(children) == 2 else value

    def index_one(self, meta, children):
        return children[0]

    def index_slice(self, meta, children):
        start = stop = None
        seen_colon = False
        for c in children:
            if isinstance(c, Token) and c.type == "COLON":
                seen_colon = True
            elif seen_colon:
                stop = c
            else:
                start = c
        return slice(start, stop)

    def binop(self, meta, children):
        left, op, right = children
        return BinOp(*_pos(left), "-" if str(op) == "−" else str(op), left, right)

    def neg(self, meta, children):
        op, operand = children
        return Neg(op.line, op.column, operand)

    def compare(self, meta, children):
        left, op, right = children
        return Compare(*_pos(left), _cmp(op), left, right)

    def allen(self, meta, children):
        left, rel, right = children
        relation = str(rel).strip("[] \t").lower()
        return Allen(left.line, left.column, relation, str(left), str(right))

    def signed_number(self, meta, children):
        return -float(children[1]) if len(children) == 2 else float(children[0])

    def bound(self, meta, children):
        op, value = children
        return Bound(_cmp(op), value)

    def fbound(self, meta, children):
        return tuple(children)

    def fuzzy(self, meta, children):
        return ("fuzzy", tuple(children))

    def trajectory(self, meta, children):
        tok = children[0]
        rest = children[1:]
        fuzzy = None
        if rest and isinstance(rest[-1], tuple) and rest[-1][:1] == ("fuzzy",):
            fuzzy = rest[-1][1]
            rest = rest[:-1]
        arc = tuple(rest) if rest else None
        return Trajectory(tok.line, tok.column, str(tok), arc, fuzzy)

    def or_(self, meta, children):
        left, right = children
        return Logic(*_pos(left), "or", left, right)

    def and_(self, meta, children):
        left, right = children
        return Logic(*_pos(left), "and", left, right)

    def not_(self, meta, children):
        (operand,) = children
        line, col = _pos(meta)
        return Not(line, col, operand)


@lru_cache(maxsize=1)
def _parser() -> Lark:
    grammar = resources.files("cep_supervisor.lang").joinpath("grammar.lark").read_text("utf-8")
    return Lark(
        grammar,
        start=["constraint", "expression"],
        parser="lalr",
        lexer="contextual",
        propagate_positions=True,
        maybe_placeholders=True,
    )


def _expected(tokens) -> str:
    names = sorted({_TOKEN_NAMES.get(t, t) for t in tokens if not t.startswith("__")})
    if not names:
        return ""
    return "; expected " + (
        names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]
    )


def parse(text: str, start: str = "constraint") -> Node:
    """Parse `text` with the given start rule; raises SyntaxProblem with a position."""
    if not isinstance(text, str):
        raise SyntaxProblem("expected a string", 1, 1)
    if not text.strip():
        raise SyntaxProblem("the text is empty", 1, 1)
    try:
        tree = _parser().parse(text, start=start)
        _check_depth(tree)
        return _Build().transform(tree)
    except lark.exceptions.UnexpectedCharacters as exc:
        char = text[exc.pos_in_stream] if 0 <= exc.pos_in_stream < len(text) else "?"
        raise SyntaxProblem(
            f"unexpected character {char!r}{_expected(exc.allowed or ())}", exc.line, exc.column
        ) from None
    except lark.exceptions.UnexpectedToken as exc:
        tok = exc.token
        what = "the end of the text" if tok.type == "$END" else repr(str(tok))
        line = tok.line if tok.line is not None and tok.line > 0 else exc.line
        col = tok.column if tok.column is not None and tok.column > 0 else exc.column
        if tok.type == "$END":
            line, col = _end_position(text)
        elif tok.type == "NAME" and text[: tok.start_pos].rstrip().endswith("["):
            raise SyntaxProblem(
                f"unknown Allen relation {str(tok)!r}; expected one of {', '.join(RELATIONS)}",
                line,
                col,
            ) from None
        raise SyntaxProblem(f"unexpected {what}{_expected(exc.expected)}", line, col) from None
    except lark.exceptions.UnexpectedEOF as exc:
        line, col = _end_position(text)
        raise SyntaxProblem(
            f"unexpected end of the text{_expected(exc.expected)}", line, col
        ) from None
    except lark.exceptions.VisitError as exc:  # a transformer failure is a bad literal
        raise SyntaxProblem(f"malformed expression: {exc.orig_exc}", 1, 1) from None
    except lark.exceptions.LarkError as exc:
        raise SyntaxProblem(f"malformed expression: {exc}", 1, 1) from None


#: how deep an expression's syntax tree may nest (a hand-written one is far shallower);
#: deeper is an error at the place it goes past, before anything recurses over it
MAX_DEPTH = 100


def _check_depth(tree) -> None:
    """SyntaxProblem where the syntax tree nests deeper than MAX_DEPTH (walked without
    recursion: `-` repeated 20,000 times is an error with a position, not a crash)."""
    todo = [(tree, 1)]
    while todo:
        node, depth = todo.pop()
        if depth > MAX_DEPTH:
            line, column = _pos(node)
            raise SyntaxProblem(f"the expression nests deeper than {MAX_DEPTH} levels",
                                line or 1, column or 1)  # fmt: skip
        todo.extend((child, depth + 1) for child in getattr(node, "children", ()))


def _end_position(text: str) -> tuple[int, int]:
    lines = text.split("\n")
    return len(lines), len(lines[-1]) + 1
