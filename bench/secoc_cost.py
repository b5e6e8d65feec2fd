"""The cost of SecOC-style authenticated frames, and the attack table with security off and on.

    python bench/secoc_cost.py [--frames N] [--hours H] [--attack-hours H] [--skip-attacks]

1. CPU microseconds per frame (best of 5): the AES-CMAC alone, ``protect`` (plain Est ->
   secured frame: decode, pack, MAC) and ``verify`` (rebuild freshness, check MAC and
   freshness, re-encode the plain frame) of an Est frame, per profile.
2. Bus load on the simulated bus (exact stuffing; CAN FD frames with their data phase at
   2 Mbit/s) of Case 4 and fleet127 over the first ``--hours`` h, per profile: offered load
   mean and worst tick (the Diag ticks), frames late.
3. The attack table: Case 1 over ``--attack-hours`` h with one attack at a time (the rows of
   docs/secoc.md), security off / classic / fd: attack frames sent, attack frames accepted
   (off: crossed unchecked), drops by reason, the largest change of any node's Ehat, Phat and
   set-point against the same run without the attack, the largest |set-point|, the lowest SoC.
"""

from __future__ import annotations

import argparse
import re
import tempfile
import time
from pathlib import Path

import numpy as np

from bus_sim.logs.log_trace import load_run
from bus_sim.runners.simbus_lockstep import run_simbus
from dbc.codec import get_codec
from dbc.secoc.cmac import Authenticator, mac_input
from dbc.secoc.endpoint import SecocEndpoint
from dbc.secoc.keys import all_keys, node_keys, simulation_keys
from hil_scenarios.loader import loads_scenario

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "hil_scenarios"
PROFILES = ("off", "classic", "fd")

ATTACKS = {
    "Est forged (chosen value, next counter)": """
[[faults]]
kind = "forge"
node = 2
t_h = 0.0
messages = ["Est"]
power = 0.5
soc = 0.2
""",
    "Est forged inside the funnel (+0.9 rho_inf)": """
[[faults]]
kind = "forge"
node = 2
t_h = 0.0
messages = ["Est"]
offset = 0.0045
""",
    "Est of 16 ticks before replayed": """
[[faults]]
kind = "replay"
node = 2
t_h = 0.0
messages = ["Est"]
ticks_back = 16
""",
    "Cmd of node 1 forged at 5.0/h": """
[[faults]]
kind = "forge"
node = 1
t_h = 0.0
messages = ["Cmd"]
power = 5.0
""",
    "old log (1 h earlier) replayed (Sync, Meas, Cmd)": """
[[faults]]
kind = "replay"
t_h = 0.0
messages = ["Sync", "Meas", "Cmd"]
earlier_run = true
ticks_back = 360
""",
    "insider: node 2 compromised (+0.05 SoC)": """
[[faults]]
kind = "compromised"
node = 2
t_h = 0.0
soc_offset = 0.05
""",
}


def _best(fn, n: int, repeat: int = 5) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn(n)
        best = min(best, time.perf_counter() - t0)
    return best / n * 1e6


def mac_costs(n: int) -> None:
    codec = get_codec()
    ids = [1, 2, 3, 4]
    ring = simulation_keys(0, all_keys(ids))
    auth = Authenticator(bytes(16))
    data = mac_input(0x181, bytes(8), 1, 12345, 0)
    print(
        f"AES-CMAC of a {len(data)}-byte MAC input: {_best(lambda k: [auth.mac(data) for _ in range(k)], n):.2f} us"
    )
    print(f"{'profile':8} {'protect Est us':>15} {'verify Est us':>14}")
    for profile in ("classic", "fd"):
        tx = SecocEndpoint(profile, ring.subset(node_keys(1, [2, 4]), "1"), node_id=1,
                           node_ids=ids, neighbours=[2, 4], epoch=1)  # fmt: skip
        tx.sync_tick = 0
        plains = [codec.encode("Est", 1, {"PowerEstimate": 0.06, "SocEstimate": 0.5}, counter=k)
                  for k in range(16)]  # fmt: skip

        def protect(k, tx=tx, plains=plains):
            for i in range(k):
                tx.sync_tick = i
                tx._last_tx.clear()
                tx.protect(plains[i & 15])

        secured = []
        for i in range(n):
            tx.sync_tick = i
            secured.append(tx.protect(plains[i & 15]))

        def verify(k, secured=secured, profile=profile):
            rx = SecocEndpoint(profile, ring.subset(node_keys(2, [1, 3]), "2"), node_id=2,
                               node_ids=ids, neighbours=[1, 3], epoch=1)  # fmt: skip
            for i in range(k):
                rx.sync_tick = i
                assert rx.verify(secured[i]) is not None

        print(f"{profile:8} {_best(protect, n):15.2f} {_best(verify, n):14.2f}")


def _variant(path: Path, profile: str, hours: float, extra: str = "", name: str = "") -> object:
    text = path.read_text()
    text = re.sub(r"(?m)^duration_h = .*$", f"duration_h = {hours}", text)
    text = re.sub(r"(?ms)^\[security\].*?(?=^\[|\Z)", "", text)
    text = re.sub(r"(?ms)^\[\[faults\]\].*", "", text) if extra else text
    text += f'\n[security]\nprofile = "{profile}"\nseed = 1\n' + extra
    return loads_scenario(text, source=str(path), base_dir=path.parent, name=name or path.stem)


def bus_loads(hours: float) -> None:
    print(
        f"\nbus load on the simulated bus, first {hours} h (exact stuffing; FD data phase 2 Mbit/s)"
    )
    print(f"{'scenario':10} {'profile':8} {'bitrate':>8} {'mean':>7} {'worst':>7} {'late':>5}")
    for name in ("case4", "fleet127"):
        for profile in PROFILES:
            sc = _variant(SCEN / f"{name}.toml", profile, hours)
            run = run_simbus(sc, None)
            rep = run.bus[0]
            late = run.result.timeouts
            print(f"{name:10} {profile:8} {sc.timing.bitrate:8d} {rep.offered_mean:7.1%} "
                  f"{rep.offered_worst:7.1%} {late:5d}")  # fmt: skip


def _trace(profile: str, hours: float, extra: str, tmp: str):
    sc = _variant(SCEN / "case1.toml", profile, hours, extra, name="attack")
    log = str(Path(tmp) / f"{profile}.mcap")
    run = run_simbus(sc, log)
    return run.result.security or {}, load_run(log).trace


def attack_table(hours: float) -> None:
    """Each attack against the same run without it (same profile): how far the attack moved
    any node's estimates and set-points."""
    print(f"\nattack table: Case 1, first {hours} h, one attack per row; changes against the run "
          "without the attack")  # fmt: skip
    head = (
        f"{'attack':44} {'profile':8} {'sent':>6} {'accepted':>8} {'bad_mac':>8} {'stale':>6} "
        f"{'dEhat':>7} {'dPhat':>7} {'dP':>7} {'|P|max':>6} {'SoCmin':>6}"
    )
    print(head)
    with tempfile.TemporaryDirectory() as tmp:
        base = {p: _trace(p, hours, "", tmp)[1] for p in PROFILES}
        for label, extra in ATTACKS.items():
            for profile in PROFILES:
                sec, tr = _trace(profile, hours, extra, tmp)
                b = base[profile]
                d_e = np.abs(tr.ehat - b.ehat).max()
                d_p = np.abs(tr.phat - b.phat).max()
                d_set = np.abs(tr.power - b.power).max()
                drops = sec.get("drops", {})
                print(
                    f"{label:44} {profile:8} {sec.get('attack_frames_total', 0):6d} "
                    f"{sec.get('forged_accepted', 0):8d} {drops.get('bad_mac', 0):8d} "
                    f"{drops.get('stale_freshness', 0):6d} {d_e:7.4f} {d_p:7.4f} {d_set:7.4f} "
                    f"{np.abs(tr.power).max():6.3f} {tr.soc.min():6.3f}"
                )


def insider_table(hours: float) -> None:
    """hil_scenarios/case1_wmsr.toml (5 nodes, complete graph): one compromised node (+0.05 on
    both its Est values, valid MAC) with the resilient rule off (F = 0) and on (F = 1)."""
    path = SCEN / "case1_wmsr.toml"
    lie = '\n[[faults]]\nkind = "compromised"\nnode = 2\nt_h = 0.0\n'
    lie += "soc_offset = 0.05\npower_offset = 0.05\n"
    print(f"\ninsider: {path.name}, first {hours} h; honest nodes' errors after 3.6 h and the "
          "compromised node's pull on them")  # fmt: skip
    print(f"{'F':>2} {'attacker':>8} {'|Ehat-Ea|':>10} {'|Phat-Pa|':>10} {'escapes':>7} "
          f"{'pull Ehat':>9} {'pull Phat':>9}")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        for f in (0, 1):
            traces = {}
            for attack in (False, True):
                text = path.read_text().replace("resilient_f = 1", f"resilient_f = {f}")
                text = re.sub(r"(?m)^duration_h = .*$", f"duration_h = {hours}", text)
                sc = loads_scenario(text + (lie if attack else ""), source=str(path),
                                    base_dir=path.parent)  # fmt: skip
                log = str(Path(tmp) / f"{f}{attack}.mcap")
                run_simbus(sc, log)
                tr = traces[attack] = load_run(log).trace
                honest = [i for i, n in enumerate(tr.node_ids) if n != 2]
                after = tr.t >= 3.6
                e = np.abs(tr.ehat[:, honest] - tr.soc.mean(axis=1, keepdims=True))[after].max()
                p = np.abs(tr.phat[:, honest] - tr.load.mean(axis=1, keepdims=True))[after].max()
                pull = ("", "")
                if attack:
                    pe = np.abs(tr.ehat - traces[False].ehat)[:, honest].max()
                    pp = np.abs(tr.phat - traces[False].phat)[:, honest].max()
                    pull = (f"{pe:.4f}", f"{pp:.4f}")
                print(f"{f:2d} {str(attack):>8} {e:10.4f} {p:10.4f} {len(tr.violations):7d} "
                      f"{pull[0]:>9} {pull[1]:>9}")  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=5000)
    p.add_argument("--hours", type=float, default=0.1, help="bus-load horizon, h")
    p.add_argument("--attack-hours", type=float, default=2.0, help="attack-table horizon, h")
    p.add_argument("--skip-attacks", action="store_true")
    args = p.parse_args()
    mac_costs(args.frames)
    bus_loads(args.hours)
    if not args.skip_attacks:
        attack_table(args.attack_hours)
        insider_table(max(args.attack_hours, 5.0))


if __name__ == "__main__":
    main()
