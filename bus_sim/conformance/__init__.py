"""Conformance of a device under test: ``bess-hil sim SCENARIO --dut N``.

The simulator runs, for each DUT node-ID N, the reference node (bess-hil's own
:class:`bms_node.node.BmsNode` for N) in shadow, fed exactly the frames the DUT receives on the
bus (Sync, its Meas, its neighbours' Est, NMT), and judges the DUT tick by tick. Several DUTs
are judged each on its own. One job per module:

:mod:`.bustap`   the bus wrapper that shows the watcher every frame the simulator's bus carries
:mod:`.secview`  with SecOC: the simulator's own frames read back, each DUT's own endpoint
:mod:`.dutfaults` the fault rows at a DUT, applied by the simulator on its bus
:mod:`.watcher`  the run's one watcher (the tap's and the fault layer's listener)
:mod:`.monitor`  per DUT: the shadow, the DUT's frames, the NMT commands sent to it
:mod:`.checks`   the protocol and deviation checks
:mod:`.series`   the network's figures per tick (a trace, as the log gives) for the bounds
:mod:`.bounds`   ``--bounds-only``: the paper's bounds for the DUT's own estimates
:mod:`.verdict`  the verdict table, what the log keeps (``/dut/verdict``, ``/dut/reference``,
                 ``dut_finding`` events)
:mod:`.junit`    ``--junit FILE``
:mod:`.figure`   ``bess-hil report``'s figure of a DUT against the reference

The checks (one row each; the first tick each failed at is named):

================== ==========================================================================
boot-up            one boot-up at the start-up (answering the reset communication), one per
                   reset during the run (and one late announcement), no more
pre-operational    before Start: Heartbeat state 127 only, never two closer than 0.35 s (none
                   at all is allowed)
start              the start-up's Start answered by the answer to Sync(0); a Start during the
                   run by the answer to the first Sync with a Meas after it (+1 tick)
stop               each Stop confirmed by a stopped Heartbeat (state 4); no Est, Cmd, Diag
                   while stopped
reset              each reset during the run answered by a boot-up
heartbeat          Diag and Heartbeat (state 5) in exactly the ticks the reference sends them,
                   judged in the ticks the DUT answered on time
liveness           never declared lost (silent for ``silence_ticks``)
missing            no Est or Cmd the reference sent for a tick is absent (never sent at all)
late               no Est or Cmd after its tick's reply window
order              Cmd(k) is the DUT's last frame of tick k (docs/PROTOCOL.md section 4: a rule,
                   the lockstep simulator stops collecting the tick at the last Cmd)
rejected: <class>  frames the simulator dropped, by reason: crc, counter (repeated, stale;
                   SecOC: a stale freshness value), mac (SecOC: a MAC that does not match),
                   range (a value outside its table), length, stale (an answer to a stale
                   Sync), other; a frame the simulator's own fault damaged is said, not judged
Est.PowerEstimate, the largest |DUT - reference| of the values the simulator took, and the
Est.SocEstimate,   first tick over the tolerance (``--tolerance``, default
Cmd.PowerSetpoint  :data:`DEFAULT_TOLERANCE`)
funnel, power      ``--bounds-only`` (a DUT that runs another algorithm on purpose): the
error, SoC error   paper's bounds for the DUT's own estimates (:mod:`.bounds`); the deviation
                   rows are then n/a (their maxima still shown)
================== ==========================================================================

**Lockstep and real time.** Lockstep (``bess-hil sim``) makes every check. There a frame is
*late* when it came after its tick's reply window had closed (the simulator collects a tick
until every live node's Cmd is in, at most the reply timeout ``--timeout`` of wall time): a
later tick's window took it and dropped it as an answer to a stale Sync (so it is also
``rejected: stale``); a lockstep DUT is never late in simulated time, only in wall time (a
stall) or by sending a frame after its Cmd. Real time
(``bess-hil sim --realtime``): a frame is late when it arrived after Sync(k+1), one period of
wall time after its Sync; the simulator still takes it (a period late). The deviation rows
are n/a in real time (their maxima are shown): the reference answers each Sync on receipt,
while a real-time node steps on its own timer and its neighbours' Est race its step, so the
same inputs are not guaranteed; every other check is made, its ticks the simulator's periods.

The default tolerance, one step of the codec's grid: both values are decoded from frames, so
they sit on the 1e-5 grid of ``PowerEstimate``, ``SocEstimate`` and ``PowerSetpoint`` and
differ by whole steps. A DUT whose arithmetic differs from the reference's in the last bits
of a double (another order of the sums, another ``atanh``) computes values within about 1e-15
of the reference's, and rounding to the grid (docs/PROTOCOL.md section 2) can put such a
value one step away when it lies at a half-step tie; it cannot put it two steps away. So a
deviation of one step is rounding, two or more is a different computation. The example node
(examples/dut_node.py) agrees with the reference bit for bit (deviation 0).

**SecOC.** The simulator is the master and holds every key: the shadow reads the wire through
an endpoint of the DUT's own key share, the DUT's frames are verified by the simulator's
endpoint before they are compared, on their decoded signals (:mod:`.secview`).

**Faults.** A DUT applies no fault row (a stock node run as DUT: ``bess-hil node --dut``); the
simulator applies those at a DUT that a simulator can (damage to what the DUT sends, as the
simulator receives it; loss of its own Meas to the DUT, the NMT reset of a ``reboot``) and
refuses the others (bus_sim/runners/dut_faults.py). The shadow is fed what the DUT was fed.
Both are made in lockstep and in real time.
"""

from __future__ import annotations

from bus_sim.conformance.verdict import DutVerdict
from bus_sim.conformance.watcher import Conformance

#: The default ``--tolerance`` on Est and Cmd values: one step of the DBC's grid (above).
DEFAULT_TOLERANCE = 1e-5

__all__ = ["DEFAULT_TOLERANCE", "Conformance", "DutVerdict"]
