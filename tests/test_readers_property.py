"""Every reader at a file boundary, fed damaged versions of a real file: truncated, its lines
shuffled, dropped or duplicated, a value retyped, or bytes that are not text. Each version is
either read, or refused with a ``UserError`` (exit 2 on the command line) that names the file;
never another exception, and the reader writes nothing beside it.

The files are the project's own: the fake DeepAccident dataset's label, split and segment files,
a collected dataset's counterfactual labels and ``dataset.json``, an embedding store, and the
shipped specs. 200 examples per reader, derandomized so that CI runs the same ones;
``LIT_SAFETY_FUZZ=5000`` runs 5,000 fresh random ones a reader instead.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lit_safety.errors import UserError
from tests.conftest import checksums

REPO = Path(__file__).resolve().parents[1]
FUZZ = os.environ.get("LIT_SAFETY_FUZZ")  # N: N fresh random examples a reader, not the 200 fixed
EXAMPLES = settings(
    max_examples=int(FUZZ or 200),
    deadline=None,
    derandomize=FUZZ is None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
RETYPED = ["x", "-1", "1.5", "nan", "[]", "{}", "null", "true", "", "9" * 30, "0", "1 2"]
TOKEN = re.compile(r"[A-Za-z_][\w.-]*|-?\d+(?:\.\d+)?")


@st.composite
def damaged(draw, text: str) -> bytes:
    """One damaged version of ``text``."""
    lines = text.splitlines(keepends=True)
    kind = draw(st.sampled_from(["truncate", "shuffle", "drop", "duplicate", "retype", "bytes"]))
    if kind == "truncate":
        return text.encode()[: draw(st.integers(0, max(0, len(text.encode()) - 1)))]
    if kind == "shuffle" and lines:
        return "".join(draw(st.permutations(lines))).encode()
    if kind == "drop" and lines:
        i = draw(st.integers(0, len(lines) - 1))
        return "".join(lines[:i] + lines[i + 1 :]).encode()
    if kind == "duplicate" and lines:
        i, j = draw(st.integers(0, len(lines) - 1)), draw(st.integers(0, len(lines)))
        return "".join(lines[:j] + [lines[i]] + lines[j:]).encode()
    if kind == "retype":
        spans = [m.span() for m in TOKEN.finditer(text)]
        if spans:
            a, b = draw(st.sampled_from(spans))
            return (text[:a] + draw(st.sampled_from(RETYPED)) + text[b:]).encode()
    raw = text.encode()
    at = draw(st.integers(0, len(raw)))
    return raw[:at] + draw(st.binary(min_size=1, max_size=8)) + raw[at:]


def read_or_refuse(read, path: Path, content: bytes, names: str | None = None) -> None:
    """Write ``content`` at ``path``; ``read()`` returns, or raises a ``UserError`` naming the
    file (or ``names``), and leaves the folder as it was."""
    path.write_bytes(content)
    before = checksums(path.parent)
    try:
        read()
    except UserError as e:
        assert (names or path.name) in str(e), f"the error does not name the file: {e}"
    assert checksums(path.parent) == before, "the reader wrote beside the file"


@pytest.fixture(scope="module")
def fake(tmp_path_factory):
    from tests.fake_deepaccident import FakeSpec, make_fake_deepaccident

    return make_fake_deepaccident(tmp_path_factory.mktemp("fake") / "da", FakeSpec())


@pytest.fixture
def work(tmp_path_factory):
    """A folder of the test's own: the checksums before and after read only what it writes."""
    return tmp_path_factory.mktemp("work")


def original(fake: Path, pattern: str) -> tuple[Path, str]:
    path = sorted(fake.rglob(pattern))[0]
    return path, path.read_text()


def test_the_damage_strategy_damages():
    """The strategy yields each kind of damage (a strategy that returned the text unchanged
    would let every reader pass)."""
    text = "a 1\nb 2\nc 3\n"
    seen = set()

    @settings(max_examples=300, derandomize=True, database=None)
    @given(damaged(text))
    def collect(content):
        seen.add(content)

    collect()
    assert b"a 1\nb 2\n" in seen  # dropped or truncated
    assert any(s.count(b"a 1") == 2 for s in seen)  # duplicated
    assert any(not s.isascii() for s in seen)  # not text
    assert len(seen) > 50


# Each reader: (the file a test writes, the real text it starts from, the read[, what an error
# must name, if not the file's name]). ``fake``: the fake DeepAccident dataset.


def split_lists(fake, work):
    from lit_safety.data.scenarios import _read_split_files

    return work / "train.txt", (fake / "train.txt").read_text(), lambda: _read_split_files(work)


def revised_segment_lists(fake, work):
    from lit_safety.data.labels import read_revised

    path = work / "train_revised.txt"
    return path, original(fake, "*_revised.txt")[1], lambda: read_revised(path)


def collision_flags(fake, work):
    from lit_safety.data.segments import read_collision_flags

    path = work / "collision.txt"
    text = original(fake, "collision/*.txt")[1]
    return path, text, lambda: read_collision_flags(path, list(range(20)))


def label_file_control_and_objects(fake, work):
    from lit_safety.data.objects import frame_objects
    from lit_safety.data.scenarios import _read_control

    path = work / "label.txt"
    text = original(fake, "label/*/*.txt")[1]
    return path, text, lambda: (_read_control(path), frame_objects(path, 8))


def counterfactual_labels(fake, work):
    from lit_safety.data.segments import _read_counterfactual

    path = work / "counterfactual.txt"
    text = "".join(
        f"{f} {int(f % 7 != 3)} {int(f != 12)} {'none' if f % 7 else 'ttc'}\n" for f in range(20)
    )
    return path, text, lambda: _read_counterfactual(path, list(range(20)))


def collected_dataset_settings(fake, work):
    """``dataset.json`` as the collector writes it, read back as the closed loop replays it."""
    import json

    from lit_safety.data.collect_config import CollectConfig, replay_settings

    settings = CollectConfig(out=str(work), seconds=8.0).settings()
    text = json.dumps({"name": "collected", "settings": settings}, indent=2)
    return work / "dataset.json", text, lambda: replay_settings(work)


def progress_record(fake, work):
    from lit_safety.data.store import read_progress

    path = work / "progress.json"
    text = '{"done": 64, "key": {"backbone": "ae-conv", "frames": 120}}'
    return path, text, lambda: read_progress(path)


def store_manifest(fake, work):
    from lit_safety.data.embedding import embed
    from lit_safety.data.scenarios import read_scenarios
    from lit_safety.data.store import EmbeddingStore
    from tests.conftest import TinyBackbone

    store = embed(read_scenarios(fake), TinyBackbone("tiny"), progress=False, workers=0).path
    shutil.copytree(store, work, dirs_exist_ok=True)
    text = (work / "manifest.json").read_text()
    read = lambda: EmbeddingStore(work, backbone="tiny")  # noqa: E731
    return work / "manifest.json", text, read, str(work)  # an error names a file of the store


def spec_file(name: str, loader: str):
    def case(fake, work):
        import importlib

        module, _, attr = loader.partition(":")
        load = getattr(importlib.import_module(module), attr)
        path = work / name
        return path, (REPO / "sweeps" / name).read_text(), lambda: load(str(path))

    case.__name__ = f"spec {name}"
    return case


READERS = [
    split_lists,
    revised_segment_lists,
    collision_flags,
    label_file_control_and_objects,
    counterfactual_labels,
    collected_dataset_settings,
    progress_record,
    store_manifest,
    spec_file("closed-loop-demo.yaml", "lit_safety.filter.closed_loop_spec:load_spec"),
    spec_file("ensembles-demo.yaml", "lit_safety.ensembles.spec:load_spec"),
    spec_file("demo.yaml", "lit_safety.sweep.spec:load_spec"),
]


@pytest.mark.parametrize("reader", READERS, ids=[r.__name__ for r in READERS])
def test_a_reader_reads_a_damaged_file_or_refuses_it_naming_the_file(fake, work, reader):
    path, text, read, *names = reader(fake, work)

    @EXAMPLES
    @given(damaged(text))
    def check(content):
        read_or_refuse(read, path, content, *names)

    check()
