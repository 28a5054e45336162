"""Imports run one way: the package's import graph, read from the source with the imports inside
functions counted too, has no cycle; and every import of an own module inside a function is one
of ``DEFERRED``, each with its reason.
"""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "lit_safety"

CLI_START = "the CLI parses and prints help without torch, pandas, MLflow or Lightning"
DEMO_STAGE = "a demo stage's libraries load only where it runs: a no-op rerun in 5 s, not 16 s"
# (importer, imported): why the import waits for the function that needs it
DEFERRED = {
    ("lit_safety.config", "lit_safety.data.scenarios"): CLI_START,
    ("lit_safety.config", "lit_safety.data.datamodule"): CLI_START,
    ("lit_safety.commands", "lit_safety.data.highway"): CLI_START,
    ("lit_safety.commands", "lit_safety.data.label_mix"): CLI_START,
    ("lit_safety.commands", "lit_safety.data.objects"): CLI_START,
    ("lit_safety.commands", "lit_safety.backbones.autoencoder"): CLI_START,
    ("lit_safety.commands", "lit_safety.backbones"): CLI_START,
    ("lit_safety.commands", "lit_safety.data.embedding"): CLI_START,
    ("lit_safety.commands", "lit_safety.data.digests"): CLI_START,
    ("lit_safety.commands", "lit_safety.data.store"): CLI_START,
    ("lit_safety.commands", "lit_safety.data.labels"): CLI_START,
    ("lit_safety.commands", "lit_safety.data.splits"): CLI_START,
    ("lit_safety.commands", "lit_safety.members"): CLI_START,
    ("lit_safety.commands", "lit_safety.train"): CLI_START,
    ("lit_safety.commands", "lit_safety.sweep"): CLI_START,
    ("lit_safety.commands", "lit_safety.ensembles.run"): CLI_START,
    ("lit_safety.commands", "lit_safety.ensembles.spec"): CLI_START,
    ("lit_safety.commands", "lit_safety.filter.closed_loop"): CLI_START,
    ("lit_safety.commands", "lit_safety.demo"): CLI_START,
    **{
        ("lit_safety.demo", module): DEMO_STAGE
        for module in (
            "lit_safety.data.highway",
            "lit_safety.backbones.autoencoder",
            "lit_safety.backbones",
            "lit_safety.data.embedding",
            "lit_safety.sweep",
            "lit_safety.data.objects",
            "lit_safety.members",
            "lit_safety.sweep.spec",
            "lit_safety.train",
            "lit_safety.ensembles.run",
            "lit_safety.filter.closed_loop",
            "lit_safety.report",
        )
    },
    ("lit_safety.method_flags", "lit_safety.train"): (
        "train --help lists the method flags from a cache; Lightning loads on a cache miss only"
    ),
    ("lit_safety.sweep", "lit_safety.sweep.run"): (
        "the trial loop's Lightning and torch load with its first use: `sweep status` and a "
        "spec's checks run without them"
    ),
    ("lit_safety.train", "lit_safety.filter.pyfunc"): (
        "mlflow.pyfunc loads only where a member is logged to MLflow, not in every trial import"
    ),
    ("lit_safety.ensembles.registered", "lit_safety.filter.pyfunc"): (
        "mlflow.pyfunc loads only where an ensemble is registered as an MLflow model"
    ),
    ("lit_safety.data.simulator", "lit_safety.data.traffic"): (
        "highway-env loads once an env is made; the scenario types and bounds are read without it"
    ),
    ("lit_safety.data.collect_config", "lit_safety.data.followers"): (
        "highway-env loads once followers are placed or described; a collect's parse and checks "
        "run without it"
    ),
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in PACKAGE.rglob("*.py")}


def own_targets(node: ast.AST) -> set[str]:
    """The package's modules an import statement loads (``from a import b`` may name module b)."""
    if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("lit_safety"):
        named = {node.module, *(f"{node.module}.{a.name}" for a in node.names)}
        return named & set(MODULES)
    if isinstance(node, ast.Import):
        return {a.name for a in node.names} & set(MODULES)
    return set()


def import_graph() -> tuple[dict[str, set[str]], set[tuple[str, str]]]:
    """Each module's own imports (anywhere in the file), and the (importer, imported) pairs
    that sit inside a function."""
    graph, deferred = {}, set()
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text())
        graph[name] = set().union(*map(own_targets, ast.walk(tree))) - {name}
        for fn in ast.walk(tree):
            if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                for node in ast.walk(fn):
                    deferred |= {(name, t) for t in own_targets(node)}
    return graph, deferred


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while not component or component[-1] != v:
                component.append(stack.pop())
                on_stack.discard(component[-1])
            if len(component) > 1:
                out.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_planted_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_import_graph_has_no_cycle():
    graph, _ = import_graph()
    assert len(graph) > 80 and sum(map(len, graph.values())) > 200  # the walk read the imports
    assert cycles(graph) == []


def test_aggregators_read_the_outputs_below_them_never_the_ensembles():
    """``outputs`` and ``metrics`` sit below both packages; the ensembles import the
    aggregators, never the reverse."""
    graph, _ = import_graph()
    aggregators = [m for m in graph if m.startswith("lit_safety.aggregators")]
    upward = sorted(
        (m, t) for m in aggregators for t in graph[m] if t.startswith("lit_safety.ensembles")
    )
    assert not upward, upward
    assert "lit_safety.outputs" in graph["lit_safety.aggregators.base"]


def test_the_member_registry_imports_no_filter_and_no_ensemble():
    """members.py sits below the ensembles and the filter (they load members); logging a member
    as an MLflow model lives in filter/pyfunc.py, above both."""
    graph, _ = import_graph()
    reached = graph["lit_safety.members"]
    upward = sorted(
        m for m in reached if m.startswith(("lit_safety.filter", "lit_safety.ensembles"))
    )
    assert not upward, upward


def test_the_closed_loop_filters_build_on_one_interface_below_them():
    """policy.py (Step, Policy, the kinds, the spec's errors) sits below filter_spec.py,
    operating_point.py and risk_baselines.py, which sit below policies.py."""
    graph, _ = import_graph()

    def of(name):
        return graph[f"lit_safety.filter.{name}"]

    for name in ("policy", "filter_spec", "operating_point", "risk_baselines"):
        assert "lit_safety.filter.policies" not in of(name), name
    assert not {"lit_safety.filter.operating_point", "lit_safety.filter.filter_spec"} & of("policy")
    assert "lit_safety.filter.policy" in of("filter_spec")


def test_every_import_inside_a_function_is_listed_with_its_reason():
    _, deferred = import_graph()
    unlisted = sorted(deferred - set(DEFERRED))
    assert not unlisted, f"hoist these to the file's top, or list them in DEFERRED: {unlisted}"
    stale = sorted(set(DEFERRED) - deferred)
    assert not stale, f"no longer deferred: {stale}"
