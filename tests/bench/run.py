"""``make bench``: every benchmark, figures printed (never asserted)."""

import os
import sys
import traceback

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
    failed = []
    for name in chosen:
        print(f"== {name} ==", flush=True)
        record.begin(name)
        try:
            SUITES[name]()
        except Exception:  # one suite's failure loses neither the others nor their figures
            traceback.print_exc()
            failed.append(name)
    record.save()
    if failed:
        sys.exit(f"make bench: {', '.join(failed)} failed (traceback above)")


if __name__ == "__main__":
    main()
