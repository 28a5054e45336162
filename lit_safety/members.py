"""Members in the MLflow model registry: one registered model per (method, backbone).

A member is stored as ``model.safetensors`` plus ``config.json`` (method name and
hyper-parameters). Loading rebuilds the class from the method registry and loads the state
dict: no pickle, no code from the artifact runs. The default tracking store is
``sqlite:///mlruns/mlflow.db`` with artifacts under ``mlruns/artifacts``; ``MLFLOW_TRACKING_URI``
points elsewhere (a tracking server, for several machines).
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import subprocess
from contextlib import contextmanager
from pathlib import Path

import pandas as pd

from lit_safety.errors import ConfigError, DataError, UserError
from lit_safety.locks import sqlite_init_lock
from lit_safety.methods import create_method

MEMBER_FORMAT = 1
MODEL_FILE, CONFIG_FILE = "model.safetensors", "config.json"
MLRUNS = Path("mlruns")
MEMBER_IN_MODEL = "artifacts/member"  # where an MLflow model of a member keeps its files


class RegistryUnavailable(UserError, RuntimeError):
    """The MLflow tracking store cannot be reached."""


def tracking_uri() -> str:
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{(MLRUNS / 'mlflow.db').resolve()}"


_READY: set[str] = set()


def local_store() -> Path | None:
    """The SQLite file of the tracking store, where it is one."""
    uri = tracking_uri()
    return Path(uri.removeprefix("sqlite:///")) if uri.startswith("sqlite:///") else None


def stored_root(db: Path) -> Path | None:
    """The folder a SQLite store's artifacts were laid out in when it was made (the parent of
    the ``artifacts`` folder its experiments name), or None where none says.
    """
    import sqlite3
    from urllib.parse import unquote, urlparse

    with contextlib.closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as con:
        try:
            rows = con.execute("SELECT artifact_location FROM experiments").fetchall()
        except sqlite3.OperationalError:  # no schema yet
            return None
    for (loc,) in rows:
        path = Path(unquote(urlparse(loc).path)) if loc and loc.startswith("file:") else None
        if path is not None and path.name == "artifacts":
            return path.parent
    return None


def check_not_moved(db: Path) -> None:
    """A store copied or moved with its checkout still names the old folder for every artifact:
    runs would be read from, and written to, the old checkout. Refused, with the fix.
    """
    old = stored_root(db)
    if old is not None and old.resolve() != db.parent.resolve():
        raise RegistryUnavailable(
            f"{db}: this tracking store was made in {old}, and its runs' artifacts are named "
            f"there; this checkout keeps it in {db.parent}. Run `lit-safety members relocate` "
            "to point it at this folder (or set MLFLOW_TRACKING_URI to the old store)"
        )


def relocate_store(db: Path) -> tuple[Path | None, int]:
    """Every path of a moved SQLite store pointed at its new folder: (the old folder, how many
    values changed). Each text column of each table is rewritten in one transaction.
    """
    import sqlite3

    old = stored_root(db)
    new = db.parent.resolve()
    if old is None or old.resolve() == new:
        return old, 0
    pairs = [(Path(old).as_uri(), new.as_uri()), (str(old), str(new))]
    changed = 0
    with sqlite_init_lock(f"sqlite:///{db}"), contextlib.closing(sqlite3.connect(db)) as con:
        with con:
            tables = [
                r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")
            ]
            for table in tables:
                columns = con.execute(f'PRAGMA table_info("{table}")').fetchall()
                for col in (
                    c[1] for c in columns if "CHAR" in c[2].upper() or "TEXT" in c[2].upper()
                ):
                    for before, after in pairs:
                        cur = con.execute(
                            f'UPDATE "{table}" SET "{col}" = replace("{col}", ?, ?) '
                            f'WHERE instr("{col}", ?) > 0',
                            (before, after, before),
                        )
                        changed += cur.rowcount
    return old, changed


def client():
    import mlflow
    from mlflow import MlflowClient

    uri = tracking_uri()
    mlflow.set_tracking_uri(uri)
    if uri in _READY:
        return MlflowClient(uri)
    # a progress bar per downloaded member floods the logs of the ensembles and the closed loop
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    db = local_store()
    if db is not None and db.exists():
        check_not_moved(db)
    with sqlite_init_lock(uri), _bounded_retries():
        c = MlflowClient(uri)
        try:
            c.search_experiments(max_results=1)  # creates or migrates the schema
        except Exception as e:  # any failure to talk to the store
            raise RegistryUnavailable(
                f"MLflow tracking store {uri} cannot be reached: {e}"
                " (set MLFLOW_TRACKING_URI, or unset it for the local mlruns/)"
            ) from e
    _READY.add(uri)
    return c


@contextmanager
def _bounded_retries():
    """The first contact with a tracking server: 2 retries of 10 s at most, the second 2 s after
    the first, not MLflow's default of several minutes, so a wrong or stopped server fails every
    command at once (a refused connection in 4.3 s, where MLflow's backoff of 2 with its jitter
    took 7.4 s). Later requests (a long sweep) keep MLflow's defaults; a value the user set is
    kept.
    """
    mine = {
        k: v
        for k, v in (
            ("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2"),
            ("MLFLOW_HTTP_REQUEST_TIMEOUT", "10"),
            ("MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR", "1"),
            ("MLFLOW_HTTP_REQUEST_BACKOFF_JITTER", "0"),
        )
        if k not in os.environ
    }
    os.environ.update(mine)
    try:
        yield
    finally:
        for k in mine:
            os.environ.pop(k, None)


def check_reachable():
    return client()


def experiment_id(name: str) -> str:
    c = client()
    exp = c.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    location = None
    if tracking_uri().startswith("sqlite:///"):  # artifacts beside the database file
        location = (
            (Path(tracking_uri().removeprefix("sqlite:///")).parent / "artifacts")
            .resolve()
            .as_uri()
        )
    from mlflow.exceptions import MlflowException

    try:
        return c.create_experiment(name, artifact_location=location)
    except MlflowException as e:  # another worker created it between the two calls
        if e.error_code != "RESOURCE_ALREADY_EXISTS":
            raise
        return c.get_experiment_by_name(name).experiment_id


def registered_name(method: str, backbone: str, head: str = "member") -> str:
    """One registered model per (method, backbone); large baselines get their own."""
    return f"{method}-{backbone}" + ("" if head == "member" else f"-{head}")


def pool_alias(pool: str, rank: int) -> str:
    """The alias of a pool's rank-th member (1 = best on validation)."""
    return f"{pool}-{rank}"


def pool_versions(aliases: dict[str, str], pool: str) -> list[tuple[int, str]]:
    """(rank, version) of every pool alias among a registered model's aliases, best first."""
    prefix = pool_alias(pool, 0)[:-1]
    return sorted(
        (int(a[len(prefix) :]), v)
        for a, v in aliases.items()
        if a.startswith(prefix) and a[len(prefix) :].isdigit()
    )


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance() -> dict[str, str]:
    """What a member's numbers depend on besides its seed and config: the code, torch, the
    CPU's vector kernels and torch's thread count. The same seed gives the same member on one
    machine with the same threads; other kernels (AVX2 against AVX-512) or another thread count
    round differently, and training drifts (docs: "Determinism"), so two runs that disagree
    can be told apart by these tags.
    """
    import torch

    return {**_machine(), "torch_threads": str(torch.get_num_threads())}  # threads may change


@functools.cache
def cpu_info() -> dict[str, str]:
    """The first processor's fields of /proc/cpuinfo ("model name", "cpu family", "model", …);
    empty where there is none.
    """
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return {}
    info: dict[str, str] = {}
    for line in lines:
        key, _, value = line.partition(":")
        info.setdefault(key.strip(), value.strip())
    return info


@functools.cache
def _machine() -> dict[str, str]:
    """The parts of ``provenance`` fixed for a process: asked once (git runs a subprocess)."""
    import platform

    import torch

    return {
        "git_commit": git_commit(),
        "torch_version": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cpu_model": cpu_info().get("model name", platform.processor() or platform.machine()),
    }


def save_member(model, folder: str | os.PathLike, split: dict | None = None) -> Path:
    """Write ``model.safetensors`` and ``config.json`` atomically into ``folder``; ``split``: the
    fingerprint of the split it was trained on (``SafetyDataModule.split_fingerprint``).
    """
    from safetensors.torch import save_file  # torch: only where a member is written

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    config = {
        "format": MEMBER_FORMAT,
        "method": model.registered_name,
        "hparams": dict(model.hparams),
        **({"split": split} if split else {}),
    }
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(folder / (MODEL_FILE + ".tmp")))
    (folder / (CONFIG_FILE + ".tmp")).write_text(json.dumps(config, indent=2, sort_keys=True))
    os.replace(folder / (MODEL_FILE + ".tmp"), folder / MODEL_FILE)
    os.replace(folder / (CONFIG_FILE + ".tmp"), folder / CONFIG_FILE)
    return folder


def read_format_json(path: Path, what: str, version: int) -> dict:
    """A saved member's or ensemble's JSON, refused if missing or of another format version."""
    if not path.exists():
        raise FileNotFoundError(f"{path}: not a saved {what} (no {path.name})")
    config = json.loads(path.read_text())
    if config.get("format") != version:
        raise DataError(f"{path}: {what} format {config.get('format')}, expected {version}")
    return config


def load_member_dir(folder: str | os.PathLike):
    """A saved member; ``folder`` holds its files, or is the MLflow model they travel in."""
    from safetensors.torch import load_file  # torch: only where a member is read

    folder = Path(folder)
    if (folder / MEMBER_IN_MODEL / CONFIG_FILE).exists():
        folder = folder / MEMBER_IN_MODEL
    config = read_format_json(folder / CONFIG_FILE, "member", MEMBER_FORMAT)
    model = create_method(config["method"], **config["hparams"])
    model.load_state_dict(load_file(str(folder / MODEL_FILE), device="cpu"))
    return model.eval()


def create_version(
    run_id: str, name: str, tags: dict, artifact: str = "member", model_tags: dict | None = None
) -> str:
    """A new version of ``name`` whose files are the run's ``artifact`` (an MLflow model)."""
    c = client()
    if c.search_registered_models(f"name = '{name}'", max_results=1) == []:
        model_tags = model_tags or {
            "method": tags.get("method", ""),
            "backbone": tags.get("backbone", ""),
        }
        c.create_registered_model(name, tags={k: str(v) for k, v in model_tags.items()})
    source = f"{c.get_run(run_id).info.artifact_uri}/{artifact}"
    version = c.create_model_version(
        name, source=source, run_id=run_id, tags={k: str(v) for k, v in tags.items()}
    )
    return str(version.version)


def download_version(name: str, version: str | int | None = None, alias: str | None = None):
    """(local folder of a registered version's files, ModelVersion), by version or alias."""
    import mlflow

    c = client()
    if alias is not None:
        mv = c.get_model_version_by_alias(name, alias)
    elif version is not None:
        mv = c.get_model_version(name, str(version))
    else:
        raise ConfigError("give a version or an alias")
    return Path(mlflow.artifacts.download_artifacts(artifact_uri=mv.source)), mv


def load_member(name: str, version: str | int | None = None, alias: str | None = None):
    """A registered member by name and version, or by alias; returns (model, ModelVersion).
    Reads safetensors and JSON only: no code from the artifact runs.
    """
    path, mv = download_version(name, version, alias)
    return load_member_dir(path), mv


def list_members(name: str | None = None, kind: str = "member") -> pd.DataFrame:
    """Registered versions as a table: members, or (``kind="ensemble"``) fitted ensembles."""
    c = client()
    query = f"name = '{name}'" if name else ""
    rows, models = [], {}
    for mv in c.search_model_versions(query):
        t = mv.tags
        if (t.get("kind") == "ensemble") != (kind == "ensemble"):
            continue
        if mv.name not in models:  # one query per registered model, not one per version
            models[mv.name] = c.get_registered_model(mv.name)
        aliases = [a for a, v in models[mv.name].aliases.items() if str(v) == str(mv.version)]
        if kind == "ensemble":
            rows.append(
                {
                    "name": mv.name,
                    "version": int(mv.version),
                    "aliases": ",".join(sorted(aliases)),
                    "aggregation": t.get("aggregation"),
                    "members": len(t.get("members", "").split(",")),
                    "val_action_bal": float(t.get("val_action_bal", "nan")),
                    "test_action_bal": float(t.get("test_action_bal", "nan")),
                    "run_id": mv.run_id,
                }
            )
            continue
        rows.append(
            {
                "name": mv.name,
                "version": int(mv.version),
                "aliases": ",".join(sorted(aliases)),
                "method": t.get("method"),
                "backbone": t.get("backbone"),
                "seed": t.get("seed"),
                "head": t.get("head"),
                # the dataset folder it was trained on (members registered before it was tagged:
                # its content hash), and the split's hash, which ensembles check
                "dataset": t.get("data") or t.get("dataset_hash", "")[:12],
                "split_hash": t.get("split_hash", ""),
                "val_bal_acc": float(t.get("val/bal_acc", "nan")),
                "val_action_bal_acc": float(t.get("val/action_bal_acc", "nan")),
                "val_state_bal_acc": float(t.get("val/state_bal_acc", "nan")),
                "run_id": mv.run_id,
            }
        )
    df = pd.DataFrame(rows)
    return df.sort_values(["name", "version"]).reset_index(drop=True) if len(df) else df
