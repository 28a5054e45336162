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
