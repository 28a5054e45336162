import os
import shutil
from contextlib import contextmanager
from pathlib import Path

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ["TRANSFORMERS_OFFLINE"] = "1"
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
# One thread per test process (and the processes it starts): `make test` runs one process per
# core, and two threads each on busy cores ran torch 4-30x slower than one (README, threads)
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))

from lit_safety.backbones import Backbone, Preprocess  # noqa: E402
from lit_safety.outputs import Outputs  # noqa: E402
from tests.fake_deepaccident import FakeSpec, make_fake_deepaccident  # noqa: E402

# shared helpers, imported by the test files as ``from tests.conftest import ...``
DIMS = dict(backbone="syn", embed_dim=8, num_cameras=2, control_dim=2)  # a member's data dimensions
BOUNDS = (np.array([-5.0, -0.8]), np.array([5.0, 0.8]))


def constraints(values_at_zero, n_batch=1):
    """Members with a = (1, 0) and b = value: at u_ref = 0 each member's value is b."""
    b = np.asarray(values_at_zero, float)[:, None].repeat(n_batch, 1)
    a = np.zeros((len(values_at_zero), n_batch, 2))
    a[..., 0] = 1.0
    return a, b


class TinyBackbone(Backbone):
    """Mean colour through a fixed linear map; counts its calls, fails or gives NaN on demand."""

    def __init__(self, name="tiny", fail_after=None, nan=False):
        super().__init__()
        self.registered_name, self.embed_dim = name, 4  # as if registered under ``name``
        self.preprocess = Preprocess(16, (0.5,) * 3, (0.5,) * 3)
        self.proj = torch.nn.Linear(3, 4)
        torch.nn.init.eye_(self.proj.weight)
        torch.nn.init.zeros_(self.proj.bias)
        self.calls, self.fail_after, self.nan = 0, fail_after, nan

    def forward(self, pixels):
        self.calls += 1
        if self.fail_after is not None and self.calls > self.fail_after:
            raise KeyboardInterrupt("killed")
        out = self.proj(pixels.mean((2, 3)))
        return out * float("nan") if self.nan else out


@contextmanager
def mlflow_serving(*args: str, ready: str, env: dict | None = None, seconds: float = 120):
    """``mlflow <args> --host 127.0.0.1 --port P`` on a free port, until it answers ``ready``
    (a path); yields its URL, and stops it. A server that dies first fails with its own error."""
    import socket
    import subprocess
    import sys
    import time
    import urllib.request

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    bin_dir = os.path.dirname(sys.executable)  # mlflow's servers start uvicorn by name
    env = {**os.environ, **(env or {}), "PATH": f"{bin_dir}:{os.environ['PATH']}"}
    cmd = [
        os.path.join(bin_dir, "mlflow"),
        *args,
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--workers",
        "1",
    ]
    server = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(int(seconds * 4)):
            try:
                urllib.request.urlopen(url + ready, timeout=1)
                break
            except OSError:
                assert server.poll() is None, server.stderr.read().decode()[-2000:]
                time.sleep(0.25)
        else:
            raise TimeoutError(f"{url}{ready} did not answer in {seconds} s")
        yield url
    finally:
        server.terminate()
        server.wait(10)


def outputs(action, state=None, is_cbf=None, safe=None):
    """Hand-made member outputs: action [N, S, T] values, one frame per segment unless given."""
    action = torch.as_tensor(action, dtype=torch.float32)
    n, s, t = action.shape
    state = (
        torch.as_tensor(state, dtype=torch.float32)
        if state is not None
        else torch.full_like(action, float("nan"))
    )
    is_cbf = torch.as_tensor(is_cbf if is_cbf is not None else [True] * n)
    safe = torch.as_tensor(safe if safe is not None else [[True] * t] * s)
    a = torch.stack([action, torch.zeros_like(action)], -1)  # u = (1, 0): a·u + b = a0 + b
    return Outputs(
        [f"m:{i}" for i in range(n)],
        is_cbf,
        state,
        a,
        torch.zeros_like(action),
        action,
        safe,
        safe,
        torch.arange(s),
    )


def checksums(root, skip: tuple[str, ...] = ()) -> dict[str, str]:
    """Every file under ``root`` (but those named in ``skip``) by content: what a refusal must
    leave as it was."""
    import hashlib

    return {
        str(p.relative_to(root)): hashlib.blake2b(p.read_bytes(), digest_size=16).hexdigest()
        for p in sorted(Path(root).rglob("*"))
        if p.is_file() and p.name not in skip
    }


@pytest.fixture(autouse=True)
def _weights_in_tmp(tmp_path_factory, monkeypatch):
    """Backbone weights and the CLI's flag cache never land in the user's cache during tests."""
    monkeypatch.setenv("LIT_SAFETY_WEIGHTS", str(tmp_path_factory.getbasetemp() / "weights"))
    monkeypatch.setenv("LIT_SAFETY_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


@pytest.fixture
def fake_root(tmp_path):
    spec = FakeSpec()
    root = make_fake_deepaccident(tmp_path / "deepaccident", spec)
    return root, spec


@pytest.fixture(scope="session")
def migrated_mlflow_db(tmp_path_factory):
    """One MLflow SQLite database with its schema made, per test process. Making the schema runs
    MLflow's migrations, 2.7-3.3 s on 2 cores, where copying the file takes 0.1 s."""
    import hashlib

    from lit_safety.members import client

    db = tmp_path_factory.mktemp("mlflow-template") / "mlflow.db"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{db}")
        client()
    made = hashlib.sha256(db.read_bytes()).hexdigest()
    yield db
    # a test that wrote into the template (MLflow's global URI left on it) would leak its runs
    # into every later test's store: that is an error, not a silent shared state
    assert hashlib.sha256(db.read_bytes()).hexdigest() == made, f"{db} was written to by a test"


def private_tracking_store(folder: Path, template: Path) -> str:
    """A private MLflow store in ``folder`` (artifacts beside the database), from ``template``."""
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(template, folder / "mlflow.db")
    return f"sqlite:///{folder / 'mlflow.db'}"


@pytest.fixture
def tracking(tmp_path, monkeypatch, migrated_mlflow_db):
    """A private MLflow store (SQLite + artifacts) for one test, its schema already made."""
    uri = private_tracking_store(tmp_path / "mlruns", migrated_mlflow_db)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    return uri


@pytest.fixture
def fresh_tracking(tmp_path, monkeypatch):
    """A private MLflow store with no database yet: the first client makes its schema."""
    uri = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    return uri


@pytest.fixture
def quick_learner(monkeypatch):
    """The baselines' gradient boosting with fewer rounds and unweighted classes (scikit-learn
    bins weighted samples by weighted percentiles: seconds a fit, even on small data): for
    tests whose answers need neither, so the suite keeps its budget.
    """
    from lit_safety.ensembles import baselines

    monkeypatch.setitem(baselines.LEARNER, "max_iter", 40)
    monkeypatch.setitem(baselines.LEARNER, "class_weight", None)
