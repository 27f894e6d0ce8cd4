"""Check a LeRobot v3 demo dataset against its own metadata and repair it to its last complete episode.

    python scripts/repair_dataset.py datasets/default_demos           # check; repair if needed
    python scripts/repair_dataset.py datasets/default_demos --check   # check only (exit 1 if damaged)

The repair (``pipeline.data.validate.repair_dataset``) holds the dataset's lock, swaps the repaired
dataset in atomically and keeps the damaged original beside it as hard links; it prints what was
dropped. Exit status 0 when the dataset is (now) consistent, 1 otherwise.
"""

import sys
from dataclasses import dataclass
from pathlib import Path

import _runtime_env  # (before torch)

import tyro  # noqa: E402

from pipeline.data import (DatasetDamagedError, DatasetLock, DatasetLockedError, check_dataset,  # noqa: E402
                           repair_dataset)
from pipeline.data.validate import INFO_PATH  # noqa: E402


@dataclass
class RepairArgs:
    root: tyro.conf.Positional[Path]
    """Dataset directory."""
    check: bool = False
    """Only check: report the problems, change nothing."""
    verbose: bool = False
    """Let third-party warnings and logs through."""


def main(argv=None) -> int:
    args = _runtime_env.parse_cli(RepairArgs, __file__, args=sys.argv[1:] if argv is None else argv, description=__doc__)
    if not (args.root / INFO_PATH).is_file():
        sys.exit(f"repair_dataset: {args.root} is not a LeRobot dataset (no {INFO_PATH})")
    check = check_dataset(args.root)
    if check.ok or args.check:
        print(check.describe())
        return 0 if check.ok else 1
    try:
        with DatasetLock(args.root):
            print(repair_dataset(args.root, check_dataset(args.root)))  # checked again under the lock
    except (DatasetDamagedError, DatasetLockedError) as error:
        sys.exit(f"repair_dataset: {_runtime_env.one_line(error)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
