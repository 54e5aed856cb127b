"""fed_server under a flood of oversized ModelWeights (issue 10, item 4), and the bound
of ModelWeights.msg that makes it cheap.

Fast DDS refuses them at the transport (ModelWeights.msg is bounded and the readers of
/fed/local_weights have a PREALLOCATED history: ros_adapters/fastdds_profiles.xml), so none
is stored or converted: the server's memory stays put, each refusal is one Fast DDS line in
the server's log, and a genuine update sent after the flood is averaged. Before, 4 of them
took the server from 350 MB to 1 GB, and 20 to 2.6 GB and a crash in rclpy's conversion.
"""

from __future__ import annotations

import struct

import pytest
from graph_util import graph_env, probe_node, spin_until, start, stop
from test_fed_node import FedProbe, agent, assert_weights_equal, server

from fed_server.weights import Architecture
from ros_adapters.convert_fed import MAX_DATA_FLOATS, check_fits
from sim_warehouse.config import ConfigError
from sim_warehouse.kinds import N_ACTIONS
from wms_scheduler.agent_weights import agent_architecture, agent_update
from wms_scheduler.observation import observation_size
from wms_scheduler.ppo import PPO, PPOConfig

pytestmark = pytest.mark.slow  # builds PPO agents (torch's first use: seconds) or a graph

FLOOD, FLOOD_MB, PEAK_LIMIT_MB = 4, 100, 600
REFUSED_LINE = "is larger than the history payload size"  # Fast DDS, once per sample


def oversized(n_floats: int) -> bytes:
    """The CDR of a ModelWeights whose data is n_floats zeros, as a peer with an unbounded
    copy of the type sends it (our generated class refuses to build one)."""
    from rclpy.serialization import serialize_message
    from wms_msgs.msg import ModelWeights

    marker = struct.pack("<f", 1234.5)
    raw = serialize_message(ModelWeights(sender="warehouse_1", data=[1234.5]))
    i = raw.index(marker)  # the data: a uint32 count, then the floats, 4-aligned
    return raw[:i - 4] + struct.pack("<I", n_floats) + bytes(4 * n_floats) + raw[i + 4:]


def peak_rss_mb(pid: int) -> float:
    """The process's peak resident set (VmHWM), MB."""
    with open(f"/proc/{pid}/status") as f:
        kb = next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
    return kb / 1024


def test_the_bound_holds_the_largest_models_with_margin_and_refuses_a_bigger_one():
    def arch(observation: str, robots: int, network: str) -> Architecture:
        return agent_architecture(PPO(observation_size(observation, robots),
                                      [N_ACTIONS] * robots, PPOConfig(network=network)))

    # the largest the presets build (14 robots at most): per_robot (any fleet), rich mlp
    largest = [arch("per_robot", 14, "per_robot"), arch("rich", 14, "mlp")]
    for a in [*largest, arch("paper", 300, "mlp"), arch("rich", 100, "mlp")]:
        check_fits(a)
    assert MAX_DATA_FLOATS >= 2 * max(a.size for a in largest)
    bound = r"has \d+ floats: wms_msgs/ModelWeights carries at most 262144$"
    with pytest.raises(ConfigError, match=bound):
        check_fits(arch("rich", 102, "mlp"))  # the node stops at start: exit 2, one line
    with pytest.raises(ConfigError, match="architecture id characters"):
        check_fits(Architecture("x" * 1025, (("w", (2,)),)))


@pytest.mark.ros
def test_oversized_updates_are_refused_at_the_transport_and_cost_no_memory(tmp_path):
    from rclpy.duration import Duration
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from wms_msgs.msg import ModelWeights

    env = graph_env()
    with probe_node(env) as (node, executor):
        fed = FedProbe(node, executor)
        flood = node.create_publisher(ModelWeights, "/fed/local_weights", QoSProfile(
            depth=FLOOD, reliability=ReliabilityPolicy.RELIABLE))
        proc = start(server(warehouses=[1], fed__m_bar=1), env, tmp_path / "server.log")
        try:
            fed.round(0)
            fed.global_version(0)
            assert spin_until(executor, lambda: flood.get_subscription_count() >= 1)
            before = peak_rss_mb(proc.pid)
            junk = oversized(FLOOD_MB * 2**20 // 4)
            for _ in range(FLOOD):
                flood.publish(junk)
            assert flood.wait_for_all_acked(Duration(seconds=60)), "the flood was not taken"
            del junk
            update = agent_update(agent(11), 1, 0, 5, key=None)
            fed.send(update)
            averaged = fed.global_version(1)
            peak = peak_rss_mb(proc.pid)
            assert proc.poll() is None, "the server died in the flood"
        finally:
            stop(proc)
    assert peak < PEAK_LIMIT_MB, f"peak RSS {peak:.0f} MB (before the flood {before:.0f} MB)"
    assert_weights_equal(averaged, update.arrays())
    log = (tmp_path / "server.log").read_text()
    assert log.count(REFUSED_LINE) == FLOOD, log[-2000:]
