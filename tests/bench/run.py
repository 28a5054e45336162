"""``make bench``: every benchmark, figures printed (never asserted)."""

import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from tests.bench import (  # noqa: E402
    bench_data,
    bench_demo,
    bench_ensembles,
    bench_filter,
    bench_methods,
    bench_qp,
    bench_simulator,
    bench_sweep,
    record,
)

SUITES = {
    "data": bench_data.main,
    "methods": bench_methods.main,
    "sweep": bench_sweep.main,
    "ensembles": bench_ensembles.main,
    "filter": bench_filter.main,
    "qp": bench_qp.main,
    "simulator": bench_simulator.main,
    "demo": bench_demo.main,
}


def main() -> None:
    chosen = sys.argv[1:] or list(SUITES)
    for name in chosen:
        print(f"== {name} ==", flush=True)
        record.begin(name)
        SUITES[name]()
    record.save()


if __name__ == "__main__":
    main()
