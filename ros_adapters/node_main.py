"""The main() of every node: rclpy up, run, down, and the exit code the launcher reads.

run_node serves the nodes that stop where they are on Ctrl-C or SIGTERM; run_until_signal
serves those that must finish their work first (the recorder closes its MCAP, replay lets
reliable readers take the tail)."""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions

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


def run_until_signal(name: str, body: Callable[[threading.Event], int | None], args=None,
                     errors: tuple[type[Exception], ...] = ()) -> int:
    """rclpy.init without its signal handlers: SIGINT and SIGTERM set the event that
    body(stop) watches, so the body ends its work cleanly. Exit 2 with one line
    "name: reason" for an exception of `errors` (bad options or input), body's code (None:
    0) otherwise."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    try:
        rc = body(stop)
        return 0 if rc is None else rc
    except errors as e:
        print(f"{name}: {e}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        rclpy.try_shutdown()
