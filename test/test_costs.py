"""Costs and the safe expression language: exact derivatives, bounds, and rejections.

Reference values are hand-derived closed forms (not the code under test), so a
wrong chain rule or a wrong rewrite shows up as a numeric mismatch.
"""
import builtins
import math
import random

import numpy as np
import pytest

from passcoord_ros.core.costs import ExpressionCost, QuadraticCost, make_cost
from passcoord_ros.core.errors import ModelError
from passcoord_ros.core.expression import Expression

F1 = "(y+3)**2"
F2 = "y**2*log(1+y**2)+(y+1)**2"
F3 = "log(exp(-0.1*y)+exp(0.3*y))+y**2"
F4 = "y**2/(25*sqrt(y**2+1))+(y-3)**2"


def f1_ref(y):
    return (y + 3) ** 2, 2 * (y + 3), 2.0


def f2_ref(y):
    q = 1 + y * y
    return (y * y * math.log(q) + (y + 1) ** 2,
            2 * y * math.log(q) + 2 * y ** 3 / q + 2 * (y + 1),
            2 * math.log(q) + 4 * y * y / q + (6 * y * y + 2 * y ** 4) / q ** 2 + 2)


def f3_ref(y):
    """Naive closed form; only valid where exp does not overflow (|y| < ~2000)."""
    a, b = math.exp(-0.1 * y), math.exp(0.3 * y)
    s = b / (a + b)  # weight of the 0.3y term
    return math.log(a + b) + y * y, -0.1 + 0.4 * s + 2 * y, 0.16 * s * (1 - s) + 2


def f4_ref(y):
    q = y * y + 1
    return (y * y / (25 * math.sqrt(q)) + (y - 3) ** 2,
            y * (y * y + 2) / (25 * q ** 1.5) + 2 * (y - 3),
            (2 - y * y) / (25 * q ** 2.5) + 2)


POINTS = [-40.0, -7.3, -3.0, -1.0, -0.5, -1e-3, 0.0, 1e-3, 0.25, 1.0, 2.0, math.pi, 9.9, 33.0]


@pytest.mark.parametrize("text,ref", [(F1, f1_ref), (F2, f2_ref), (F3, f3_ref), (F4, f4_ref)])
def test_paper_costs_match_closed_forms(text, ref):
    cost = make_cost({"type": "expression", "expr": text})
    for y in POINTS:
        want = ref(y)
        got = (cost.value(y), cost.grad(y), cost.hess(y))
        assert all(type(g) is float for g in got)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12, err_msg=f"{text} at y={y}")
    # The array path agrees with the scalar path.
    arr = cost.expression.derivatives(np.array(POINTS))
    for k, y in enumerate(POINTS):
        np.testing.assert_allclose([p[k] for p in arr], ref(y), rtol=1e-12, atol=1e-12)


def test_f3_is_stable_where_the_naive_form_overflows():
    expr = Expression.parse(F3)
    assert "logaddexp" in str(expr.tree) and "exp(" not in str(expr.tree).replace("logaddexp", "")
    with pytest.raises(OverflowError):
        math.exp(0.3 * 1e4)  # the naive formula cannot be evaluated at y = 1e4
    for y in (1000.0, 1e4, 1e6):
        f, d, dd = expr.derivatives(y)
        # log(e^{-0.1y} + e^{0.3y}) = 0.3y + log1p(e^{-0.4y}); the correction is < 1e-170.
        assert f == pytest.approx(0.3 * y + y * y, rel=1e-15)
        assert d == pytest.approx(0.3 + 2 * y, rel=1e-15)
        assert dd == pytest.approx(2.0, rel=1e-15)
        f, d, dd = expr.derivatives(-y)
        assert f == pytest.approx(0.1 * y + y * y, rel=1e-15)
        assert d == pytest.approx(-0.1 - 2 * y, rel=1e-15)
        assert dd == pytest.approx(2.0, rel=1e-15)
    vals = expr.derivatives(np.array([-1000.0, 1000.0]))
    assert np.all(np.isfinite(vals))


def test_log1p_rewrite_and_rendering():
    assert str(Expression.parse("log(1+y**2)").tree) == "log1p(y**2)"
    assert str(Expression.parse("log(y**2 + 1)").tree) == "log1p(y**2)"
    assert str(Expression.parse("log(1 + exp(y))").tree) == "logaddexp(y, 0)"
    # rendered trees parse back to the same tree
    for text in (F1, F2, F3, F4, "-y**2 + (-y)**3 - 2**-y", "-(y+1)*2/(3-y)"):
        tree = Expression.parse(text).tree
        assert Expression.parse(str(tree)).tree == tree


def test_constant_folding():
    assert str(Expression.parse("(2*3 + 4)*y + 2**3").tree) == "10*y + 8"
    assert Expression.parse("-(-2)").tree == Expression.parse("2").tree


def test_scalar_fast_path_degrades_to_ieee_results():
    f, d, dd = Expression.parse("sqrt(y)").derivatives(-1.0)
    assert math.isnan(f)
    assert Expression.parse("1/y").derivatives(0.0)[0] == math.inf
    assert Expression.parse("log(y)").derivatives(0.0)[0] == -math.inf
    assert Expression.parse("exp(y)").derivatives(1000.0) == (math.inf, math.inf, math.inf)
    # integer powers of negative numbers are fine, fractional ones are nan
    assert Expression.parse("y**3").derivatives(-2.0) == (-8.0, 12.0, -12.0)
    assert Expression.parse("y**-1").derivatives(-2.0) == (-0.5, -0.25, -0.25)
    assert math.isnan(Expression.parse("y**0.5").derivatives(-2.0)[0])


def test_array_shapes():
    e = Expression.parse("y**2 + 1")
    f, d, dd = e.derivatives(np.zeros((2, 3)))
    assert f.shape == d.shape == dd.shape == (2, 3)
    assert np.all(dd == 2.0)
    assert isinstance(e(1.5), float) and e(1.5) == 3.25
    assert repr(e) == "Expression.parse('y**2 + 1')"


def _random_expr(rng: random.Random, depth: int) -> str:
    if depth == 0 or rng.random() < 0.2:
        return "y" if rng.random() < 0.6 else f"{rng.uniform(0.2, 2.0):.3f}"
    u = _random_expr(rng, depth - 1)
    v = _random_expr(rng, depth - 1)
    return rng.choice([
        f"({u} + {v})", f"({u} - {v})", f"({u} * {v})", f"({u} / (1 + ({v})**2))",
        f"({u})**2", f"({u})**3", f"(1 + ({u})**2)**(0.5*{v})", f"exp(0.3*{u})",
        f"log(1 + ({u})**2)", f"sqrt(({u})**2 + 1)", f"sin({u})", f"cos({u})",
        f"tanh({u})", f"logaddexp({u}, -{v})", f"log(exp({u}) + exp({v}))", f"-{u}",
    ])


def test_random_expressions_match_central_differences():
    rng = random.Random(20240531)
    ys = np.linspace(-1.2, 1.3, 11)
    h = 1e-5
    checked = 0
    for _ in range(150):
        e = Expression.parse(_random_expr(rng, 3))
        f, d, dd = e.derivatives(ys)
        fp, dp, _ = e.derivatives(ys + h)
        fm, dm, _ = e.derivatives(ys - h)
        ok = np.isfinite(f + d + dd + fp + fm) & (np.abs(f) < 1e6)
        scale = 1 + np.abs(f) + np.abs(d) + np.abs(dd)
        assert np.all(np.abs(d - (fp - fm) / (2 * h))[ok] <= 1e-5 * scale[ok]), e.text
        assert np.all(np.abs(dd - (dp - dm) / (2 * h))[ok] <= 1e-5 * scale[ok]), e.text
        for k in np.flatnonzero(ok)[:3]:  # scalar fast path == array path
            np.testing.assert_allclose(e.derivatives(float(ys[k])), (f[k], d[k], dd[k]),
                                       rtol=1e-13, atol=1e-13)
        checked += int(ok.sum())
    assert checked > 1000


def test_parsing_never_evaluates(monkeypatch, tmp_path):
    def forbidden(*_args, **_kw):
        raise AssertionError("eval/exec must not be called")
    monkeypatch.setattr(builtins, "eval", forbidden)
    monkeypatch.setattr(builtins, "exec", forbidden)
    target = tmp_path / "pwned"
    with pytest.raises(ModelError):
        Expression.parse(f"__import__('os').system('touch {target}')")
    assert not target.exists()
    assert Expression.parse(F3).derivatives(0.0)[2] == pytest.approx(2.04)


# --------------------------------------------------------------------------- curvature

def test_quadratic_cost():
    c = make_cost({"type": "quadratic", "a": 0.1, "b": -0.05, "c": 1.0})
    assert isinstance(c, QuadraticCost) and c.kind == "quadratic"
    assert c.curvature_bounds() == (0.2, 0.2)
    assert c.value(2.0) == pytest.approx(0.4 - 0.1 + 1.0)
    assert c.grad(2.0) == pytest.approx(0.35) and type(c.grad(2)) is float
    assert c.hess(-5.0) == 0.2
    assert c.describe() == "0.1 y^2 - 0.05 y + 1"
    assert make_cost({"type": "quadratic", "a": 1}).describe() == "y^2"
    assert make_cost({"type": "quadratic", "a": 2, "b": 1, "c": -3}).describe() == "2 y^2 + y - 3"


def test_expression_curvature_bounds():
    assert make_cost({"type": "expression", "expr": F1}).curvature_bounds() == (2.0, 2.0)
    lo, hi = make_cost({"type": "expression", "expr": F3}).curvature_bounds()
    assert lo == pytest.approx(2.0, abs=1e-12)           # the log-sum-exp term adds >= 0
    assert hi == pytest.approx(2.0 + 0.16 * 0.25, abs=1e-9)  # its curvature peaks at y = 0
    lo, hi = make_cost({"type": "expression", "expr": F2}).curvature_bounds()
    assert lo == pytest.approx(2.0, abs=1e-12) and hi == math.inf  # 2 log(1+y^2) is unbounded
    # f4'' = 2 + (2 - y^2) / (25 (1+y^2)^{5/2}): min at y = +-2, max at y = 0
    lo, hi = make_cost({"type": "expression", "expr": F4}).curvature_bounds()
    assert lo == pytest.approx(2 - 2 / (25 * 5 ** 2.5), abs=1e-10)
    assert hi == pytest.approx(2 + 2 / 25, abs=1e-10)
    lo, hi = make_cost({"type": "expression", "expr": "2*y**2 + sin(y)"}).curvature_bounds()
    assert (lo, hi) == (pytest.approx(3.0, abs=1e-8), pytest.approx(5.0, abs=1e-8))


REJECTED = [
    ("__import__('os')", "function '__import__' is not allowed"),
    ("y.__class__", "attribute access is not allowed"),
    ("open('x')", "function 'open' is not allowed"),
    ("lambda: 1", "lambda expressions are not allowed"),
    ("[1][0]", "subscripts are not allowed"),
    ("x**2", "unknown name 'x' (the variable is y)"),
    ("eval('1')", "function 'eval' is not allowed (allowed: exp, log"),
    ("y if y else 1", "conditional expressions"),
    ('"a"', "strings are not allowed"),
    ("True", "True is not allowed"),
    ("1j*y", "complex numbers are not allowed"),
    ("logaddexp(y)", "logaddexp() takes 2 arguments (got 1)"),
    ("exp(y, y)", "exp() takes 1 argument (got 2)"),
    ("exp(y=1)", "keyword arguments are not allowed"),
    ("y < 1", "comparisons are not allowed"),
    ("y // 2", "operator '//' is not allowed"),
    ("y^2", "use ** for powers"),
    ("exp", "'exp' is a function"),
    ("y**2 + 1e400", "number is too large"),
    ("y**2 + log(0)", "constant part 'log(0)' evaluates to -inf"),
    ("-y**2", "not convex: f''(y) = -2 < 0 at y = 0"),
    ("y**2 - 3*cos(y)", "not convex"),
    ("y**4", "not strongly convex: inf f'' = 0"),
    ("2*y + 1", "not strongly convex"),
    ("sqrt(y**2 + 1)", "not strongly convex"),  # f'' -> 0 as |y| -> inf
    ("log(y)", "not defined for all real y, e.g. at y = -1"),
    ("y**2 + sqrt(y)", "not defined for all real y"),
    ("exp(y) + y**2", "not finite for all real y"),
    ("1/y + y**2", "not finite for all real y: f(0) = inf"),
    ("sqrt(y**2) + y**2", "not twice differentiable"),
    ("3", "does not depend on y"),
    ("", "is empty"),
    ("   ", "is empty"),
    ("y**2 +", "invalid syntax"),
    ("(y+1", "invalid syntax"),
    ("y" + " " * 2000, "is too long"),
    ("+".join(["y"] * 300), "nested too deeply"),
]


@pytest.mark.parametrize("text,reason", REJECTED)
def test_rejected_expressions(text, reason):
    with pytest.raises(ModelError) as info:
        make_cost({"type": "expression", "expr": text})
    assert info.value.field == "expr"
    assert reason in info.value.message
    assert "\n" not in str(info.value) and "Traceback" not in str(info.value)


@pytest.mark.parametrize("spec,field,reason", [
    ({"type": "quadratic", "a": -0.1}, "a", "must be > 0 (got -0.1)"),
    ({"type": "quadratic", "a": 0}, "a", "must be > 0 (got 0)"),
    ({"type": "quadratic", "a": True}, "a", "must be a number"),
    ({"type": "quadratic", "a": "1"}, "a", "must be a number"),
    ({"type": "quadratic", "a": 1, "b": float("nan")}, "b", "must be finite"),
    ({"type": "quadratic", "a": 1, "c": float("inf")}, "c", "must be finite"),
    ({"type": "quadratic"}, "a", "missing"),
    ({"type": "quadratic", "a": 1, "d": 2}, "d", "unknown field (expected one of: type, a, b, c)"),
    ({"type": "expression", "expr": "y**2", "a": 1}, "a",
     "unknown field (expected one of: type, expr)"),
    ({"type": "expression"}, "expr", "missing"),
    ({"type": "expression", "expr": 3}, "expr", "must be a string"),
    ({"type": "cubic"}, "type",
     "unknown cost type 'cubic' (expected one of: quadratic, expression)"),
    ({"a": 1}, "type", "missing"),
])
def test_make_cost_errors_name_the_field(spec, field, reason):
    with pytest.raises(ModelError) as info:
        make_cost(spec)
    assert info.value.field == field
    assert reason in info.value.message


def test_make_cost_defaults_and_direct_construction():
    c = make_cost({"type": "quadratic", "a": 0.5})
    assert (c.b, c.c) == (0.0, 0.0)
    e = ExpressionCost("(y+3)**2")
    assert e.kind == "expression" and e.describe() == "(y+3)**2"
    assert e.grad(-3.0) == 0.0 and e.value(-1.0) == 4.0
    with pytest.raises(ModelError) as info:
        QuadraticCost(-1.0)
    assert info.value.field == "a"
