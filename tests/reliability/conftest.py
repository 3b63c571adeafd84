"""Reliability suite (issue 9): shared fixtures and a case counter.

Every bad-input case, every fuzzed input and every kill/resume trial is counted here and the
totals are printed at the end of the pytest run (``reliability:`` lines in the summary), so
``pytest tests/reliability -q`` (add ``-m ""`` for the slow trials) reports how much was tried.
"""

from __future__ import annotations

import hashlib
import sys
from collections import Counter
from pathlib import Path

TESTS = Path(__file__).resolve().parents[1]
for p in (TESTS, TESTS / "io"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

COUNTS: Counter = Counter()
FAILED: Counter = Counter()


def count(kind: str, n: int = 1) -> None:
    """Record ``n`` tried inputs of ``kind`` (bad-input case, fuzzed input, kill trial...)."""
    COUNTS[kind] += n


def pytest_runtest_logreport(report):
    if report.when == "call" and report.failed and "tests/reliability" in report.nodeid:
        FAILED[report.nodeid.split("::")[0]] += 1


def pytest_terminal_summary(terminalreporter):
    if not COUNTS:
        return
    tr = terminalreporter
    tr.section("reliability summary")
    for kind in sorted(COUNTS):
        tr.write_line(f"reliability: {kind}: {COUNTS[kind]}")
    tr.write_line(f"reliability: failing tests: {sum(FAILED.values())}")


def tree_hash(root: Path) -> dict[str, str]:
    """``{relative path: sha256}`` of every file under ``root`` (empty if it does not exist)."""
    root = Path(root)
    if not root.exists():
        return {}
    if root.is_file():
        return {".": hashlib.sha256(root.read_bytes()).hexdigest()}
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }
