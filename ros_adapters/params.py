"""Node parameters <-> core configuration, shared by the nodes."""

from __future__ import annotations

from rcl_interfaces.msg import ParameterDescriptor

from sim_warehouse.config import WarehouseConfig

# Accept ints where floats are expected (and the reverse): the core checks every value
# and names the key, which is clearer than rclpy's type error.
_ANY_TYPE = ParameterDescriptor(dynamic_typing=True)


def declare(node, defaults: dict) -> dict:
    """Declare parameters with defaults; return their values (flat names)."""
    for name, value in defaults.items():
        node.declare_parameter(name, value, _ANY_TYPE)
    return {name: node.get_parameter(name).value for name in defaults}


def warehouse_config(node) -> WarehouseConfig:
    """The warehouse this node serves, from its parameters; ConfigError if a value is bad."""
    return WarehouseConfig.from_params(declare(node, WarehouseConfig().to_params()))
