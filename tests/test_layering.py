"""The layers import one way (DESIGN.md, "Layers: data flows one way"): a module imports only from its
own layer or the layers above it, every import counted, those inside functions included.

Order, top first: scenario, features, models, training, predict, policies, sim, metrics, viz, studies,
gym, cli. The shared top-level modules (errors, atomic_write, config_dict, run_directory, arrays,
json_values, the package `__init__`) are importable by all. metrics and viz read the rest of the stack only through its `types` modules (and
`scenario.geometry`): they never pull in a model or the simulator.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import m2i_sim

PACKAGE_DIR = Path(m2i_sim.__file__).resolve().parent
LAYERS = ("scenario", "features", "models", "training", "predict", "policies", "sim", "metrics", "viz",
          "studies", "gym", "cli")
SHARED = frozenset({"errors", "atomic_write", "config_dict", "run_directory", "arrays", "json_values"})
# metrics and viz import the stack (scenario .. sim) only for its `*.types` modules and these.
TYPES_ONLY = frozenset({"metrics", "viz"})
STACK = LAYERS[:LAYERS.index("sim") + 1]
TYPES_ONLY_EXTRA = frozenset({"m2i_sim.scenario.geometry"})


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE_DIR.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer_of(module: str) -> str | None:
    """The layer of a module of the package; None for the shared modules (`m2i_sim`, errors, ...)."""
    parts = module.split(".")
    if len(parts) == 1 or parts[1] in SHARED:
        return None
    if parts[1] not in LAYERS:
        raise AssertionError(f"{module}: {parts[1]!r} is in no layer; give it a place in LAYERS (and DESIGN.md)")
    return parts[1]


def imported_modules(tree: ast.AST, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, module) for every import of the package anywhere in the tree; `from X import y` names
    X.y when that is a module of the package (`from m2i_sim.sim import types`), X otherwise."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the importing module's package
                package = module.split(".")
                package = package if is_package else package[:-1]
                base = ".".join(package[:len(package) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for alias in node.names:
                candidate = f"{base}.{alias.name}"
                path = PACKAGE_DIR.parent.joinpath(*candidate.split("."))
                is_module = path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()
                found.append((node.lineno, candidate if is_module else base))
    return sorted({(line, name) for line, name in found if name == "m2i_sim" or name.startswith("m2i_sim.")})


def violation(importer: str, imported: str) -> str | None:
    """Why `importer` may not import `imported`, or None when it may."""
    target = layer_of(imported)
    if target is None:
        return None
    if importer == "m2i_sim":  # the package itself re-exports the top layer's types
        own = LAYERS[0]
    else:
        own = layer_of(importer)
        if own is None:
            return "a shared module imports only shared modules"
    if target == own:
        return None
    if own in TYPES_ONLY and (imported.split(".")[-1] == "types" or imported in TYPES_ONLY_EXTRA):
        return None  # metrics and viz may read the types of every layer
    if LAYERS.index(target) > LAYERS.index(own):
        return f"{own} imports {target}, a layer below it"
    if own in TYPES_ONLY and target in STACK:
        return f"{own} reads {target} only through its types modules"
    return None


def violations(source: str, module: str, is_package: bool = False) -> list[tuple[str, int, str, str]]:
    """(module, line, imported, why) for every import of one module's source that breaks the order."""
    tree = ast.parse(source)
    return [(module, line, imported, why) for line, imported in imported_modules(tree, module, is_package)
            if (why := violation(module, imported)) is not None]


def check_source(source: str, module: str, is_package: bool = False) -> list[str]:
    """The violations of one module's source, as 'module:line imports X (why)'."""
    return [f"{m}:{line} imports {imported} ({why})" for m, line, imported, why in violations(source, module, is_package)]


def package_modules() -> list[Path]:
    return sorted(PACKAGE_DIR.rglob("*.py"))


def test_every_module_imports_only_its_own_layer_or_above() -> None:
    paths = package_modules()
    assert len(paths) > 50  # the walk found the package
    found = []
    for path in paths:
        found += violations(path.read_text(encoding="utf-8"), module_name(path), path.name == "__init__.py")
    problems = [f"{m}:{line} imports {imported} ({why})" for m, line, imported, why in found]
    assert not problems, "layering violations:\n" + "\n".join(problems)


def test_every_subpackage_has_a_layer() -> None:
    packages = {p.parent.name for p in PACKAGE_DIR.glob("*/__init__.py")}
    modules = {p.stem for p in PACKAGE_DIR.glob("*.py")} - {"__init__"}
    assert packages | modules <= set(LAYERS) | SHARED


@pytest.mark.parametrize(("module", "source"), [
    ("m2i_sim.sim.spec", "from m2i_sim.metrics.compliance import overlaps\n"),
    ("m2i_sim.sim.spec", "def f():\n    import m2i_sim.viz.plots\n"),  # nested in a function
    ("m2i_sim.sim.spec", "def f():\n    if True:\n        from m2i_sim.studies import sweep\n"),
    ("m2i_sim.policies.plan", "from m2i_sim.gym.env import CounterfactualEnv\n"),
    ("m2i_sim.scenario.types", "from m2i_sim import features\n"),
    ("m2i_sim.predict.m2i", "from ..sim import rollout\n"),  # relative
    ("m2i_sim.metrics.compliance", "from m2i_sim.sim.rollout import rollout\n"),  # metrics: types only
    ("m2i_sim.viz.plots", "from m2i_sim.studies.report import table\n"),
    ("m2i_sim.errors", "from m2i_sim.scenario.types import Scenario\n"),
    ("m2i_sim.studies.sweep", "from m2i_sim.cli import main\n"),
])
def test_a_violation_is_caught(module: str, source: str) -> None:
    assert len(check_source(source, module)) == 1


@pytest.mark.parametrize(("module", "source"), [
    ("m2i_sim.sim.rollout", "from m2i_sim.policies.plan import Plan\nfrom m2i_sim.errors import SpecError\n"),
    ("m2i_sim.metrics.counterfactual", "from m2i_sim.sim.types import Rollout\n"),
    ("m2i_sim.viz.recording", "from m2i_sim.scenario.geometry import box_corners\nimport m2i_sim.metrics.compliance\n"),
    ("m2i_sim.studies.sweep", "from m2i_sim.viz.plots import line_plot\nfrom m2i_sim.sim import types\n"),
    ("m2i_sim.gym.env", "from m2i_sim.metrics.compliance import overlaps\n"),
    ("m2i_sim.cli", "from m2i_sim.studies import demo\nimport numpy\n"),
    ("m2i_sim", "from m2i_sim.scenario.types import Scenario\n"),
])
def test_an_allowed_import_passes(module: str, source: str) -> None:
    assert check_source(source, module) == []
