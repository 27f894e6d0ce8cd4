"""Crash safety end to end (small): collect_demos.py killed with SIGKILL at seeded moments, fresh and
resumed, and a --resume that fills a small tmpfs (skipped where one cannot be mounted).

The 30-kill benchmark is ``python scripts/bench/bench_fault_injection.py``; this runs the same code with 2 kills."""

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
sys.path.insert(0, str(REPO / "scripts" / "bench"))
import bench_fault_injection  # noqa: E402


def test_sigkills_and_a_full_disk_lose_no_committed_episode(tmp_path):
    summary = bench_fault_injection.main(["--kills", "2", "--episodes", "2", "--seed", "1", "--work", str(tmp_path)])
    assert summary["kills"] == 2
    assert summary["loadable"] == summary["identical_after_kill"] == 2
    assert summary["episodes_lost"] == 0 and summary["torn_reads"] == 0
    assert summary["completed_identical"] == summary["chains"] >= 1
    disk = summary["disk_full"]
    if "skipped" in disk:
        pytest.skip(f"full disk: {disk['skipped']}")
    assert disk["exitcode"] == 1 and "No space left on device" in disk["error"]
    assert disk["committed"] == 1 and disk["loadable"] and disk["identical_after_fault"]
    assert disk["episodes_lost"] == 0 and disk["completed_identical"]
