"""Puts ``scripts/`` on ``sys.path`` so the benchmarks in this folder import ``_runtime_env`` and the
user-facing scripts (``collect_demos``, ...) the way those scripts import each other."""

import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parents[1]
if str(SCRIPTS) not in sys.path:
    sys.path.insert(0, str(SCRIPTS))
