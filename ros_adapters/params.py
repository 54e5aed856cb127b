"""Node parameters <-> core configuration, and their validation at run time, shared by
the nodes."""

from __future__ import annotations

from collections.abc import Callable

from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult

from sim_warehouse.config import WarehouseConfig

# Accept ints where floats are expected (and the reverse): the core checks every value
# and names the key, which is clearer than rclpy's type error.
_ANY_TYPE = ParameterDescriptor(dynamic_typing=True)
# rclpy's own parameters, which rclpy applies itself (its TimeSource reads use_sim_time)
_RCLPY_PARAMS = ("use_sim_time",)


def declare(node, defaults: dict) -> dict:
    """Declare parameters with defaults; return their values (flat names)."""
    for name, value in defaults.items():
        node.declare_parameter(name, value, _ANY_TYPE)
    return {name: node.get_parameter(name).value for name in defaults}


def warehouse_config(node) -> WarehouseConfig:
    """The warehouse this node serves, from its parameters; ConfigError if a value is bad."""
    return WarehouseConfig.from_params(declare(node, WarehouseConfig().to_params()))


def validate_on_set(node, check: Callable[[dict], str | None] | None = None,
                    runtime: tuple[str, ...] = ()) -> None:
    """The node's set-parameters callback, the same for every node: a change of a
    parameter outside `runtime` is refused as read at start-up only; changes of `runtime`
    parameters go to check(changes: {name: value}), a core function that returns the
    one-line reason to refuse them or None to accept. A node that applies a change (the
    WMS's policy swap) does so in check, after the core accepted it: rclpy stores the
    values only once this callback said yes."""

    def on_set(params) -> SetParametersResult:
        changes = {p.name: p.value for p in params if p.name not in _RCLPY_PARAMS}
        fixed = [name for name in changes if name not in runtime]
        reason: str | None
        if fixed:
            reason = f"{', '.join(fixed)}: read at start-up only (restart the node to change)"
        else:
            reason = check(changes) if changes and check is not None else None
        if reason is not None:
            node.get_logger().warning(f"parameter change refused: {reason}")
        return SetParametersResult(successful=reason is None, reason=reason or "")

    node.add_on_set_parameters_callback(on_set)
