"""The CANopen NMT state machine of a node (CiA 301), frames in, state out.

States, as the node's heartbeat (0x700 + node id, DLC 1) carries them:

=================  =====  ===========================================================
boot-up            0      sent once after a reset, never a lasting state
stopped            4      heartbeat only: no Est, no Cmd, no Diag; NMT commands obeyed
operational        5      every frame of the node
pre-operational    0x7F   heartbeat only, waiting for "start"
=================  =====  ===========================================================

NMT commands (id 0x000, data ``[command specifier, node id or 0 for every node]``):

=====  ========================  ===========================================================
0x01   start remote node         pre-operational or stopped -> operational
0x02   stop remote node          -> stopped
0x80   enter pre-operational     -> pre-operational
0x81   reset node                the node's state is cleared, boot-up, then pre-operational
0x82   reset communication       the node's communication state is cleared, as reset node
=====  ========================  ===========================================================

After a reset a node passes through boot-up (it announces itself with a boot-up heartbeat when
it is a process of its own, ``bess-hil node``) into pre-operational; a *self-starting* node
(``auto_start``, every bess-hil node) goes on to operational at once, the others wait for the
NMT master's "start". A ``bess-hil node`` process is *held* (:meth:`Nmt.hold_for_start`) until
its first "start": held, it boots into pre-operational after every reset (the simulator's
reset communication at its start included: one boot-up, then pre-operational heartbeats,
bus_sim/cli/node_cmd.py) and does not stop by itself; once started, a later reset (the
``reboot`` fault, or the simulator's reset of a stopped node) starts it by itself, so a reboot
costs no more ticks than in the simulator's own process. The end of a run (``RunEnd``,
:mod:`dbc.layout`) holds it again when it stays for the next run. The node also stops by itself
(:meth:`Nmt.stop_self`) when it hears no Sync for its configured time or its clock jumped (it
was paused).

An NMT command is an unauthenticated frame on id 0x000: any sender on the bus can stop or reset
any node (README: NMT).
"""

from __future__ import annotations

from enum import IntEnum

import can

#: CANopen NMT command frame id.
NMT_ID = 0x000


class NmtState(IntEnum):
    """NMT state as the heartbeat carries it (CiA 301)."""

    BOOT_UP = 0
    STOPPED = 4
    OPERATIONAL = 5
    PRE_OPERATIONAL = 0x7F


class NmtCommand(IntEnum):
    """NMT command specifier (first data byte of an id 0x000 frame)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


def nmt_frame(cmd: NmtCommand, node_id: int) -> can.Message:
    """The NMT command frame ``cmd`` for ``node_id`` (0: every node)."""
    return can.Message(arbitration_id=NMT_ID, data=bytes([cmd, node_id]), is_extended_id=False)


#: What the node must do for a command, besides the state change.
RESETS = (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION)


def parse_command(data: bytes, node_id: int) -> NmtCommand | None:
    """The command of an NMT frame's ``data`` if it addresses ``node_id`` (or every node);
    None for a frame of another node, a wrong length or an unknown specifier."""
    if len(data) != 2 or data[1] not in (0, node_id):
        return None
    try:
        return NmtCommand(data[0])
    except ValueError:
        return None


class Nmt:
    """One node's NMT state; :meth:`command` applies a received command.

    ``auto_start``: after a reset the node enters operational by itself (else pre-operational,
    waiting for "start"), unless it is :attr:`held` (never started since
    :meth:`hold_for_start`). Counters: :attr:`commands` (commands obeyed, by name),
    :attr:`self_stops` (stops by the node's own Sync-silence rule).
    """

    def __init__(self, auto_start: bool = True) -> None:
        self.auto_start = auto_start
        self.held = False  # waiting for its first "start" (hold_for_start)
        self.state = NmtState.BOOT_UP
        self.commands: dict[str, int] = {}
        self.self_stops = 0
        self.boot()

    def boot(self) -> None:
        """The end of a reset: boot-up, then pre-operational (operational if self-starting and
        not held)."""
        start = self.auto_start and not self.held
        self.state = NmtState.OPERATIONAL if start else NmtState.PRE_OPERATIONAL

    def hold_for_start(self) -> None:
        """Wait in pre-operational for the master's "start" (the first boot of a process, and
        a process that stays for the next run): resets boot into pre-operational until then."""
        self.held = True
        self.state = NmtState.PRE_OPERATIONAL

    @property
    def operational(self) -> bool:
        return self.state == NmtState.OPERATIONAL

    def command(self, cmd: NmtCommand) -> bool:
        """Apply ``cmd``; True when the node must reset (the caller clears its state and calls
        :meth:`boot`). The state after a reset is set by :meth:`boot`."""
        name = cmd.name.lower()
        self.commands[name] = self.commands.get(name, 0) + 1
        if cmd == NmtCommand.START:
            self.state = NmtState.OPERATIONAL
            self.held = False
        elif cmd == NmtCommand.STOP:
            self.state = NmtState.STOPPED
        elif cmd == NmtCommand.ENTER_PRE_OPERATIONAL:
            self.state = NmtState.PRE_OPERATIONAL
        return cmd in RESETS

    def stop_self(self) -> bool:
        """The node stops by itself (no Sync heard for its time, or its clock jumped); True
        when this changed the state. A held node (not started yet, or waiting for the next
        run) has no run to stop from: it stays pre-operational."""
        if self.state == NmtState.STOPPED or self.held:
            return False
        self.state = NmtState.STOPPED
        self.self_stops += 1
        return True
