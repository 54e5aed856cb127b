"""The main() of every node: rclpy up, run, down, and the exit code the launcher reads."""

from __future__ import annotations

import sys
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException

from sim_warehouse.config import ConfigError


def run_node(name: str, body: Callable[[], None], args=None) -> int:
    """rclpy.init, body(), shutdown. Exit 2 with one line for bad configuration, 1 when the
    node gave up waiting (TimeoutError), 0 otherwise (Ctrl-C and SIGTERM included)."""
    rclpy.init(args=args)
    try:
        body()
        return 0
    except ConfigError as e:
        print(f"{name}: {e}", file=sys.stderr)
        return 2
    except TimeoutError as e:
        print(f"{name}: {e}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        rclpy.try_shutdown()
