"""Markers and shared fixtures of the suite.

Markers (registered here, so `--strict-markers` passes; `./wms test --fast` deselects both):
  ros   the test starts ROS node processes or an rclpy graph (each on its own domain);
  slow  the test runs ./wms commands as subprocesses (each re-execs the launcher and imports
        the stack), trains, or simulates long: more than about a second on this machine.
A file that is all one kind says so once, in its `pytestmark`; otherwise each test is marked.
`./wms test` (CI) runs everything and prints the 25 slowest tests: mark a new slow one.
"""

from __future__ import annotations

import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "ros: starts ROS node processes or an rclpy graph")
    config.addinivalue_line(
        "markers", "slow: runs ./wms commands as subprocesses, trains, or simulates long")


@pytest.fixture
def capture_updates():
    """capture_updates(trainer) -> {sender: arrays}: what each warehouse of a
    FederatedTrainer sends its server core, recorded on the way in (the core still
    receives it)."""

    def capture(trainer) -> dict:
        sent = {}
        receive = trainer.core.receive

        def recording(update, now):
            sent[update.sender] = update.arrays()
            return receive(update, now)

        trainer.core.receive = recording
        return sent

    return capture
