"""The protocol checks of a DUT, from what :class:`bus_sim.conformance.monitor.DutWatch` kept.

Each function gives one or more :class:`bus_sim.conformance.verdict.Check` rows (docs: the
module docstring of :mod:`bus_sim.conformance`); ``first tick`` is the first tick the DUT
was found wrong at: the tick its frame answers (a late or rejected frame: the Sync it
answers, not the one it arrived in), the tick a missing frame was due, the tick an NMT
command was sent.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable

from bus_sim.conformance.monitor import OPERATIONAL, Arrival, DutWatch, NmtSent
from bus_sim.conformance.verdict import FAIL, NA, PASS, Check
from bus_sim.core.bootup import DUPLICATE_GAP_S

START, STOP, RESETS = 0x01, 0x02, (0x81, 0x82)
BOOT_UP, STOPPED, PRE_OPERATIONAL = 0, 4, 127
#: A Start during the run is answered by this many ticks after its first Meas (the node is
#: live again from the next tick: its Meas and Sync come then; one tick of slack).
START_SLACK_TICKS = 1
#: An NMT command sent this close to the run's last tick may find no answer before the run
#: ends: a Stop or reset without one there is not judged.
END_SLACK_TICKS = 2
#: The simulator's drop reasons, by the class of the verdict table's rows (SecOC's: a MAC that
#: does not match is ``mac``; a stale freshness value, a frame repeated or replayed, is the
#: counter's row, as a repeated alive counter is on a plain bus).
REJECTED: dict[str, tuple[str, ...]] = {
    "crc": ("bad_crc",),
    "counter": ("repeated_counter", "stale_counter", "stale_freshness"),
    "mac": ("bad_mac",),
    "range": ("bad_value",),
    "length": ("wrong_length",),
    "stale": ("stale_answer",),
}
#: The deviation rows: (message, signal).
DEVIATIONS = (("Est", "PowerEstimate"), ("Est", "SocEstimate"), ("Cmd", "PowerSetpoint"))


def _ticks(ticks: Iterable[int]) -> str:
    ks = sorted(set(ticks))
    shown = ", ".join(map(str, ks[:5]))
    return shown + (f", ... ({len(ks)} ticks)" if len(ks) > 5 else "")


def _run(w: DutWatch) -> list[Arrival]:
    """The frames that arrived during the run (after the first Sync)."""
    return [a for a in w.arrivals if a.tick is not None]


def _at(a: Arrival) -> int:
    """The tick ``a`` arrived in (-1: the start-up)."""
    return -1 if a.tick is None else a.tick


def _answers(a: Arrival) -> int:
    """The tick ``a`` answers (its arrival tick when it answers none)."""
    return _at(a) if a.answers is None else a.answers


# ---------------------------------------------------------------------------------- NMT
def boot_up(w: DutWatch) -> Check:
    """One boot-up at the start-up (answering the reset communication, or its own start), and
    during the run one per reset the simulator sent it, beside one late announcement."""
    name = "boot-up"
    first = [a for a in w.arrivals if a.tick is None and a.state == BOOT_UP]
    if not first:
        return Check(
            name,
            FAIL,
            None,
            "start-up: no boot-up (Heartbeat state 0) answered the simulator's reset communication",
        )
    events = [(a.wall_s, "boot", a.tick) for a in _run(w) if a.state == BOOT_UP]
    events += [
        (n.wall_s, "reset", n.tick) for n in w.nmt if n.tick is not None and n.command in RESETS
    ]
    credit, boots, resets = 1, 0, 0
    for _, what, tick in sorted(events, key=lambda e: e[0]):
        if what == "reset":
            credit, resets = credit + 1, resets + 1
            continue
        boots += 1
        credit -= 1
        if credit < 0:
            return Check(
                name,
                FAIL,
                tick,
                f"a boot-up at tick {tick} no reset asked for "
                f"({boots} boot-ups, {resets} resets in the run: one per reset)",
            )
    return Check(
        name, PASS, None, f"{len(first)} at the start-up, {boots} in the run ({resets} resets sent)"
    )


def pre_operational(w: DutWatch) -> Check:
    """Before the start-up's Start: heartbeats of state 127 only, never two closer than the
    simulator's duplicate-sender gap; none at all is allowed (silent until started)."""
    name = "pre-operational"
    start = next((n.wall_s for n in w.nmt if n.tick is None and n.command == START), math.inf)
    beats = [
        a
        for a in w.arrivals
        if a.tick is None and a.kind == "Heartbeat" and a.state != BOOT_UP and a.wall_s < start
    ]
    wrong = [a for a in beats if a.state != PRE_OPERATIONAL]
    if wrong:
        return Check(
            name,
            FAIL,
            None,
            f"start-up: a Heartbeat with state {wrong[0].state} "
            "before Start (waiting for Start: state 127, PreOperational)",
        )
    if not beats:
        return Check(
            name, PASS, None, "no pre-operational heartbeat (silent until started: allowed)"
        )
    times = [a.stamp if a.stamp > 0 else a.wall_s for a in beats]
    gaps = [b - a for a, b in zip(times, times[1:])]
    if gaps and min(gaps) < DUPLICATE_GAP_S:
        return Check(
            name,
            FAIL,
            None,
            f"start-up: two pre-operational heartbeats "
            f"{min(gaps):.3f} s apart (at least {DUPLICATE_GAP_S:g} s: faster ones "
            "read as two senders of the node-ID)",
        )
    spacing = f", at least {min(gaps):.2f} s apart" if gaps else ""
    return Check(
        name,
        PASS,
        None,
        f"{len(beats)} heartbeat{'s' if len(beats) != 1 else ''} of state 127 before Start{spacing}",
    )


def start(w: DutWatch, last_tick: int) -> Check:
    """Each Start is answered: the start-up's by the answer to Sync(0) (the node must be
    operational when Meas(0) and Sync(0) come), one during the run by the answer to the first
    Sync with a Meas after it (one tick of slack)."""
    name = "start"
    starts = [n for n in w.nmt if n.command == START]
    if not starts:
        return Check(name, NA, None, "no Start sent")
    cmds = [a for a in w.arrivals if a.kind == "Cmd" and a.answers is not None]
    answered = 0
    for s in starts:
        after = 0 if s.tick is None else s.tick + 1
        due = min((k for k in w.meas_ticks if k >= after), default=None)
        if due is None or due > last_tick:
            continue  # the run ended (or the node got no Meas) before it could answer
        deadline = due + (0 if s.tick is None else START_SLACK_TICKS)
        interrupted = any(
            n.command != START and n.wall_s > s.wall_s and n.tick is not None and n.tick <= deadline
            for n in w.nmt
        )
        if interrupted or deadline > last_tick:
            continue
        if any(due <= _answers(a) <= deadline for a in cmds if a.wall_s > s.wall_s):
            answered += 1
            continue
        when = "the start-up's Start" if s.tick is None else f"Start at tick {s.tick}"
        waiting = [a for a in w.arrivals if a.wall_s > s.wall_s and a.state == PRE_OPERATIONAL]
        later = [_answers(a) for a in cmds if a.wall_s > s.wall_s]
        why = f"no answer to Sync({due})"
        if waiting:
            why += f"; still pre-operational (Heartbeat state 127 at tick {waiting[0].tick})"
        why += f"; first Cmd after it at tick {min(later)}" if later else "; no Cmd after it"
        return Check(name, FAIL, due, f"{when}: {why}")
    return Check(
        name,
        PASS,
        None,
        f"{answered} of {len(starts)} Start commands answered in time"
        + (f" (first Cmd at tick {min(_answers(a) for a in cmds)})" if cmds else ""),
    )


def _judged(n: NmtSent, last_tick: int) -> bool:
    return n.tick is None or n.tick < last_tick - END_SLACK_TICKS


def stop(w: DutWatch, last_tick: int) -> Check:
    """Each Stop is confirmed by a Heartbeat of state 4, and a stopped node answers no Sync
    (no Est, Cmd or Diag) until it is reset or started again."""
    name = "stop"
    stops = [n for n in w.nmt if n.command == STOP]
    if not stops:
        return Check(name, NA, None, "no Stop sent (the DUT was never declared lost)")
    for s in stops:
        until = min(
            (n.wall_s for n in w.nmt if n.wall_s > s.wall_s and n.command != STOP), default=math.inf
        )
        confirm = next(
            (a for a in w.arrivals if s.wall_s < a.wall_s < until and a.state == STOPPED), None
        )
        if confirm is None and not _judged(s, last_tick):
            continue  # the run ended before it could answer
        if confirm is None:
            return Check(
                name,
                FAIL,
                s.tick,
                f"Stop at tick {s.tick}: no Heartbeat of state 4 (stopped) confirmed it",
            )
        spoke = [
            a
            for a in w.arrivals
            if confirm.wall_s < a.wall_s < until and a.kind in ("Est", "Cmd", "Diag")
        ]
        if spoke:
            return Check(
                name,
                FAIL,
                spoke[0].answers,
                f"stopped at tick {s.tick}, it sent "
                f"{spoke[0].kind} at tick {spoke[0].tick} (a stopped node sends "
                "heartbeats only)",
            )
    return Check(
        name,
        PASS,
        None,
        f"{len(stops)} Stop(s) confirmed by a stopped Heartbeat (first at tick {stops[0].tick})",
    )


def reset(w: DutWatch, last_tick: int) -> Check:
    """Each reset during the run is answered by a boot-up."""
    name = "reset"
    resets = [n for n in w.nmt if n.tick is not None and n.command in RESETS]
    if not resets:
        return Check(name, NA, None, "no reset sent during the run")
    boots = [a.wall_s for a in w.arrivals if a.state == BOOT_UP]
    for r in resets:
        if not any(b > r.wall_s for b in boots) and _judged(r, last_tick):
            return Check(name, FAIL, r.tick, f"reset at tick {r.tick}: no boot-up followed")
    return Check(
        name,
        PASS,
        None,
        f"{len(resets)} reset(s) answered by a boot-up (first at tick {resets[0].tick})",
    )


def heartbeat(w: DutWatch) -> Check:
    """In every tick the DUT answered on time, its Diag and Heartbeat (state 5) come exactly
    when the reference sends them (``tick % 10 == 0``; event mode staggered by node-ID)."""
    name = "heartbeat"
    by_tick: dict[int, list[Arrival]] = {}
    for a in _run(w):
        by_tick.setdefault(_at(a), []).append(a)
    judged, wrong = 0, []
    for k, ref in sorted(w.ref.items()):
        got = by_tick.get(k, [])
        if not any(a.kind == "Cmd" and a.answers == k for a in got):
            continue  # not answered on time: the other rows say so
        judged += 1
        beats = [a for a in got if a.kind == "Heartbeat" and a.state == OPERATIONAL]
        states = {a.state for a in got if a.kind == "Heartbeat" and a.state is not None}
        states -= {OPERATIONAL, BOOT_UP}
        diags = [a for a in got if a.kind == "Diag"]
        for kind, sent in (("Diag", diags), ("Heartbeat", beats)):
            due = kind in ref.kinds
            if due != bool(sent):
                wrong.append((k, f"{kind} {'missing' if due else 'not due'}"))
        if states:
            wrong.append((k, f"Heartbeat state {sorted(states)[0]} while answering"))
    if not judged:
        return Check(name, NA, None, "no tick answered on time")
    if wrong:
        k, what = wrong[0]
        return Check(
            name,
            FAIL,
            k,
            f"tick {k}: {what} (Diag and Heartbeat state 5 every "
            f"{w.shadow.config.heartbeat_ticks} ticks); {len(wrong)} such finding(s)",
        )
    beats_due = sum("Heartbeat" in w.ref[k].kinds for k in w.ref)
    return Check(
        name,
        PASS,
        None,
        f"{judged} ticks judged, Diag and Heartbeat in each of the {beats_due} due",
    )


# ---------------------------------------------------------------------------------- ticks
def _silent_from(x) -> int:
    return 0 if x.last_heard is None else x.last_heard + 1


def _silenced(w: DutWatch, x) -> bool:
    """The DUT sent frames in the ticks it was silent for before loss ``x``, and the
    simulator's own faults damaged every one: the simulator did not hear it, it spoke."""
    sent = [a for a in _run(w) if _silent_from(x) <= _at(a) <= x.tick]
    return bool(sent) and all(a.faulted is not None for a in sent)


def liveness(w: DutWatch, lost: list) -> Check:
    """The simulator never declared the DUT lost (silent for ``silence_ticks``)."""
    name = "liveness"
    mine = [x for x in lost if x.node == w.node]
    ours = [x for x in mine if _silenced(w, x)]
    mine = [x for x in mine if x not in ours]
    if not mine:
        if ours:  # it sent, the simulator's own faults damaged every frame of it
            x = ours[0]
            return Check(
                name,
                PASS,
                None,
                f"declared lost at tick {x.tick} only because the simulator's own faults damaged "
                f"every frame it sent from tick {_silent_from(x)} ({len(ours)} such loss(es)): "
                "not judged",
            )
        return Check(name, PASS, None, "never declared lost")
    x = mine[0]
    silent = 0 if x.last_heard is None else x.last_heard + 1
    boots = [_at(a) for a in _run(w) if a.state == BOOT_UP and _at(a) >= x.tick]
    back = f", rejoined at tick {boots[0]} (boot-up)" if boots else ", not back"
    more = f"; lost {len(mine)} times" if len(mine) > 1 else ""
    return Check(
        name,
        FAIL,
        silent,
        f"declared lost at tick {x.tick} (silent from tick {silent}){back}{more}",
    )


def missing(w: DutWatch, last_tick: int) -> Check:
    """An Est or Cmd the reference sent for a tick that the DUT never sent (on time, late or
    rejected)."""
    name = "missing"
    sent: dict[str, set[int]] = {"Est": set(), "Cmd": set()}
    for a in _run(w):
        if a.kind in sent and a.answers is not None:
            sent[a.kind].add(a.answers)
    gone: dict[str, list[int]] = {}
    for kind in sent:
        due = [k for k, ref in w.ref.items() if kind in ref.kinds and k <= last_tick]
        gone[kind] = sorted(k for k in due if k not in sent[kind])
    if not any(gone.values()):
        return Check(name, PASS, None, f"every Est and Cmd the reference sent ({len(w.ref)} ticks)")
    first = min(k for ks in gone.values() for k in ks)
    parts = [f"{kind} of {len(ks)} ticks ({_ticks(ks)})" for kind, ks in gone.items() if ks]
    return Check(name, FAIL, first, "never sent: " + "; ".join(parts))


def late(w: DutWatch, realtime: bool) -> Check:
    """An Est or Cmd that arrived after its tick's reply window: lockstep, after the window
    closed (the simulator collects a tick until every live node's Cmd is in, at most the reply
    timeout; a later tick's window took the frame and dropped it as an answer to a stale
    Sync); real time, after Sync(k+1) (the converter takes it a period late)."""
    name = "late"
    slow = [
        a
        for a in _run(w)
        if a.kind in ("Est", "Cmd") and a.answers is not None and _at(a) > a.answers
    ]
    window = "after Sync(k+1)" if realtime else "after its tick's reply window had closed"
    if not slow:
        return Check(name, PASS, None, f"none {window}")
    first = min(slow, key=_answers)
    by = Counter(a.kind for a in slow)
    worst = max(_at(a) - _answers(a) for a in slow)
    return Check(
        name,
        FAIL,
        first.answers,
        f"{first.kind}({first.answers}) arrived at tick "
        f"{first.tick}, {window}; "
        + ", ".join(f"{k} {n}" for k, n in sorted(by.items()))
        + f" late, up to {worst} ticks",
    )


def order(w: DutWatch) -> Check:
    """``Cmd(k)`` is the DUT's last frame of tick k (PROTOCOL.md section 4: the lockstep
    simulator stops collecting at it, so a frame after it is taken, or dropped, one tick late):
    no Est(k), nor the Diag or Heartbeat due at k, after it."""
    name = "order"
    after: int | None = None  # the tick of the last Cmd, until a frame of another tick
    wrong: list[tuple[int, str]] = []
    for a in _run(w):
        if a.kind == "Cmd":
            after = a.answers
            continue
        if a.kind == "Est":
            if after is not None and a.answers == after:
                wrong.append((after, "Est"))
            after = None if a.answers != after else after
            continue
        operational = a.kind == "Diag" or a.state == OPERATIONAL
        ref = w.ref.get(after) if after is not None else None
        if operational and after is not None and ref is not None and a.kind in ref.kinds:
            wrong.append((after, a.kind))
    if not wrong:
        return Check(name, PASS, None, "Cmd last in every tick")
    k, kind = wrong[0]
    return Check(
        name,
        FAIL,
        k,
        f"{kind}({k}) after Cmd({k}): Cmd must be the node's last "
        f"frame of a tick; {len(wrong)} frame(s) out of order",
    )


def _after_silence(w: DutWatch, a: Arrival) -> int | None:
    """How many of its transmission slots the DUT left out before ``a`` (its previous frame of
    that kind, any verdict), when that is 4 or more: the receivers' rule then drops the
    first frame after the silence (``stale_counter``, docs/PROTOCOL.md section 3), a frame
    whose counter is right; None otherwise."""
    before = [
        b for b in w.arrivals if b.kind == a.kind and b.wall_s < a.wall_s and b.tick is not None
    ]
    if not before:
        return None
    per = w.shadow.config.heartbeat_ticks if a.kind == "Diag" else 1
    slots = _answers(a) // per - _answers(before[-1]) // per
    return slots if slots >= 4 else None


def _after_damage(w: DutWatch, a: Arrival) -> bool:
    """The DUT's previous frame of ``a``'s kind was damaged by the simulator's own fault: the
    receivers' rule may then drop ``a`` (``stale_counter``: its counter steps over the frames
    the simulator could not take), a frame whose counter is right."""
    before = [b for b in w.arrivals if b.kind == a.kind and b.wall_s < a.wall_s]
    return bool(before) and before[-1].faulted is not None


def rejected(w: DutWatch, secured: bool) -> list[Check]:
    """The DUT's frames the simulator dropped, one row per class of drop reason; a frame the
    receivers' rule drops after a silence of the DUT (a stopped node's first Diag after its
    rejoin) is no fault of the DUT's and is only said, nor is a frame the simulator's own
    fault damaged (:mod:`bus_sim.conformance.dutfaults`: said in the row of its reason)."""
    out = []
    dropped = [a for a in _run(w) if a.verdict not in (None, "ok")]
    ours = [a for a in dropped if a.faulted is not None]
    dropped = [a for a in dropped if a.faulted is None]
    known = {r for reasons in REJECTED.values() for r in reasons}
    classes = {**REJECTED, "other": ()}
    for cls, reasons in classes.items():
        name = f"rejected: {cls}"
        if cls == "mac" and not secured:
            out.append(Check(name, NA, None, "no SecOC profile: the frames carry no MAC"))
            continue
        hit = [
            a
            for a in dropped
            if (a.verdict in reasons) or (cls == "other" and a.verdict not in known)
        ]
        excused = [a for a in hit if a.verdict == "stale_counter" and _after_silence(w, a)]
        hit = [a for a in hit if a not in excused]
        notes = []
        if excused:
            which = ", ".join(
                f"{k} {n}" for k, n in sorted(Counter(a.kind for a in excused).items())
            )
            notes.append(
                f"stale_counter after a silence of 4 or more slots ({which}, first at tick "
                f"{_answers(excused[0])}): the receivers' rule, not the DUT's fault"
            )
        after = [a for a in hit if a.verdict == "stale_counter" and _after_damage(w, a)]
        hit = [a for a in hit if a not in after]
        mine = [
            a for a in ours if (a.verdict in reasons) or (cls == "other" and a.verdict not in known)
        ] + after
        if mine:
            which = ", ".join(
                f"{k} {n}"
                for k, n in sorted(
                    Counter(f"{a.faulted or a.verdict} {a.kind}" for a in mine).items()
                )
            )
            notes.append(
                f"{len(mine)} damaged by the simulator's own faults, or dropped by the "
                f"receivers' rule right after such a frame ({which}): not judged"
            )
        note = "; ".join(notes)
        if not hit:
            out.append(Check(name, PASS, None, f"none; {note}" if note else "none"))
            continue
        first = min(hit, key=_answers)
        why = Counter(str(a.verdict) for a in hit)
        kinds = Counter(a.kind for a in hit)
        text = ", ".join(f"{r} {n}" for r, n in sorted(why.items()))
        text += " (" + ", ".join(f"{k} {n}" for k, n in sorted(kinds.items())) + ")"
        text += f"; first: {first.kind} answering tick {first.answers}"
        out.append(Check(name, FAIL, first.answers, text + (f"; {note}" if note else "")))
    return out


def deviation(w: DutWatch, tolerance: float, realtime: bool, bounds_only: bool) -> list[Check]:
    """The DUT's Est and Cmd values the simulator took against the reference's of the same
    tick: the largest |difference| and the first tick over ``tolerance``."""
    out = []
    for kind, signal in DEVIATIONS:
        name = f"{kind}.{signal}"
        devs: list[tuple[int, float, float | None, float | None]] = []
        for a in _run(w):
            ref = w.ref.get(a.answers) if a.answers is not None else None
            if a.kind != kind or a.verdict != "ok" or ref is None or kind not in ref.signals:
                continue
            if a.faulted is not None:
                continue  # the simulator's own fault changed it
            mine, theirs = (a.signals or {}).get(signal), ref.signals[kind].get(signal)
            if mine is None or theirs is None:
                dev = 0.0 if mine is theirs else math.inf  # SNA on one side only
            else:
                dev = abs(float(mine) - float(theirs))
            devs.append((_answers(a), dev, mine, theirs))
        if not devs:
            out.append(
                Check(
                    name, NA, None, f"no {kind} of the DUT taken at a tick the reference answered"
                )
            )
            continue
        k_max, d_max, _, _ = max(devs, key=lambda d: d[1])
        summary = f"max {d_max:.3g} at tick {k_max} over {len(devs)} ticks"
        if bounds_only:
            out.append(Check(name, NA, None, f"--bounds-only (another algorithm): {summary}"))
            continue
        if realtime:
            out.append(Check(name, NA, None, f"real time (inputs race the reference's): {summary}"))
            continue
        over = [d for d in devs if d[1] > tolerance * (1 + 1e-9)]
        if not over:
            out.append(Check(name, PASS, None, f"{summary}; tolerance {tolerance:g}"))
            continue
        k, _, mine, theirs = over[0]
        out.append(
            Check(
                name,
                FAIL,
                k,
                f"{len(over)} of {len(devs)} ticks over the tolerance "
                f"{tolerance:g}; tick {k}: DUT {mine} vs reference {theirs}; "
                f"{summary}",
            )
        )
    return out


def judge(
    w: DutWatch,
    *,
    last_tick: int,
    lost: list,
    realtime: bool,
    tolerance: float,
    bounds_only: bool,
    secured: bool = False,
) -> list[Check]:
    """Every protocol and deviation row of one DUT, in the table's order."""
    return [
        boot_up(w),
        pre_operational(w),
        start(w, last_tick),
        stop(w, last_tick),
        reset(w, last_tick),
        heartbeat(w),
        liveness(w, lost),
        missing(w, last_tick),
        late(w, realtime),
        order(w),
        *rejected(w, secured),
        *deviation(w, tolerance, realtime, bounds_only),
    ]
