"""Every spec that ships in sweeps/ loads and passes its checks: a user's first run of one must
not be the one that finds a typo in it.
"""

from pathlib import Path

import pytest
import yaml

from lit_safety.ensembles.spec import load_spec as load_ensemble_spec
from lit_safety.filter.closed_loop import load_spec as load_closed_loop_spec
from lit_safety.sweep import load_spec as load_sweep_spec

ROOT = Path(__file__).resolve().parents[1]
# the user's specs and the research records, each checked the same way
SWEEPS = sorted([*ROOT.glob("sweeps/*.yaml"), *ROOT.glob("experiments/specs/*.yaml")])


def kind(path: Path) -> str:
    raw = yaml.safe_load(path.read_text())
    return "closed-loop" if "filters" in raw else "ensembles" if "methods" in raw else "sweep"


@pytest.mark.parametrize("path", SWEEPS, ids=[p.name for p in SWEEPS])
def test_each_shipped_spec_loads(path, tmp_path, monkeypatch):
    raw = yaml.safe_load(path.read_text())
    (tmp_path / "data").mkdir()
    raw["data"] = str(tmp_path / "data")  # the specs name data a fresh clone has not collected
    local = tmp_path / path.name
    local.write_text(yaml.safe_dump(raw))
    monkeypatch.chdir(tmp_path)
    loader = {
        "closed-loop": load_closed_loop_spec,
        "ensembles": load_ensemble_spec,
        "sweep": load_sweep_spec,
    }[kind(path)]
    spec = loader(str(local))
    assert spec.name == raw["name"]
