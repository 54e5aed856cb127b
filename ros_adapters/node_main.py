"""The main() of every node: rclpy up, run, down, and the exit code the launcher reads.

run_node serves the nodes that stop where they are on Ctrl-C or SIGTERM (rclpy's signal
handlers shut the context down, which ends their spin); run_until_signal serves those that
must finish their work first (the recorder closes its MCAP, replay lets reliable readers
take the tail). Both go through one core, _main: bad ROS arguments (a malformed
--params-file) or configuration exit 2 with one line "name: reason", giving up waiting
(TimeoutError) 1, Ctrl-C and SIGTERM 0, and rclpy is shut down once, by shutdown().
Before anything else it fixes glibc's mmap threshold (fix_mmap_threshold)."""

from __future__ import annotations

import ctypes
import re
import signal
import sys
import threading
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from sim_warehouse.config import ConfigError

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2

_shutdown_lock = threading.Lock()
# rcl's errors end in the C source locations they passed through: no use to a user
_C_LOCATION = re.compile(r",? at \S+\.c:\d+")
_M_MMAP_THRESHOLD = -3   # glibc malloc.h
MMAP_THRESHOLD_BYTES = 128 * 1024
"""glibc's default: every allocation this large or larger is an mmap of its own"""


def fix_mmap_threshold() -> bool:
    """Keep glibc's mmap threshold at its default for the whole process (mallopt turns its
    dynamic adjustment off); False where there is no glibc.

    glibc raises the threshold (up to 32 MB) whenever a large mmapped block is freed, which
    torch's import and a new agent do; after that Fast DDS's sample buffers (a ModelWeights
    writer or reader keeps up to 64 of 1.1 MB, ros_adapters/qos.py) come from the heap,
    zeroed there, so resident from the start: 23 MB of a learning WMS, 406 MB in all
    against 382 MB with the threshold fixed (./wms bench --only ros). As mmaps they take
    memory only as samples fill them."""
    try:
        return bool(ctypes.CDLL(None).mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))
    except (OSError, AttributeError):   # no C library to load, or not glibc's
        return False


def run_node(name: str, body: Callable[[], None], args=None) -> int:
    """rclpy.init, body(), shutdown. Exit 2 with one line for bad arguments or
    configuration, 1 when the node gave up waiting (TimeoutError), 0 otherwise (Ctrl-C and
    SIGTERM included)."""
    return _main(name, body, args, SignalHandlerOptions.ALL)


def run_until_signal(name: str, body: Callable[[threading.Event], int | None], args=None,
                     errors: tuple[type[Exception], ...] = ()) -> int:
    """rclpy.init without its signal handlers: SIGINT and SIGTERM set the event that
    body(stop) watches, so the body ends its work cleanly. Exit 2 with one line
    "name: reason" for bad arguments or configuration or an exception of `errors` (bad
    options or input), body's code (None: 0) otherwise."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return _main(name, lambda: body(stop), args, SignalHandlerOptions.NO, errors)


def _main(name: str, body: Callable[[], int | None], args, handlers: SignalHandlerOptions,
          errors: tuple[type[Exception], ...] = ()) -> int:
    """Both mains: init, body, the exit code, and shutdown whatever happened."""
    usage_errors: tuple[type[Exception], ...] = (ConfigError, *errors)
    fix_mmap_threshold()
    try:
        _init(args, handlers)
        rc = body()
        return EXIT_OK if rc is None else rc
    except usage_errors as e:
        print(f"{name}: {e}", file=sys.stderr)
        return EXIT_USAGE
    except TimeoutError as e:
        print(f"{name}: {e}", file=sys.stderr)
        return EXIT_FAILURE
    except (KeyboardInterrupt, ExternalShutdownException):
        return EXIT_OK
    finally:
        shutdown()


def _init(args, handlers: SignalHandlerOptions) -> None:
    """rclpy.init; ConfigError of one line for bad ROS arguments. rcl's own parser checks
    them first: rcl_init would also log a line of its own before raising."""
    try:
        remove_ros_args(args)
    except _rclpy.RCLInvalidROSArgsError as e:
        reason = _C_LOCATION.sub("", str(e)).removeprefix("Failed to parse ROS arguments: ")
        raise ConfigError(f"bad ROS arguments: {reason}") from None
    rclpy.init(args=args, signal_handler_options=handlers)


def shutdown() -> None:
    """Shut rclpy's default context down unless it is down already; idempotent, and safe
    against a shutdown by another thread.

    rclpy.try_shutdown checks ok() and then shuts down, not atomically: rclpy's signal
    handler shuts the context down from a thread of its own (Ctrl-C, SIGTERM), and when
    that lands between the check and the shutdown, rcl raises "rcl_shutdown already
    called". Whoever came first, the context is down, which is all we want."""
    with _shutdown_lock:
        try:
            rclpy.try_shutdown()
        except _rclpy.RCLError:
            if rclpy.ok():
                raise
            rclpy.try_shutdown()   # a no-op now, but rclpy forgets the shut-down context
