"""Generator of the closed-form BSMC laws in ``generated_laws.py`` (needs SymPy; not imported
by the library at run time).

For each registered system and law variant it derives the law of :func:`~bsmc_jax.bsmc_control`
symbolically — regulation (``yd ≡ 0``), ``tanh`` switching — from the system's *own* JAX code:
``y2_drift``, ``virtual_control``, ``F2`` and ``G2`` are traced to jaxprs and evaluated on SymPy
symbols, so the generated law cannot drift from the system it was generated from. Every
``d/dt`` is the derivative along the nominal drift, ``∂/∂ξ · drift(ξ)``; the ``U``
coefficient is ``G2 − (∂θ2*/∂z2) G2``; common subexpressions are eliminated and the result is
printed as ``jax.numpy`` code calling :mod:`bsmc_jax.fastmath`.

Regenerate after changing a system's regular form (a test fails until you do)::

    python -m bsmc_jax.control.lawgen            # rewrites bsmc_jax/control/generated_laws.py
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import fastmath
from ..systems import SYSTEMS, System

OUTPUT = Path(__file__).with_name("generated_laws.py")
VARIANTS = ("paper", "exact")


def _sympy():
    try:
        import sympy
    except ImportError as e:  # pragma: no cover - the generator is a development tool
        raise SystemExit("the law generator needs SymPy: pip install sympy") from e
    return sympy


# --- jaxpr → SymPy ---------------------------------------------------------------------------


def _evaluate(jaxpr, consts, args):
    """Evaluate a jaxpr on NumPy object arrays of SymPy expressions."""
    sp = _sympy()

    def num(v):
        return np.vectorize(lambda a: sp.Float(float(a), precision=53), otypes=[object])(
            np.asarray(v)
        )

    unary = {
        "sin": sp.sin,
        "cos": sp.cos,
        "tan": sp.tan,
        "atan": sp.atan,
        "asin": sp.asin,
        "log": sp.log,
        "exp": sp.exp,
        "tanh": sp.tanh,
        "sqrt": sp.sqrt,
        "abs": sp.Abs,
    }
    env = {}

    def read(v):
        if hasattr(v, "val"):  # a literal
            return num(v.val)
        return env[v]

    for v, c in zip(jaxpr.constvars, consts, strict=True):
        env[v] = num(c)
    for v, a in zip(jaxpr.invars, args, strict=True):
        env[v] = a
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        ins = [read(v) for v in eqn.invars]
        p = eqn.params
        sub = p.get("jaxpr", p.get("call_jaxpr"))
        if sub is not None:
            inner = getattr(sub, "jaxpr", sub)
            outs = _evaluate(inner, getattr(sub, "consts", ()), ins)
        elif name in unary:
            outs = [np.vectorize(unary[name], otypes=[object])(ins[0])]
        elif name in ("add", "add_any"):
            outs = [ins[0] + ins[1]]
        elif name == "sub":
            outs = [ins[0] - ins[1]]
        elif name == "mul":
            outs = [ins[0] * ins[1]]
        elif name == "div":
            outs = [ins[0] / ins[1]]
        elif name == "neg":
            outs = [-ins[0]]
        elif name == "square":
            outs = [ins[0] * ins[0]]
        elif name == "integer_pow":
            outs = [ins[0] ** p["y"]]
        elif name == "pow":
            outs = [ins[0] ** ins[1]]
        elif name in ("convert_element_type", "copy", "copy_p"):
            outs = [ins[0]]
        elif name == "broadcast_in_dim":
            a = ins[0]
            shape = [1] * len(p["shape"])
            for d, n in zip(p["broadcast_dimensions"], a.shape, strict=True):
                shape[d] = n
            outs = [np.broadcast_to(a.reshape(shape), p["shape"])]
        elif name == "reshape":
            outs = [ins[0].reshape(p["new_sizes"])]
        elif name == "squeeze":
            outs = [np.squeeze(ins[0], axis=tuple(p["dimensions"]))]
        elif name == "concatenate":
            outs = [np.concatenate(ins, axis=p["dimension"])]
        elif name == "slice":
            idx = tuple(
                slice(a, b, s)
                for a, b, s in zip(
                    p["start_indices"],
                    p["limit_indices"],
                    p["strides"] or (1,) * len(p["start_indices"]),
                    strict=True,
                )
            )
            outs = [ins[0][idx]]
        else:
            raise NotImplementedError(f"the law generator cannot read the primitive {name!r}")
        for v, o in zip(eqn.outvars, outs, strict=True):
            env[v] = np.asarray(o, dtype=object)
    return [read(v) for v in jaxpr.outvars]


def _symbolic(fn, *args):
    """``fn`` (a function of JAX scalars and pytrees of scalars) applied to SymPy symbols."""
    leaves, tree = jax.tree.flatten(args)
    with jax.enable_x64(True), _library_functions():
        closed = jax.make_jaxpr(lambda *ls: fn(*jax.tree.unflatten(tree, ls)))(
            *[jnp.zeros((), jnp.float64) for _ in leaves]
        )
    outs = _evaluate(closed.jaxpr, closed.consts, [np.asarray(s, dtype=object) for s in leaves])
    return outs[0].item()


class _library_functions:
    """Trace with ``jax.numpy``'s ``sin``/``cos``/... so the jaxpr names the functions instead
    of holding their polynomials."""

    def __enter__(self):
        self._saved = fastmath._kernel
        fastmath._kernel = lambda x: None

    def __exit__(self, *exc):
        fastmath._kernel = self._saved


# --- the law -----------------------------------------------------------------------------------


def derive(system: System, variant: str):
    """SymPy expressions ``(s1, s2, s3, s4, a, coeff)`` of the law for ``system``, with
    ``ṡ4 = a + coeff·U``; symbols: the regular coordinates, the parameters, ``eta1..4``,
    ``gamma1..4``, ``eps``."""
    sp = _sympy()
    y1, y2, z1, z2, z2h = sp.symbols("y1 y2 z1 z2 z2_hat", real=True)
    xi = (y1, y2, z1, z2)
    names = [f.name for f in dataclasses.fields(system.params)]
    psyms = {n: sp.Symbol(n, real=True) for n in names}
    params = dataclasses.replace(system.params, **psyms)
    eta = sp.symbols("eta1:5", real=True)
    gamma = sp.symbols("gamma1:5", real=True)
    eps = sp.Symbol("eps", positive=True)

    def on(method):
        def fn(p, *a):
            return method(dataclasses.replace(system, params=p), *a)

        return fn

    f = _symbolic(on(lambda s, *q: s.y2_drift(q)), params, *xi)
    F2 = _symbolic(on(lambda s, *q: s.F2(q)), params, *xi)
    G2 = _symbolic(on(lambda s, *q: s.G2(q)), params, *xi)
    v = sp.Symbol("v", real=True)
    kappa = _symbolic(
        on(lambda s, a, b, c, d, vv, zh: s.virtual_control((a, b, c, d), vv, zh)),
        params,
        *xi,
        v,
        z2h,
    )
    drift = (y2, f, z2, F2)

    def ddt(e):
        return sum(sp.diff(e, q) * d for q, d in zip(xi, drift, strict=True))

    def sgn(s):
        return sp.tanh(s / eps)

    s1 = y1
    y2s = -eta[0] * s1 - gamma[0] * sgn(s1)
    s2 = y2 - y2s
    vv = ddt(y2s) - s1 - eta[1] * s2 - gamma[1] * sgn(s2)
    theta1s = kappa.subs(v, vv)
    s3 = z1 - theta1s
    theta2s = ddt(theta1s) - eta[2] * s3 - gamma[2] * sgn(s3)
    s4 = z2 - theta2s
    a = F2 - ddt(theta2s)
    coeff = G2 - sp.diff(theta2s, z2) * G2
    frozen = z2 if variant == "paper" else 0
    return tuple(e.subs(z2h, frozen) for e in (s1, s2, s3, s4, a, coeff)), psyms


def _printer():
    sp = _sympy()
    from sympy.printing.pycode import PythonCodePrinter

    class Printer(PythonCodePrinter):
        _kf = {
            "sin": "fm.sin",
            "cos": "fm.cos",
            "tan": "fm.tan",
            "atan": "fm.arctan",
            "asin": "fm.arcsin",
            "log": "fm.log",
            "exp": "jnp.exp",
            "tanh": "jnp.tanh",
            "Abs": "jnp.abs",
        }

        def _print_known_func(self, expr):
            return f"{self._kf[type(expr).__name__]}({', '.join(map(self._print, expr.args))})"

        for _name in _kf:
            locals()[f"_print_{_name}"] = _print_known_func

        def _print_Float(self, expr):
            return repr(float(expr))

        def _print_Pow(self, expr, rational=False):
            if expr.exp == sp.Rational(1, 2):
                return f"jnp.sqrt({self._print(expr.base)})"
            if expr.exp == -sp.Rational(1, 2):
                return f"(1.0 / jnp.sqrt({self._print(expr.base)}))"
            return super()._print_Pow(expr, rational=rational)

        def _print_Rational(self, expr):
            return f"({expr.p}.0 / {expr.q}.0)"

    return Printer({"standard": "python3", "fully_qualified_modules": False})


def emit(system: System, variant: str) -> str:
    """Python source of ``<system>_<variant>(params, eta, gamma, eps, xi)``."""
    sp = _sympy()
    exprs, psyms = derive(system, variant)
    subs, reduced = sp.cse(list(exprs), symbols=sp.numbered_symbols("c"), optimizations="basic")
    pr = _printer()
    used = set().union(*(e.free_symbols for e in reduced), *(e.free_symbols for _, e in subs))
    lines = [
        f"def {function_name(system, variant)}(params, eta, gamma, eps, xi):",
        f'    """{system.title}, variant {variant!r}: ``(s1, s2, s3, s4, a, coeff)``."""',
        "    y1, y2, z1, z2 = xi",
        "    eta1, eta2, eta3, eta4 = eta[0], eta[1], eta[2], eta[3]",
        "    gamma1, gamma2, gamma3, gamma4 = gamma[0], gamma[1], gamma[2], gamma[3]",
    ]
    for n, s in psyms.items():
        if s in used:
            lines.append(f"    {n} = params.{n}")
    for sym, e in subs:
        lines.append(f"    {sym} = {pr.doprint(e)}")
    lines.append("    return (" + ", ".join(pr.doprint(e) for e in reduced) + ")")
    return "\n".join(lines) + "\n"


def function_name(system: System, variant: str) -> str:
    return f"{system.name.replace('-', '_')}_{variant}"


def source() -> str:
    """The whole of ``generated_laws.py``."""
    parts = [
        '"""Closed-form BSMC laws, generated by ``python -m bsmc_jax.control.lawgen`` from the\n'
        "systems' own regular forms. Do not edit: regenerate.\n\n"
        "Each function returns ``(s1, s2, s3, s4, a, coeff)`` at the regular coordinates ``xi``\n"
        "for regulation with ``tanh`` switching, where ``ṡ4 = a + coeff·U``; see\n"
        ':func:`bsmc_jax.bsmc_control`."""\n',
        "# ruff: noqa: E501\n",
        "import jax.numpy as jnp\n",
        "from .. import fastmath as fm\n",
    ]
    table = []
    for name, cls in SYSTEMS.items():
        system = cls()
        bodies: dict[str, str] = {}
        for variant in VARIANTS:
            text = emit(system, variant)
            body = text.split("\n", 2)[2]  # below the signature and the docstring
            fname = function_name(system, variant)
            if body in bodies:  # e.g. a virtual control that does not read ẑ2
                parts.append(f"{fname} = {bodies[body]}  # the same expressions\n")
            else:
                bodies[body] = fname
                parts.append(text)
            table.append(f"    ({name!r}, {variant!r}): {fname},")
    parts.append("LAWS = {\n" + "\n".join(table) + "\n}\n")
    return "\n\n".join(parts)


def main(argv: list[str] | None = None) -> None:
    text = source()
    tmp = OUTPUT.with_suffix(".py.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(OUTPUT)
    print(f"wrote {OUTPUT} ({len(text.splitlines())} lines)", file=sys.stderr)


if __name__ == "__main__":
    main()
