"""How the code is laid out: module sizes, the longest functions, and how one fit moves its inputs.

Run: python3 -m uv run python benchmarks/structure.py [--no-fit]

1. Lines per module of the package, and the 12 longest functions (lines from ``def`` to
   the last line of the body).
2. Imports inside functions (internal: of bayes_rheo; external: of anything else).
3. One fit traced (two bundled datasets, 1 chain x 100 draws after 100, fixed draws,
   no posterior predictive): every call from one bayes_rheo module into another whose
   arguments hold both the datasets (a sequence of Dataset) and the model spec, i.e. the
   times "this spec on these datasets" is handed across a module boundary as two
   arguments, and the calls that hand it on resolved, as one object holding both (a
   dataclass with ``datasets`` and ``spec`` fields); and how often the inner wall's
   regimes are decided.
"""

import bayes_rheo  # noqa: F401  first, before numpy: it pins OpenBLAS's kernels

# isort: split
import ast
import collections
import sys
from pathlib import Path

PACKAGE = Path(bayes_rheo.__file__).parent


def sizes():
    rows, functions, inner = [], [], collections.Counter()
    for path in sorted(PACKAGE.rglob("*.py")):
        text = path.read_text()
        name = str(path.relative_to(PACKAGE.parent))
        rows.append((len(text.splitlines()), name))
        tree = ast.parse(text)
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                functions.append((node.end_lineno - node.lineno + 1, f"{name}:{node.name}"))
                for sub in ast.walk(node):
                    if isinstance(sub, ast.Import | ast.ImportFrom):
                        module = (
                            sub.module if isinstance(sub, ast.ImportFrom) else sub.names[0].name
                        )
                        internal = (module or "").startswith("bayes_rheo") or (
                            isinstance(sub, ast.ImportFrom) and sub.level > 0
                        )
                        inner["internal" if internal else "external"] += 1
    rows.sort(reverse=True)
    print(f"1. {len(rows)} modules, {sum(n for n, _ in rows)} lines; the largest:")
    for n, name in rows[:12]:
        print(f"   {n:5d}  {name}")
    print("   the longest functions:")
    for n, name in sorted(functions, reverse=True)[:12]:
        print(f"   {n:5d}  {name}")
    print(
        f"2. imports inside functions: {sum(inner.values())} "
        f"({inner['internal']} internal, {inner['external']} external)"
    )


def trace_fit():
    from bayes_rheo.inference.fit import fit
    from bayes_rheo.io.datasets import Dataset, load_datasets
    from bayes_rheo.io.resources import BUNDLED_DATA
    from bayes_rheo.io.spec import ModelSpec, load_spec

    datasets = load_datasets(
        [BUNDLED_DATA / "acrylic-ellipse-10kPa", BUNDLED_DATA / "acrylic-ellipse-7.5kPa"]
    )
    spec = load_spec()
    calls, pairs, regimes = collections.Counter(), collections.Counter(), collections.Counter()

    def module_of(frame):
        return frame.f_globals.get("__name__", "")

    def holds_pair(values):
        has_data = any(
            isinstance(v, list | tuple) and v and all(isinstance(x, Dataset) for x in v)
            for v in values
        )
        return has_data and any(isinstance(v, ModelSpec) for v in values)

    def profile(frame, event, arg):
        if event != "call":
            return
        callee = module_of(frame)
        if not callee.startswith("bayes_rheo"):
            return
        if frame.f_code.co_name == "inner_wall_regimes":
            regimes[frame.f_back.f_code.co_name] += 1
        caller = module_of(frame.f_back) if frame.f_back else ""
        if not caller.startswith("bayes_rheo") or caller == callee:
            return
        code = frame.f_code
        names = code.co_varnames[: code.co_argcount + code.co_kwonlyargcount]
        # a method of the problem reading itself hands nothing on
        values = [frame.f_locals.get(n) for n in names if n != "self"]
        if holds_pair(values):
            kind = "pair"
        elif any(
            {"datasets", "spec"} <= set(getattr(type(v), "__dataclass_fields__", {}))
            for v in values
        ):
            kind = "problem"  # the pair resolved, as one object
        else:
            return
        calls[kind] += 1
        pairs[(kind, f"{caller}.{frame.f_back.f_code.co_name}", f"{callee}.{code.co_name}")] += 1

    sys.setprofile(profile)
    try:
        fit(datasets, spec, draws=100, tune=100, chains=1, seed=1, progress="quiet",
            posterior_predictive=False)  # fmt: skip
    finally:
        sys.setprofile(None)
    print(
        f"3. one fit: the (datasets, spec) pair crosses a module boundary as two arguments in "
        f"{calls['pair']} calls, as one resolved problem in {calls['problem']}:"
    )
    for (kind, a, b), n in sorted(pairs.items()):
        print(f"   {kind:8s} {n:3d}  {a} -> {b}")
    print(
        "   inner wall regimes decided "
        f"{sum(regimes.values())} times (by {', '.join(sorted(regimes))})"
    )


def main():
    sizes()
    if "--no-fit" not in sys.argv:
        trace_fit()


if __name__ == "__main__":
    main()
