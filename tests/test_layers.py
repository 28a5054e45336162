"""Imports run one way: a lower layer never reaches up, even inside a function."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "lit_safety"


def imported_modules(path: Path) -> set[str]:
    """Every ``lit_safety`` module a file imports, at its top or inside a function."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if (
            isinstance(node, ast.ImportFrom)
            and node.module
            and node.module.startswith("lit_safety")
        ):
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("lit_safety")}
    return out


def test_the_member_registry_imports_no_filter_and_no_ensemble():
    """members.py sits below the ensembles and the filter (they load members); logging a member
    as an MLflow model lives in filter/pyfunc.py, above both."""
    reached = imported_modules(PACKAGE / "members.py")
    assert reached, "the walk found no lit_safety import at all"
    upward = sorted(
        m for m in reached if m.startswith(("lit_safety.filter", "lit_safety.ensembles"))
    )
    assert not upward, upward


def test_the_closed_loop_filters_build_on_one_interface_below_them():
    """policy.py (Step, Policy, the kinds, the spec's errors) sits below operating_point.py and
    risk_baselines.py, which sit below policies.py: no cycle among the four."""
    filters = PACKAGE / "filter"
    for name in ("policy", "operating_point", "risk_baselines"):
        reached = imported_modules(filters / f"{name}.py")
        assert "lit_safety.filter.policies" not in reached, name
    assert "lit_safety.filter.operating_point" not in imported_modules(filters / "policy.py")
    assert {"lit_safety.filter.policy", "lit_safety.filter.operating_point"} <= imported_modules(
        filters / "policies.py"
    )
