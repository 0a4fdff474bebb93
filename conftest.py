"""Test-wide settings: notebooks run in quick mode (small studio preset), no progress bars."""

import os


def pytest_configure(config):
    os.environ.setdefault("MOCAPLAB_QUICK", "1")
    os.environ.setdefault("MOCAPLAB_PROGRESS", "0")
