import os

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ["TRANSFORMERS_OFFLINE"] = "1"
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import pytest  # noqa: E402

from tests.fake_deepaccident import FakeSpec, make_fake_deepaccident  # noqa: E402


@pytest.fixture(autouse=True)
def _weights_in_tmp(tmp_path_factory, monkeypatch):
    """Backbone weights never land in the user's cache during tests."""
    monkeypatch.setenv("LIT_SAFETY_WEIGHTS", str(tmp_path_factory.getbasetemp() / "weights"))


@pytest.fixture
def fake_root(tmp_path):
    spec = FakeSpec()
    root = make_fake_deepaccident(tmp_path / "deepaccident", spec)
    return root, spec


@pytest.fixture
def tracking(tmp_path, monkeypatch):
    """A private MLflow store (SQLite + artifacts) for one test."""
    uri = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    return uri
