"""The layout's rules, read from the source with `ast`: no import cycle inside `scope_jax`, no
module reaching into another module's `_private` names, and a stage graph whose keys do
not depend on its shape."""

import ast
import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = "scope_jax"


def _python_files(*folders):
    for folder in folders:
        for base, dirs, files in os.walk(os.path.join(ROOT, folder)):
            dirs[:] = [d for d in dirs if not d.startswith((".", "__pycache__"))]
            for name in sorted(files):
                if name.endswith(".py"):
                    yield os.path.join(base, name)


def _module_name(path: str) -> str:
    rel = os.path.relpath(path, ROOT)[: -len(".py")].split(os.sep)
    if rel[-1] == "__init__":
        rel = rel[:-1]
    return ".".join(rel)


def _package_modules() -> set[str]:
    return {_module_name(p) for p in _python_files(PACKAGE)}


def _resolve(name: str, modules: set[str]) -> str | None:
    """The project module an import names (a name inside a module resolves to the module)."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def imports(path: str, modules: set[str]):
    """(imported module, names taken from it, line) for every project import in a file,
    at module level or inside a function (a lazy import still makes a cycle)."""
    tree = ast.parse(open(path, encoding="utf-8").read(), path)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = _resolve(alias.name, modules)
                if target:
                    yield target, [], node.lineno
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                if sub in modules:  # `from package import module`
                    yield sub, [], node.lineno
                else:
                    target = _resolve(node.module, modules)
                    if target:
                        yield target, [alias.name], node.lineno


def _graph() -> dict[str, set[str]]:
    modules = _package_modules()
    graph = {m: set() for m in modules}
    for path in _python_files(PACKAGE):
        source = _module_name(path)
        for target, _, _ in imports(path, modules):
            if target != source and not source.startswith(target + "."):
                graph[source].add(target)  # a package's own __init__ is not a cycle
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def test_no_import_cycle_in_the_package():
    cycle = find_cycle(_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


# docs/ARCHITECTURE.md's layers, in order: a module imports only from its own layer or
# earlier ones.  The presets are the pipeline's own table (presets.py reads the budget
# classes, the driver reads the presets), so they share its layer.  Modules outside these
# (keys, errors, memo, parallel, provenance, interrupts, reference, gymnax) are helpers
# every layer may use, and use nothing above them.
LAYERS = ("world", "env", "text", "planning", "data", "models", "training", "agents",
          "evaluation", "pipeline presets", "cli")  # fmt: skip


def layer_of(module: str) -> int | None:
    parts = module.split(".")
    if len(parts) < 2:
        return None
    for rank, names in enumerate(LAYERS):
        if parts[1] in names.split():
            return rank
    return None


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """Every import of a module from a later layer than its own."""
    found = []
    for source, targets in sorted(graph.items()):
        rank = layer_of(source)
        for target in sorted(targets):
            other = layer_of(target)
            if rank is not None and other is not None and other > rank:
                found.append(f"{source} ({LAYERS[rank]}) imports {target} ({LAYERS[other]})")
    return found


def test_each_layer_imports_only_itself_and_earlier_layers():
    assert upward_imports(_graph()) == []


def test_the_layer_check_sees_an_upward_import():
    graph = {"scope_jax.evaluation.baselines": {"scope_jax.pipeline.starts"},
             "scope_jax.pipeline.starts": {"scope_jax.evaluation.hierarchical"}}  # fmt: skip
    assert upward_imports(graph) == [
        "scope_jax.evaluation.baselines (evaluation) imports scope_jax.pipeline.starts "
        "(pipeline presets)"
    ]


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _private_uses(path: str, modules: set[str]):
    """`from m import _x` and `alias._x` where alias is an imported project module."""
    source = _module_name(path)
    tree = ast.parse(open(path, encoding="utf-8").read(), path)
    aliases = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                if sub in modules:
                    aliases[alias.asname or alias.name] = sub
                elif _resolve(node.module, modules) and _private(alias.name):
                    yield f"{source}:{node.lineno} imports {node.module}.{alias.name}"
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.asname and alias.name in modules:
                    aliases[alias.asname] = alias.name
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in aliases
            and _private(node.attr)
        ):
            yield f"{source}:{node.lineno} uses {aliases[node.value.id]}.{node.attr}"


def test_no_module_reaches_into_another_modules_private_names():
    modules = _package_modules()
    found = []
    # Tests are left out: a module's own tests may check its internals.
    for folder in (PACKAGE, "experiments", "benchmarks"):
        for path in _python_files(folder):
            found.extend(_private_uses(path, modules))
    assert not found, "private names used across modules:\n" + "\n".join(found)


def test_the_private_name_check_sees_both_forms(tmp_path, monkeypatch):
    modules = _package_modules()
    bad = tmp_path / "bad.py"
    bad.write_text(
        "from scope_jax.pipeline import batches as B\n"
        "from scope_jax.keys import _ORDER\n"
        "B._hidden(1)\n"
    )
    monkeypatch.setattr(sys.modules[__name__], "ROOT", str(tmp_path))
    found = list(_private_uses(str(bad), modules))
    assert len(found) == 2 and "_ORDER" in found[0] and "_hidden" in found[1]


def test_adding_a_stage_changes_no_other_stages_keys_or_identity():
    """A dummy stage in the middle of the graph: every other stage's budget identity is
    what it was; and a stage's keys are drawn from (seed, stage name, purpose) alone (the
    context that hands them out holds no graph, so no position can enter), distinct
    across names, purposes and seeds."""
    import dataclasses

    import jax

    from scope_jax import keys
    from scope_jax.pipeline import graph
    from scope_jax.pipeline.stages import STAGE_GRAPH
    from scope_jax.presets import PRESETS

    dummy = graph.Stage("dummy", needs=("latents",), part="latents", reads=(), run=None,
                        load=None)  # fmt: skip
    bigger = STAGE_GRAPH[:3] + (dummy,) + STAGE_GRAPH[3:]
    budget = PRESETS["quick"].budget
    for stage in STAGE_GRAPH:
        assert graph.budget_identity(bigger, stage.name, budget) == graph.budget_identity(
            STAGE_GRAPH, stage.name, budget
        )
    fields = {f.name for f in dataclasses.fields(graph.Context)}
    assert not fields & {"graph", "stages", "index", "position"}, fields
    names = [s.name for s in bigger]
    purposes = (keys.MEASURE, keys.CEM_ITERATIONS, keys.RANDOM_ACTIONS)
    drawn = {(seed, name, purpose): tuple(np.asarray(jax.random.key_data(
                 graph.Context(config=None, dataset=None, out="/x", seed=seed)
                 .key_for(name, purpose))).tolist())
             for seed in (3, 4) for name in names for purpose in purposes}  # fmt: skip
    assert len(set(drawn.values())) == len(drawn)  # no two (seed, name, purpose) share a key
    seeds = {keys.seed_for(3, name, p) for name in names for p in (keys.TRAIN, keys.HELDOUT)}
    assert len(seeds) == 2 * len(names)


def test_a_stage_needing_a_later_stage_is_refused():
    from scope_jax.pipeline import graph
    from scope_jax.pipeline.stages import STAGE_GRAPH

    with pytest.raises(ValueError, match="needs"):
        graph.check_graph(STAGE_GRAPH[::-1])


def test_each_stage_identity_covers_its_own_part_and_those_it_needs():
    from scope_jax.pipeline import budget as B
    from scope_jax.pipeline import graph
    from scope_jax.pipeline.stages import STAGE_GRAPH
    from scope_jax.presets import PRESETS

    base = PRESETS["quick"].budget
    more = B.replace(base, employee={"examples": base.employee.examples + 1})
    changed = {
        s.name
        for s in STAGE_GRAPH
        if graph.budget_identity(STAGE_GRAPH, s.name, base)
        != graph.budget_identity(STAGE_GRAPH, s.name, more)
    }
    # The employee and everything downstream of it; not the manager's imitation.
    assert changed == {"employee", "employee_cem", "manager_cem", "evaluation"}
    other_subgoals = B.replace(base, decomposition="hand")
    same = [s.name for s in STAGE_GRAPH
            if graph.budget_identity(STAGE_GRAPH, s.name, base)
            == graph.budget_identity(STAGE_GRAPH, s.name, other_subgoals)]  # fmt: skip
    assert same == ["autoencoder", "ewm"]  # what variants of one dataset share


def test_an_option_added_later_is_out_of_the_identity_only_at_its_default():
    """Runs made before `learn_invalid_steps` existed behaved as its default: they load."""
    import dataclasses as dc

    from scope_jax.pipeline import budget as B
    from scope_jax.pipeline import graph
    from scope_jax.pipeline.stages import STAGE_GRAPH
    from scope_jax.presets import PRESETS

    base = PRESETS["quick"].budget
    ident = graph.budget_identity(STAGE_GRAPH, "employee_cem", base)
    assert "learn_invalid_steps" not in ident["employee_cem"]["cem"]
    assert "kept_failure_weight" in ident["employee_cem"]["cem"]  # an ordinary field stays
    off = dc.replace(base.employee_cem.cem, learn_invalid_steps=False)
    changed = B.replace(base, employee_cem={"cem": off})
    ident = graph.budget_identity(STAGE_GRAPH, "employee_cem", changed)
    assert ident["employee_cem"]["cem"]["learn_invalid_steps"] is False
    # The preset as printed keeps every field.
    assert "learn_invalid_steps" in B.jsonable(base)["employee_cem"]["cem"]
