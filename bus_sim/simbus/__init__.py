"""A simulated CAN bus as a python-can interface: arbitration, wire time, load, CAN errors.

Its job: carry CAN frames between python-can buses in one process as a real channel would,
frame by frame with the wire time, arbitration order, error handling and statistics of one
CAN channel (the ``can.interface`` entry point ``simbus``). It is a transport layer: it may
import python-can, the protocol layer :mod:`dbc` (its error base class) and its own modules,
nothing else of ``bus_sim`` (no runner, node or scenario code). Its modules import one
another without a cycle, type-only imports included: each imports only modules before it
in ``arbitration``, ``bitcount``, ``controller``, ``faults``, ``stats``, ``port``,
``routes``, ``wallclock``, ``medium``, ``registry``, ``bus`` (and this ``__init__`` imports them all).

Open it like any python-can bus (the ``can.interface`` entry point ``simbus``)::

    bus = can.Bus(interface="simbus", channel="bess0")            # shared medium "bess0"
    m = Medium("bess0", bitrate=250_000)                          # a run's private medium
    node = can.Bus(interface="simbus", channel="bess0", medium=m, can_filters=[...])

The pieces (one job per module):

- :class:`Medium` (:mod:`.medium`): one channel's wire. ``clock="lockstep"`` (default for a
  private medium): a driver calls ``medium.run_until(t_s)`` once per tick; the call is a
  *slot* with a wire budget from the previous call to ``t_s``; pending frames go out lowest
  arbitration key first while the wire becomes free before ``t_s``; frames that do not fit
  go out later and arrive *late* (in priority order). ``clock="sim"`` (default for a shared
  medium opened by name, so python-can tools work without a driver): each ``send()`` is
  transmitted at once on a simulated clock advancing by wire time; ``clock="wall"``: real
  time, a thread of the medium (:mod:`.wallclock`) delivers each frame when its EOF has ended
  on the wall clock (epoch-second timestamps), lowest identifier first among the frames
  waiting for the wire, one transmit buffer per identifier, load per second of wall time.
  Delivered messages carry as ``timestamp`` the time (s) their EOF ended.
- :class:`SimBus` (:mod:`.bus`): a ``can.BusABC`` controller on a medium: ``send``,
  ``recv`` (a queue per bus) or ``set_listener(callable)`` (synchronous delivery in
  arbitration order, no threads), ``can_filters``/``set_filters`` evaluated at transmission
  (a receiver gets only what its filters accept; routes are cached per identifier),
  ``receive_own_messages``, ``receive_error_frames``, ``state`` (ACTIVE / PASSIVE / ERROR =
  bus-off), ``restart()``, ``controller`` (TEC, REC, counts), ``tx_fifo``.
- :class:`~.port.Port` (:mod:`.port`): a controller's place on a medium, made and held by its
  bus: its counters, delivery sink and options, and the transmit state the medium owns. The
  medium and the routes see buses only through ports (and python-can's public ``filters``).
- Bits of a frame on the wire, hence its wire time (:mod:`.bitcount`): classic frames
  bit-exact as :func:`bus_sim.busload.exact_frame_bits` (CRC-15 and stuffing through byte
  tables, cached by content); CAN FD with the documented
  model (arbitration phase at ``bitrate``, data phase at ``data_bitrate``, fixed-stuffed
  CRC-17/21). Arbitration order (:mod:`.arbitration`): ISO 11898-1, standard before extended
  at equal base id, data before remote.
- CAN errors (:mod:`.faults`, :mod:`.controller`): ``medium.corrupt(predicate, times)`` or
  ``medium.error_rate(p, seed)`` destroys transmission attempts: an error frame (counted,
  delivered to ``receive_error_frames`` buses), automatic retransmission, TEC +8 / -1 and
  REC +1 / -1, error-passive above 127, bus-off above TEC 255 (the controller's frames are
  dropped; it recovers after 128 x 11 recessive bits or on ``restart()``). The same
  identifier from two controllers in one arbitration is a collision (counted): identical
  frames merge, different ones end in a bit error (both retry) unless the losers are
  error-passive.
- Statistics (:mod:`.stats`): ``medium.stats`` (:class:`ChannelStats`): frames, bits, busy
  time, load per slot (mean, worst), late frames (count, max and mean lateness, a log),
  collisions, error frames, retransmissions, dropped frames, per-controller TEC/REC/state;
  ``summary()``; a :class:`SimBusOverloadWarning` the first time a slot overflows.
- :mod:`.routes`: the receivers of each identifier, from the filters, cached (exact
  single-identifier filters are indexed, so 127 filtered nodes cost a look-up per frame).
- :mod:`.registry`: shared media by channel name (created on first open, removed when the
  last bus closes, like python-can's virtual interface).

Driving it from threads: in lockstep a frame sent by a thread after ``run_until`` returned
belongs to the next slot; nodes that must answer within the slot are listeners.

Delivery shares one ``can.Message`` per frame among all its receivers (a second object only
for a sender's own echo): receivers must not mutate it. ``send()`` copies the caller's
message, so the caller may reuse its own.
"""

from __future__ import annotations

from .arbitration import accepts, arbitration_key
from .bitcount import BitCache, classic_bits, fd_bits, frame_bits
from .bus import SimBus
from .controller import Controller, ErrorState
from .faults import Corrupt, ErrorRate, WireFaultError
from .medium import CLOCKS, Medium, MediumError
from .port import Port
from .registry import shared_channels, shared_medium
from .stats import ChannelStats, LateFrame, SimBusOverloadWarning, SlotStats

__all__ = [
    "CLOCKS",
    "BitCache",
    "ChannelStats",
    "Controller",
    "Corrupt",
    "ErrorRate",
    "ErrorState",
    "LateFrame",
    "Medium",
    "MediumError",
    "Port",
    "SimBus",
    "SimBusOverloadWarning",
    "SlotStats",
    "WireFaultError",
    "accepts",
    "arbitration_key",
    "classic_bits",
    "fd_bits",
    "frame_bits",
    "shared_channels",
    "shared_medium",
]
