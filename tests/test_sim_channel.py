"""``bess-hil sim`` logs its frames on the channel its ``run`` metadata records.

The simulator runs through ``bus_sim.runners`` (``run_sim``) like every other mode. Its log is
read back with the ``mcap`` library itself (not bess-hil's reader): the ``/can/<channel>``
topics, the ``channel`` field of every frame and the ``run`` metadata's ``channel`` must agree
(before, the frames said ``can0`` whatever ``-c`` was). The nodes are threads of this process
on python-can's virtual bus that announce themselves as ``bess-hil node`` does.
"""

from __future__ import annotations

import json
import os
import threading

import can
from mcap.reader import make_reader
from scenario_files import shortened

from bms_node.agent import NodeAgent
from bms_node.node import BmsNode, NodeConfig
from bus_sim.cli import main
from hil_scenarios.loader import load_scenario


class AnnouncingNodes:
    """Every node of ``scenario`` a :class:`NodeAgent` on its own virtual bus, held
    pre-operational, announcing itself (one boot-up, then its pre-operational heartbeat) until
    the simulator starts it."""

    def __init__(self, scenario, channel: str) -> None:
        self.nodes, self.buses, self.agents = [], [], []
        for nid in scenario.node_ids:
            node = BmsNode(NodeConfig.from_scenario(scenario, nid))
            node.nmt.hold_for_start()
            node.announce = True
            bus = can.Bus(interface="virtual", channel=channel)
            self.nodes.append(node)
            self.buses.append(bus)
            self.agents.append(NodeAgent(node, bus))
        self.stop = threading.Event()
        self.announcer = threading.Thread(target=self._announce)

    def _announce(self) -> None:
        for node, bus in zip(self.nodes, self.buses):  # as bess-hil node: one boot-up, ...
            bus.send(node.boot_frame())
        while not self.stop.wait(0.5) and not all(n.nmt.operational for n in self.nodes):
            for node, bus in zip(self.nodes, self.buses):  # ... then its pre-operational
                if node.nmt.held:  # heartbeat every 0.5 s (faster reads as two senders)
                    bus.send(node.heartbeat())

    def __enter__(self) -> AnnouncingNodes:
        for agent in self.agents:
            agent.start()
        self.announcer.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.announcer.join(10)
        for agent in self.agents:
            agent.stop()
        for bus in self.buses:
            bus.shutdown()


def logged_channels(path) -> tuple[str, set[str], set[str]]:
    """``(run metadata channel, /can/ topic suffixes, channel fields of the frames)``."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        topics: set[str] = set()
        fields: set[str] = set()
        for _schema, channel, message in reader.iter_messages():
            if not channel.topic.startswith("/can/"):
                continue
            topics.add(channel.topic.removeprefix("/can/"))
            record = json.loads(message.data)
            fields.add(record["channel"])
    return meta["run"]["channel"], topics, fields


def test_sim_logs_the_channel_its_metadata_records(tmp_path, capsys):
    path = shortened("case1", tmp_path, 0.02)  # 8 ticks
    channel = f"sim-channel-{os.getpid()}"
    out = tmp_path / "sim.mcap"
    argv = ["sim", str(path), "-i", "virtual", "-c", channel, "-o", str(out), "-q",
            "--startup-timeout", "30", "--timeout", "5"]  # fmt: skip
    with AnnouncingNodes(load_scenario(path), channel):
        code = main(argv)
    assert code == 0, capsys.readouterr().err
    recorded, topics, fields = logged_channels(out)
    assert recorded == channel
    assert topics == {channel}, topics
    assert fields == {channel}, fields
    assert f"log: {out}" in capsys.readouterr().out
