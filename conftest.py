"""Test-wide settings: notebooks run in quick mode (small studio preset), no progress bars.

The repository root goes on ``sys.path`` so that child processes (the
interruption tests start theirs through a forkserver, which inherits the
parent's path) can import the test modules' helpers as ``tests.<module>``;
``python -m pytest`` puts it there by itself, the ``pytest`` command does not.
"""

import os
import sys
from pathlib import Path

ROOT = str(Path(__file__).resolve().parent)


def pytest_configure(config):
    os.environ.setdefault("MOCAPLAB_QUICK", "1")
    os.environ.setdefault("MOCAPLAB_PROGRESS", "0")
    if ROOT not in sys.path:
        sys.path.insert(0, ROOT)
