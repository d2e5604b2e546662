"""The package's structure: no import cycle, and one home for each name it shares."""

import ast
import re
from collections import defaultdict
from pathlib import Path

import grimp

PACKAGE = Path(__file__).resolve().parent.parent / "bayes_rheo"
# the command line, the Python API and the figures name their subcommands, functions and
# figures after the library functions they call; the batch layer's tasks are named by
# what they run
FRONTS = ("cli.py", "api.py", "plots/", "batch/")


def _definitions(include_fronts: bool, public_only: bool = False) -> dict[str, list[str]]:
    """Where each top-level name is defined (not imported), a leading underscore dropped."""
    homes = defaultdict(list)
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        if not include_fronts and rel.startswith(FRONTS):
            continue
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.FunctionDef | ast.ClassDef):
                names = [node.name]
            elif isinstance(node, ast.Assign):
                names = [t.id for t in node.targets if isinstance(t, ast.Name)]
            elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                names = [node.target.id]
            else:
                continue
            for name in names:
                if not name.startswith("__") and not (public_only and name.startswith("_")):
                    homes[name.lstrip("_")].append(rel)
    return homes


def test_the_package_has_no_import_cycle():
    graph = grimp.build_graph("bayes_rheo")  # imports under TYPE_CHECKING count too
    cycles = {
        tuple(sorted((module, imported)))
        for module in graph.modules
        for imported in graph.find_modules_directly_imported_by(module)
        if graph.chain_exists(importer=imported, imported=module)
    }
    assert not cycles


def test_each_constant_has_one_home():
    constant = re.compile(r"^[A-Z][A-Z0-9_]*$")
    twice = {
        name: where
        for name, where in _definitions(include_fronts=True).items()
        if constant.match(name) and len(where) > 1
    }
    assert not twice


def test_each_library_helper_has_one_home():
    # below the command line, the figures and the batch layer, a public function or class
    # is defined in one module only (private helpers are each module's own)
    public = _definitions(include_fronts=False, public_only=True)
    assert not {name: where for name, where in public.items() if len(where) > 1}
