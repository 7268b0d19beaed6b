"""Safe evaluator for profile expressions in s (and t) (docs/conventions.md section 4).

Grammar: numbers, the names s, t, pi, e, the operators + - * / ** (unary + -), comparisons
(< <= > >=, giving 0/1, for use inside ``where``), and the functions exp, log, sin, cos, tan,
sqrt, abs, min, max, where, heaviside. The string is parsed with :mod:`ast` and walked node
by node; nothing in it is ever executed as Python code, and any other construct (attribute
access, calls of other names, subscripts, lambdas, comprehensions, strings, ...) is rejected
with an :class:`InputError` naming the field.
"""

from __future__ import annotations

import ast
import math
from typing import Callable

import numpy as np

from warp_softarm.errors import InputError

_MAX_LENGTH = 2000
_MAX_POWER = 1e6

_FUNCTIONS: dict[str, tuple[Callable, int | tuple[int, int]]] = {
    "exp": (np.exp, 1),
    "log": (np.log, 1),
    "sin": (np.sin, 1),
    "cos": (np.cos, 1),
    "tan": (np.tan, 1),
    "sqrt": (np.sqrt, 1),
    "abs": (np.abs, 1),
    "min": (np.minimum, 2),
    "max": (np.maximum, 2),
    "where": (np.where, 3),
    "heaviside": (lambda x: np.heaviside(x, 1.0), 1),
}
_CONSTANTS = {"pi": math.pi, "e": math.e}
_VARIABLES = ("s", "t")

_BINARY = {
    ast.Add: np.add,
    ast.Sub: np.subtract,
    ast.Mult: np.multiply,
    ast.Div: np.divide,
    ast.Pow: np.power,
}
_COMPARE = {
    ast.Lt: np.less,
    ast.LtE: np.less_equal,
    ast.Gt: np.greater,
    ast.GtE: np.greater_equal,
}


class Expression:
    """A parsed, validated expression; call it with arrays ``s`` and ``t``.

    Args:
        text: the expression source.
        field: the config field it came from (for error messages).
        variables: the names allowed (default s and t).
    """

    def __init__(self, text: str, field: str, variables: tuple[str, ...] = _VARIABLES):
        if not isinstance(text, str):
            raise InputError(field, text, "expected an expression string")
        if len(text) > _MAX_LENGTH:
            raise InputError(field, text, f"expression longer than {_MAX_LENGTH} characters")
        self.text = text
        self.field = field
        self.variables = variables
        try:
            tree = ast.parse(text.strip(), mode="eval")
        except SyntaxError as exc:
            raise InputError(field, text, f"malformed expression ({exc.msg})") from None
        self._check(tree.body)
        self._tree = tree.body
        self.uses = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)} & set(variables)

    def _check(self, node: ast.AST) -> None:
        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                self._reject(f"constant {node.value!r} is not a number")
        elif isinstance(node, ast.Name):
            if node.id not in self.variables and node.id not in _CONSTANTS:
                allowed = ", ".join(self.variables + tuple(_CONSTANTS))
                self._reject(f"unknown name {node.id!r} (allowed: {allowed})")
        elif isinstance(node, ast.BinOp):
            if type(node.op) not in _BINARY:
                self._reject(f"operator {type(node.op).__name__} is not allowed")
            self._check(node.left)
            self._check(node.right)
        elif isinstance(node, ast.UnaryOp):
            if not isinstance(node.op, (ast.UAdd, ast.USub)):
                self._reject(f"unary operator {type(node.op).__name__} is not allowed")
            self._check(node.operand)
        elif isinstance(node, ast.Compare):
            for op in node.ops:
                if type(op) not in _COMPARE:
                    self._reject(f"comparison {type(op).__name__} is not allowed")
            self._check(node.left)
            for c in node.comparators:
                self._check(c)
        elif isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name) or node.func.id not in _FUNCTIONS:
                name = node.func.id if isinstance(node.func, ast.Name) else ast.unparse(node.func)[:40]
                allowed = ", ".join(_FUNCTIONS)
                self._reject(f"call of {name!r} is not allowed (functions: {allowed})")
            if node.keywords:
                self._reject("keyword arguments are not allowed")
            arity = _FUNCTIONS[node.func.id][1]
            if len(node.args) != arity:
                self._reject(f"{node.func.id} takes {arity} argument(s), got {len(node.args)}")
            for a in node.args:
                if isinstance(a, ast.Starred):
                    self._reject("starred arguments are not allowed")
                self._check(a)
        else:
            self._reject(f"{type(node).__name__} is not allowed in an expression")

    def _reject(self, reason: str):
        raise InputError(self.field, self.text, reason)

    def _eval(self, node: ast.AST, env: dict[str, np.ndarray]):
        if isinstance(node, ast.Constant):
            return float(node.value)
        if isinstance(node, ast.Name):
            return env[node.id] if node.id in env else _CONSTANTS[node.id]
        if isinstance(node, ast.BinOp):
            left = self._eval(node.left, env)
            right = self._eval(node.right, env)
            if isinstance(node.op, ast.Pow) and np.any(np.abs(right) > _MAX_POWER):
                self._reject(f"exponent larger than {_MAX_POWER:g}")
            return _BINARY[type(node.op)](left, right)
        if isinstance(node, ast.UnaryOp):
            v = self._eval(node.operand, env)
            return -v if isinstance(node.op, ast.USub) else +v
        if isinstance(node, ast.Compare):
            left = self._eval(node.left, env)
            result = None
            for op, comp in zip(node.ops, node.comparators):
                right = self._eval(comp, env)
                r = _COMPARE[type(op)](left, right)
                result = r if result is None else np.logical_and(result, r)
                left = right
            return np.asarray(result, dtype=np.float64)
        if isinstance(node, ast.Call):
            fn = _FUNCTIONS[node.func.id][0]
            args = [self._eval(a, env) for a in node.args]
            return fn(*args)
        raise AssertionError("unreachable: checked at parse time")

    def __call__(self, s=0.0, t=0.0) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
        shape = np.broadcast_shapes(s.shape, t.shape)
        with np.errstate(all="ignore"):
            value = self._eval(self._tree, {"s": s, "t": t})
        value = np.broadcast_to(np.asarray(value, dtype=np.float64), shape).copy()
        return value

    def evaluate(self, s=0.0, t=0.0, *, finite: bool = True) -> np.ndarray:
        """Evaluate; with ``finite`` reject NaN/inf results naming the field and the point."""
        value = self(s, t)
        if finite and not np.all(np.isfinite(value)):
            bad = np.flatnonzero(~np.isfinite(value.ravel()))[0]
            where = ""
            if np.ndim(s) and np.size(s) == value.size:
                where = f" at s = {np.ravel(s)[bad]:.6g}"
            raise InputError(self.field, self.text, f"evaluates to a non-finite value{where}")
        return value

    def __repr__(self) -> str:
        return f"Expression({self.text!r})"


def parse_expression(text, field: str, variables: tuple[str, ...] = _VARIABLES) -> Expression:
    """Parse ``text`` (a string, or a number turned into one) into an :class:`Expression`."""
    if isinstance(text, bool):
        raise InputError(field, text, "expected an expression string or a number")
    if isinstance(text, (int, float)):
        text = repr(float(text))
    return Expression(text, field, variables)
