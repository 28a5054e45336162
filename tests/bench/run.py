"""``make bench``: every benchmark, figures printed (never asserted)."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from tests.bench import bench_data  # noqa: E402


def main() -> None:
    print("== data ==")
    bench_data.main()


if __name__ == "__main__":
    main()
