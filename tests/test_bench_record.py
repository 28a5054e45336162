"""`make bench`'s figures as data: each run appends its rows, with the machine, one header."""

import csv

from tests.bench import record


def test_figures_are_appended_with_the_machine_and_their_ratio(tmp_path):
    path = tmp_path / "results" / "bench.csv"
    record.begin("qp")
    record.record("one QP", 5.0, "µs", "daqp called directly", 20.0, "1 row")
    record.record("wrong answers", 0, "instances")
    assert record.save(path) == path
    record.begin("filter")
    record.record("heads + QP p99", 1.5, "ms", "target", 1.0)
    record.save(path)
    assert record.save(path) is None  # nothing new: nothing written
    text = path.read_text()
    assert text.count("date,git_commit") == 1
    rows = list(csv.DictReader(text.splitlines()))
    assert [(r["suite"], r["figure"]) for r in rows] == [
        ("qp", "one QP"),
        ("qp", "wrong answers"),
        ("filter", "heads + QP p99"),
    ]
    assert [r["ratio"] for r in rows] == ["0.25", "", "1.5"]
    assert rows[0]["anchor_value"] == "20" and rows[1]["anchor"] == ""
    machine = record.machine()
    for r in rows:
        assert r["cpu_capability"] == machine["cpu_capability"] and r["cores"] == machine["cores"]
        assert r["date"] and r["torch"]
    assert not list(path.parent.glob("*.tmp"))  # written by a replace, no partial file left
