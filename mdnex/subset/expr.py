"""A small, safe expression language over the ``episodes`` table.

Grammar (lowest precedence first)::

    expr  := or
    or    := and ('or' and)*
    and   := not ('and' not)*
    not   := 'not' not | cmp
    cmp   := sum [('<' | '<=' | '>' | '>=' | '==' | '!=' | 'in' | 'not' 'in') sum]
    sum   := prod (('+' | '-') prod)*
    prod  := unary (('*' | '/') unary)*
    unary := '-' unary | atom
    atom  := NUMBER | STRING | 'true' | 'false' | NAME | NAME '(' [expr (',' expr)*] ')'
           | '(' expr ')' | '[' [expr (',' expr)*] ']'

Names are columns of the episodes table (or aliases such as ``route_length`` for
``route_length_m``); every operation evaluates vectorised over all rows at once.
``'rain' in tags`` tests list membership, ``'boston' in location`` a substring,
``source in ['nuscenes', 'waymo']`` set membership. Nothing is passed to Python's ``eval``.
Errors raise :class:`MdnexError` with the position and a caret before the offending token.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from mdnex.errors import MdnexError

ALIASES: dict[str, str] = {
    "route_length": "route_length_m",
    "duration": "duration_s",
    "mean_speed": "mean_speed_mps",
    "max_speed": "max_speed_mps",
    "mean_curvature": "mean_abs_curvature_1pm",
    "max_curvature": "max_abs_curvature_1pm",
    "mean_abs_curvature": "mean_abs_curvature_1pm",
    "max_abs_curvature": "max_abs_curvature_1pm",
    "heading_change": "heading_change_rad",
    "frames": "n_frames",
}
"""Short names accepted for unit-suffixed columns."""

_TOKEN = re.compile(r"""
    (?P<ws>\s+)
  | (?P<number>(?:\d+\.\d*|\.\d+|\d+)(?:[eE][+-]?\d+)?)
  | (?P<string>'(?:[^'\\]|\\.)*'|"(?:[^"\\]|\\.)*")
  | (?P<name>[A-Za-z_][A-Za-z0-9_]*)
  | (?P<op><=|>=|==|!=|<|>|\+|-|\*|/|\(|\)|\[|\]|,)
""", re.VERBOSE)

_KEYWORDS = {"and", "or", "not", "in", "true", "false"}
_MAX_LEN = 4000
_MAX_DEPTH = 64
"""Nesting limit (parentheses, lists, unary chains): keeps the recursive parser off the stack limit."""


@dataclass(frozen=True)
class Token:
    kind: str      # number | string | name | op | kw | end
    text: str
    pos: int       # 0-based character offset in the source


@dataclass(frozen=True)
class Node:
    kind: str      # num | str | bool | col | list | call | unop | binop | logic | arith
    tok: Token
    value: Any = None
    args: tuple[Node, ...] = ()


def _fail(src: str, pos: int, what: str) -> MdnexError:
    marked = src[:pos] + "^" + src[pos:]
    return MdnexError("--where", f"{what} at position {pos + 1}: {marked}")


def tokenize(src: str) -> list[Token]:
    """Split ``src`` into tokens; an unknown character is an error at its position."""
    if len(src) > _MAX_LEN:
        raise MdnexError("--where", f"expression longer than {_MAX_LEN} characters")
    toks: list[Token] = []
    i = 0
    while i < len(src):
        m = _TOKEN.match(src, i)
        if not m:
            ch = src[i]
            what = "unterminated string" if ch in "'\"" else f"unexpected character {ch!r}"
            raise _fail(src, i, what)
        kind = m.lastgroup
        text = m.group()
        if kind == "name" and text in _KEYWORDS:
            kind = "kw"
        if kind != "ws":
            toks.append(Token(kind, text, i))
        i = m.end()
    toks.append(Token("end", "", len(src)))
    return toks


def _unquote(text: str) -> str:
    body = text[1:-1]
    return re.sub(r"\\(.)", r"\1", body)


class _Parser:
    """Recursive-descent parser producing a :class:`Node` tree."""

    def __init__(self, src: str):
        self.src = src
        self.toks = tokenize(src)
        self.i = 0
        self.depth = 0

    def _enter(self, tok: Token) -> None:
        self.depth += 1
        if self.depth > _MAX_DEPTH:
            raise _fail(self.src, tok.pos, f"nested deeper than {_MAX_DEPTH} levels")

    @property
    def tok(self) -> Token:
        return self.toks[self.i]

    def _take(self) -> Token:
        t = self.toks[self.i]
        self.i += 1
        return t

    def _is(self, text: str) -> bool:
        return self.tok.kind in ("op", "kw") and self.tok.text == text

    def _expect(self, text: str) -> Token:
        if not self._is(text):
            got = "end of expression" if self.tok.kind == "end" else f"{self.tok.text!r}"
            raise _fail(self.src, self.tok.pos, f"expected {text!r}, got {got}")
        return self._take()

    def parse(self) -> Node:
        if self.tok.kind == "end":
            raise _fail(self.src, 0, "empty expression")
        node = self._or()
        if self.tok.kind != "end":
            raise _fail(self.src, self.tok.pos, f"unexpected {self.tok.text!r}")
        return node

    # chains (a or b or c, a + b - c) become one n-ary node, so a long flat expression
    # never turns into a deep tree that evaluation would recurse through

    def _or(self) -> Node:
        args, toks = [self._and()], []
        while self._is("or"):
            toks.append(self._take())
            args.append(self._and())
        return args[0] if len(args) == 1 else Node("logic", toks[0], "or", tuple(args))

    def _and(self) -> Node:
        args, toks = [self._not()], []
        while self._is("and"):
            toks.append(self._take())
            args.append(self._not())
        return args[0] if len(args) == 1 else Node("logic", toks[0], "and", tuple(args))

    def _not(self) -> Node:
        if self._is("not"):
            t = self._take()
            self._enter(t)
            node = Node("unop", t, "not", (self._not(),))
            self.depth -= 1
            return node
        return self._cmp()

    def _cmp(self) -> Node:
        node = self._sum()
        if self.tok.kind == "op" and self.tok.text in ("<", "<=", ">", ">=", "==", "!="):
            t = self._take()
            node = Node("binop", t, t.text, (node, self._sum()))
        elif self._is("in"):
            t = self._take()
            node = Node("binop", t, "in", (node, self._sum()))
        elif self._is("not") and self.toks[self.i + 1].kind == "kw" and self.toks[self.i + 1].text == "in":
            t = self._take()
            self._take()
            node = Node("binop", t, "not in", (node, self._sum()))
        if self.tok.kind == "op" and self.tok.text in ("<", "<=", ">", ">=", "==", "!="):
            raise _fail(self.src, self.tok.pos, "chained comparison; join the comparisons with 'and'")
        return node

    def _chain(self, ops: tuple[str, ...], operand) -> Node:
        args, toks = [operand()], []
        while self.tok.kind == "op" and self.tok.text in ops:
            toks.append(self._take())
            args.append(operand())
        return args[0] if len(args) == 1 else Node("arith", toks[0], tuple(toks), tuple(args))

    def _sum(self) -> Node:
        return self._chain(("+", "-"), self._prod)

    def _prod(self) -> Node:
        return self._chain(("*", "/"), self._unary)

    def _unary(self) -> Node:
        if self._is("-"):
            t = self._take()
            self._enter(t)
            node = Node("unop", t, "neg", (self._unary(),))
            self.depth -= 1
            return node
        return self._atom()

    def _items(self, close: str) -> tuple[Node, ...]:
        items: list[Node] = []
        if not self._is(close):
            items.append(self._or())
            while self._is(","):
                self._take()
                items.append(self._or())
        self._expect(close)
        return tuple(items)

    def _atom(self) -> Node:
        t = self.tok
        if t.kind == "number":
            self._take()
            return Node("num", t, float(t.text))
        if t.kind == "string":
            self._take()
            return Node("str", t, _unquote(t.text))
        if t.kind == "kw" and t.text in ("true", "false"):
            self._take()
            return Node("bool", t, t.text == "true")
        if t.kind == "name":
            self._take()
            if self._is("("):
                self._enter(self._take())
                node = Node("call", t, t.text, self._items(")"))
                self.depth -= 1
                return node
            return Node("col", t, t.text)
        if self._is("("):
            self._enter(self._take())
            node = self._or()
            self._expect(")")
            self.depth -= 1
            return node
        if self._is("["):
            self._enter(self._take())
            node = Node("list", t, None, self._items("]"))
            self.depth -= 1
            return node
        what = "unexpected end of expression" if t.kind == "end" else f"unexpected {t.text!r}"
        raise _fail(self.src, t.pos, what)


def parse(src: str) -> Node:
    """Parse ``src`` into a syntax tree (no column lookup yet)."""
    return _Parser(src).parse()


# --- evaluation -----------------------------------------------------------------------------
# A value is ("scalar", python value), ("list", tuple of scalars) or one of the column kinds
# ("num" float64 array, "bool" bool array, "str" object array, "lists" object array of lists).


def _column_kind(s: pd.Series) -> str:
    if pd.api.types.is_bool_dtype(s.dtype):
        return "bool"
    if pd.api.types.is_numeric_dtype(s.dtype):
        return "num"
    present = s.dropna()
    if len(present) and isinstance(present.iloc[0], (list, tuple, np.ndarray)):
        return "lists"
    # a nullable boolean column arrives as object dtype (True / False / None)
    if len(present) and present.map(lambda v: isinstance(v, (bool, np.bool_))).all():
        return "bool"
    return "str"


class Evaluator:
    """Evaluate a parsed expression vectorised over ``df`` (one boolean per row)."""

    def __init__(self, src: str, df: pd.DataFrame):
        self.src = src
        self.df = df
        self.n = len(df)
        self._cache: dict[str, tuple[str, Any]] = {}

    def err(self, node: Node, what: str) -> MdnexError:
        return _fail(self.src, node.tok.pos, what)

    def column(self, node: Node) -> tuple[str, Any]:
        name = ALIASES.get(node.value, node.value)
        if name in self._cache:
            return self._cache[name]
        # underscore columns are internal bookkeeping (e.g. where a merged episode lives)
        if name.startswith("_") or name not in self.df.columns:
            known = sorted({c for c in self.df.columns if not c.startswith("_")} | set(ALIASES))
            close = [k for k in known if k.startswith(node.value[:4])][:4]
            hint = f" (did you mean {' or '.join(close)})" if close else ""
            raise self.err(node, f"unknown column {node.value!r}{hint}")
        s = self.df[name]
        kind = _column_kind(s)
        if kind == "bool":
            val = s.astype(object).where(s.notna(), False).to_numpy(dtype=bool)
        elif kind == "num":
            val = s.to_numpy(dtype=np.float64, na_value=np.nan)
        elif kind == "lists":
            val = s.to_numpy(dtype=object)
        else:
            val = s.astype(object).where(s.notna(), None).to_numpy(dtype=object)
        out = (kind, val)
        self._cache[name] = out
        return out

    def run(self) -> np.ndarray:
        """Return a (N,) bool mask."""
        tree = parse(self.src)
        kind, val = self.eval(tree)
        if kind == "scalar" and isinstance(val, bool):
            return np.full(self.n, val, dtype=bool)
        if kind != "bool":
            raise self.err(tree, "the expression must be a condition (true/false per episode)")
        return np.asarray(val, dtype=bool)

    def eval(self, node: Node) -> tuple[str, Any]:
        k = node.kind
        if k == "num" or k == "str" or k == "bool":
            return "scalar", node.value
        if k == "col":
            return self.column(node)
        if k == "list":
            items = []
            for a in node.args:
                ak, av = self.eval(a)
                if ak != "scalar":
                    raise self.err(a, "list items must be constants")
                items.append(av)
            return "list", tuple(items)
        if k == "call":
            return self._call(node)
        if k == "unop":
            return self._unop(node)
        if k == "logic":
            return self._logic(node)
        if k == "arith":
            return self._arith(node)
        return self._binop(node)

    # -- helpers -------------------------------------------------------------------------------
    def _as_bool(self, node: Node, v: tuple[str, Any]) -> np.ndarray | bool:
        kind, val = v
        if kind == "bool":
            return val
        if kind == "scalar" and isinstance(val, bool):
            return val
        raise self.err(node, "expected a condition")

    def _as_num(self, node: Node, v: tuple[str, Any]) -> np.ndarray | float:
        kind, val = v
        if kind == "num":
            return val
        if kind == "scalar" and isinstance(val, (int, float)) and not isinstance(val, bool):
            return float(val)
        raise self.err(node, "expected a number")

    def _unop(self, node: Node) -> tuple[str, Any]:
        arg = node.args[0]
        v = self.eval(arg)
        if node.value == "not":
            b = self._as_bool(arg, v)
            return ("scalar", not b) if isinstance(b, bool) else ("bool", ~b)
        x = self._as_num(arg, v)
        return ("scalar", -x) if isinstance(x, float) else ("num", -x)

    def _logic(self, node: Node) -> tuple[str, Any]:
        acc = self._as_bool(node.args[0], self.eval(node.args[0]))
        for arg in node.args[1:]:
            y = self._as_bool(arg, self.eval(arg))
            acc = (acc & y) if node.value == "and" else (acc | y)
        return ("scalar", bool(acc)) if isinstance(acc, (bool, np.bool_)) else ("bool", acc)

    def _arith(self, node: Node) -> tuple[str, Any]:
        fns = {"+": np.add, "-": np.subtract, "*": np.multiply, "/": np.true_divide}
        acc = self._as_num(node.args[0], self.eval(node.args[0]))
        for tok, arg in zip(node.value, node.args[1:]):
            y = self._as_num(arg, self.eval(arg))
            with np.errstate(divide="ignore", invalid="ignore"):
                acc = fns[tok.text](acc, y)
        return ("scalar", float(acc)) if np.ndim(acc) == 0 else ("num", acc)

    def _binop(self, node: Node) -> tuple[str, Any]:
        op = node.value
        a_node, b_node = node.args
        a, b = self.eval(a_node), self.eval(b_node)
        if op in ("in", "not in"):
            r = self._membership(node, a_node, a, b_node, b)
            return ("bool", ~r) if op == "not in" else ("bool", r)
        return self._compare(node, op, a_node, a, b_node, b)

    def _membership(self, node: Node, a_node: Node, a, b_node: Node, b) -> np.ndarray:
        ak, av = a
        bk, bv = b
        if bk == "lists" and ak == "scalar":
            return self._list_contains(bv, av)
        if bk == "str" and ak == "scalar":
            if not isinstance(av, str):
                raise self.err(a_node, "expected a string to search for")
            s = pd.Series(bv, dtype=object)
            return s.str.contains(av, regex=False).fillna(False).to_numpy(dtype=bool)
        if bk == "list" and ak in ("str", "num", "bool"):
            return pd.Series(av).isin(list(bv)).to_numpy(dtype=bool)
        if bk == "list" and ak == "scalar":
            return np.full(self.n, av in bv, dtype=bool)
        if bk == "lists" and ak == "list":
            # every listed item must be present
            out = np.ones(self.n, dtype=bool)
            for item in av:
                out &= self._list_contains(bv, item)
            return out
        raise self.err(node, "'in' needs a value on the left and a list, tag column or text column on the right")

    def _list_contains(self, lists: np.ndarray, item: Any) -> np.ndarray:
        s = pd.Series(lists, dtype=object).explode()
        hit = (s == item).fillna(False).to_numpy(dtype=bool)
        pos = np.asarray(s.index, dtype=np.int64)
        out = np.zeros(self.n, dtype=bool)
        np.logical_or.at(out, pos[hit], True)
        return out

    def _compare(self, node: Node, op: str, a_node: Node, a, b_node: Node, b) -> tuple[str, Any]:
        ak, av = a
        bk, bv = b
        kinds = {ak, bk}
        if "lists" in kinds or "list" in kinds:
            raise self.err(node, f"cannot compare a list with {op!r}; use 'in'")
        fn: Callable = {"<": np.less, "<=": np.less_equal, ">": np.greater, ">=": np.greater_equal,
                        "==": np.equal, "!=": np.not_equal}[op]

        def is_text(kind, val):
            return kind == "str" or (kind == "scalar" and isinstance(val, str))

        def is_flag(kind, val):
            return kind == "bool" or (kind == "scalar" and isinstance(val, bool))

        if is_text(ak, av) or is_text(bk, bv):
            if not (is_text(ak, av) and is_text(bk, bv)):
                raise self.err(node, "cannot compare text with a non-text value")
            if op not in ("==", "!="):
                raise self.err(node, f"text supports only == and !=, not {op!r}")
            x = pd.Series(av, dtype=object) if ak == "str" else av
            y = pd.Series(bv, dtype=object) if bk == "str" else bv
            if ak == "scalar" and bk == "scalar":
                return "scalar", bool(fn(x, y))
            r = (x == y) if op == "==" else (x != y)
            r = pd.Series(r).fillna(op == "!=").to_numpy(dtype=bool)
            return "bool", r
        if is_flag(ak, av) or is_flag(bk, bv):
            if not (is_flag(ak, av) and is_flag(bk, bv)):
                raise self.err(node, "cannot compare a true/false value with a number")
            if op not in ("==", "!="):
                raise self.err(node, f"true/false supports only == and !=, not {op!r}")
            r = fn(av, bv)
            return ("scalar", bool(r)) if np.ndim(r) == 0 else ("bool", np.asarray(r, dtype=bool))
        x, y = self._as_num(a_node, a), self._as_num(b_node, b)
        with np.errstate(invalid="ignore"):
            r = fn(x, y)
        # NaN (a missing statistic) satisfies no ordering and equals nothing
        return ("scalar", bool(r)) if np.ndim(r) == 0 else ("bool", np.asarray(r, dtype=bool))

    def _call(self, node: Node) -> tuple[str, Any]:
        name = node.value
        spec = FUNCTIONS.get(name)
        if spec is None:
            raise self.err(node, f"unknown function {name!r} (known: {', '.join(sorted(FUNCTIONS))})")
        nargs, fn = spec
        if len(node.args) != nargs:
            raise self.err(node, f"{name}() takes {nargs} argument{'s' if nargs != 1 else ''}, got {len(node.args)}")
        return fn(self, node, [self.eval(a) for a in node.args])


def _fn_abs(ev: Evaluator, node: Node, args):
    x = ev._as_num(node.args[0], args[0])
    return ("scalar", abs(x)) if isinstance(x, float) else ("num", np.abs(x))


def _fn_len(ev: Evaluator, node: Node, args):
    kind, val = args[0]
    if kind == "lists":
        return "num", pd.Series(val, dtype=object).map(lambda v: 0 if v is None else len(v)).to_numpy(np.float64)
    if kind == "str":
        return "num", pd.Series(val, dtype=object).str.len().to_numpy(np.float64, na_value=0.0)
    raise ev.err(node.args[0], "len() needs a tag column or a text column")


def _fn_isnull(ev: Evaluator, node: Node, args):
    kind, val = args[0]
    if kind == "num":
        return "bool", np.isnan(val)
    if kind in ("str", "lists"):
        return "bool", pd.isna(pd.Series(val, dtype=object)).to_numpy(dtype=bool)
    if kind == "bool":
        return "bool", np.zeros(ev.n, dtype=bool)
    raise ev.err(node.args[0], "isnull() needs a column")


def _text_fn(method: str):
    def fn(ev: Evaluator, node: Node, args):
        kind, val = args[0]
        pk, pv = args[1]
        if kind != "str":
            raise ev.err(node.args[0], f"{node.value}() needs a text column first")
        if pk != "scalar" or not isinstance(pv, str):
            raise ev.err(node.args[1], f"{node.value}() needs a quoted text second")
        s = pd.Series(val, dtype=object).str
        r = getattr(s, method)(pv) if method != "contains" else s.contains(pv, regex=False)
        return "bool", pd.Series(r).fillna(False).to_numpy(dtype=bool)
    return fn


FUNCTIONS: dict[str, tuple[int, Callable]] = {
    "abs": (1, _fn_abs),
    "len": (1, _fn_len),
    "isnull": (1, _fn_isnull),
    "startswith": (2, _text_fn("startswith")),
    "endswith": (2, _text_fn("endswith")),
    "contains": (2, _text_fn("contains")),
}


def evaluate(src: str, df: pd.DataFrame) -> np.ndarray:
    """(N,) bool mask of the rows of ``df`` where expression ``src`` holds."""
    return Evaluator(src, df).run()


def check(src: str, columns: list[str]) -> None:
    """Parse ``src`` and resolve its column names against ``columns`` without data."""
    tree = parse(src)
    stack = [tree]
    cols = set(columns)
    while stack:
        n = stack.pop()
        if n.kind == "col" and ALIASES.get(n.value, n.value) not in cols:
            raise _fail(src, n.tok.pos, f"unknown column {n.value!r}")
        stack.extend(n.args)
