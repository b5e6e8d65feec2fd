"""SecOC-style authenticated frames: AES-CMAC known answers, keys, freshness, protect/verify."""

from __future__ import annotations

import os
import subprocess
import sys

import can
import pytest
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

from dbc.codec import get_codec
from dbc.errors import KeyFileError
from dbc.secoc.cmac import Authenticator, mac_input
from dbc.secoc.endpoint import SecocEndpoint
from dbc.secoc.freshness import EpochStore, rebuild
from dbc.secoc.keys import (
    all_keys,
    key_id,
    load_key_file,
    node_keys,
    simulation_keys,
    write_key_file,
)
from dbc.secoc_layout import PROFILES, check_profile, secured

RFC4493_KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
RFC4493_MSG = bytes.fromhex(
    "6bc1bee22e409f96e93d7e117393172aae2d8a571e03ac9c9eb76fac45af8e51"
    "30c81c46a35ce411e5fbc1191a0a52eff69f2445df4f9b17ad2b417be66c3710"
)
RFC4493 = {  # RFC 4493 section 4: message length -> AES-CMAC
    0: "bb1d6929e95937287fa37d129b756746",
    16: "070a16b46b4d4144f79bdd9dd04a287c",
    40: "dfa66747de9ae63030ca32611497c827",
    64: "51f0bebf7e3b9d92fc49741779363cfe",
}
IDS = [1, 2, 3, 4]
RING = {1: [2, 4], 2: [1, 3], 3: [2, 4], 4: [1, 3]}


@pytest.mark.parametrize("n", sorted(RFC4493))
def test_cmac_rfc4493_vectors(n):
    assert Authenticator(RFC4493_KEY).mac(RFC4493_MSG[:n]).hex() == RFC4493[n]


@pytest.mark.parametrize("bits", [24, 32, 128])
def test_truncated_mac_is_the_leading_bits_of_cryptography_cmac(bits):
    key = bytes(range(16))
    data = mac_input(0x183, bytes(range(8)), 3, 12345, 0)
    c = CMAC(algorithms.AES(key))
    c.update(data)
    full = c.finalize()
    assert Authenticator(key).truncated(data, bits) == int.from_bytes(full, "big") >> (128 - bits)
    assert data[:2] == b"\x01\x83" and data[-9:] == bytes([0, 0, 0, 3, 0, 0, 0x30, 0x39, 0])


def test_profiles_fit_and_mac_widths():
    for p in PROFILES:
        check_profile(p)
    classic = secured("classic")
    assert {k: s.mac_bits for k, s in classic.items() if s.secured} == {
        "Sync": 24, "Nmt": 32, "RunEnd": 32, "Est": 24, "Meas": 24, "Cmd": 32, "Sense": 24,
        "Soc": 32,
    }  # fmt: skip
    assert not classic["Diag"].secured and not classic["Heartbeat"].secured
    assert all(s.mac_bits == 128 for s in secured("fd").values() if s.secured)


def test_shipped_profile_dbcs_are_generated():
    out = subprocess.run(
        [sys.executable, "-m", "dbc.generate", "--check"], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr


def test_rebuild_window():
    for ref in range(-1, 40):
        for t in range(ref + 2 - 16, ref + 2):
            if t >= 0:
                assert rebuild(t % 16, 4, ref) == t


# ---------------------------------------------------------------------- key files
def test_key_file_round_trip_and_ids(tmp_path):
    path = write_key_file(tmp_path / "keys", all_keys(IDS))
    ring = load_key_file(path)
    assert set(ring.ids()) == set(all_keys(IDS))
    rec = ring.record()
    assert rec["source"] == "file" and "seed" not in rec
    text = path.read_text()
    for kid in rec["key_ids"].values():
        assert kid.split(":")[1] not in text  # a key ID is not a piece of the key


def test_key_file_missing(tmp_path):
    with pytest.raises(KeyFileError, match=r"no such key file"):
        load_key_file(tmp_path / "none")


def test_key_file_readable_by_others(tmp_path):
    path = write_key_file(tmp_path / "keys", ["sync"])
    os.chmod(path, 0o644)
    with pytest.raises(KeyFileError, match=r"mode 0644 lets group or other read.*chmod 600"):
        load_key_file(path)


def test_key_file_wrong_length(tmp_path):
    path = tmp_path / "keys"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, b"# test\nsync 00112233445566778899aabbccddee\n")
    os.close(fd)
    with pytest.raises(KeyFileError, match=r"keys:2: key 'sync' is 15 bytes; AES-128 keys are 16"):
        load_key_file(path)


def test_key_file_missing_key_names_the_node(tmp_path):
    ring = load_key_file(write_key_file(tmp_path / "keys", ["sync"]))
    with pytest.raises(KeyFileError, match=r"no key 'link.3' \(needed by node 3\)"):
        ring.subset(node_keys(3, [2, 4]), "node 3")


def test_simulation_keys_are_reproducible_and_seeded():
    a, b = simulation_keys(5, ["sync"]), simulation_keys(5, ["sync"])
    assert a.ids() == b.ids() != simulation_keys(6, ["sync"]).ids()
    assert a.record()["seed"] == 5 and "simulation-only" in a.record()["note"]


# ---------------------------------------------------------------------- endpoints
def _party(profile, ring, nid, epoch=1, restore=None):
    if nid is None:
        return SecocEndpoint(profile, ring, node_id=None, node_ids=IDS, epoch=epoch)
    share = ring.subset(node_keys(nid, RING[nid]), f"node {nid}")
    return SecocEndpoint(
        profile, share, node_id=nid, node_ids=IDS, neighbours=RING[nid], epoch=epoch,
        restore=restore,
    )  # fmt: skip


def _tick(sim, k, codec):
    sim.start_tick(k)
    meas = sim.protect(codec.encode("Meas", 1, {"SoC": 0.8, "Load": 0.06}, counter=k))
    sync = sim.protect(codec.encode("Sync", None, {"Tick": k, "PeriodMs": 10000}))
    return meas, sync


@pytest.mark.parametrize("profile", PROFILES)
def test_round_trip_every_secured_kind(profile):
    codec = get_codec()
    ring = simulation_keys(1, all_keys(IDS))
    sim, n1, n2 = _party(profile, ring, None), _party(profile, ring, 1), _party(profile, ring, 2)
    for k in range(40):
        meas, sync = _tick(sim, k, codec)
        assert (
            n1.verify(meas).data
            == codec.encode("Meas", 1, {"SoC": 0.8, "Load": 0.06}, counter=k).data
        )
        for node in (n1, n2):
            assert node.verify(sync) is not None
        plain = codec.encode("Est", 1, {"PowerEstimate": 0.06, "SocEstimate": 0.5}, counter=k)
        est = n1.protect(plain)
        assert len(est.data) == (8 if profile == "classic" else 24)
        assert n2.verify(est).data == plain.data
        cmd = codec.encode("Cmd", 1, {"PowerSetpoint": -0.07, "Mode": 2}, counter=k)
        assert sim.verify(n1.protect(cmd)).data == cmd.data
    assert not (sim.drops or n1.drops or n2.drops)


@pytest.mark.parametrize("profile", PROFILES)
def test_forged_and_replayed_frames_are_dropped_by_reason(profile):
    codec = get_codec()
    ring = simulation_keys(1, all_keys(IDS))
    sim, n1, n2 = _party(profile, ring, None), _party(profile, ring, 1), _party(profile, ring, 2)
    recorded = []
    for k in range(30):
        _meas, sync = _tick(sim, k, codec)
        n1.verify(sync), n2.verify(sync)
        est = n1.protect(
            codec.encode("Est", 1, {"PowerEstimate": 0.06, "SocEstimate": 0.5}, counter=k)
        )
        recorded.append(est)
        assert n2.verify(est) is not None
        assert n2.verify(est) is None  # the same frame again
        if k >= 5:  # a frame of an earlier tick
            assert n2.verify(recorded[k - 5]) is None
        forged = bytearray(est.data)
        forged[2] ^= 0x10  # the value changed, the MAC kept
        assert (
            n2.verify(
                can.Message(
                    arbitration_id=est.arbitration_id,
                    data=forged,
                    is_fd=est.is_fd,
                    is_extended_id=False,
                )
            )
            is None
        )
    assert n2.drops == {"stale_freshness": 30 + 25, "bad_mac": 30}


def test_freshness_across_a_node_reboot():
    """A node power-cycled with only its non-volatile state (epoch, last Sync tick) refuses
    every frame recorded before the reboot, including those of the last Sync's tick."""
    codec = get_codec()
    ring = simulation_keys(1, all_keys(IDS))
    sim, n2 = _party("classic", ring, None), _party("classic", ring, 2)
    n1 = _party("classic", ring, 1)
    old = []
    for k in range(10):
        meas, sync = _tick(sim, k, codec)
        n1.verify(sync), n2.verify(sync)
        old += [
            meas,
            sync,
            n1.protect(
                codec.encode("Est", 1, {"PowerEstimate": 0.1, "SocEstimate": 0.5}, counter=k)
            ),
        ]
    rebooted = _party("classic", ring, 2, restore=n2.state())
    assert all(rebooted.verify(m) is None for m in old if m.arbitration_id != 0x201)
    assert rebooted.drops["stale_freshness"] == 20 and rebooted.accepted == 0
    _meas, sync = _tick(sim, 10, codec)
    assert rebooted.verify(sync) is not None  # the next real Sync is taken


def test_freshness_across_a_simulator_restart(tmp_path):
    """A restarted simulator takes a new epoch from the store: nodes follow its Sync, and the
    frames of the first run are stale for the nodes and the new simulator alike."""
    codec = get_codec()
    ring = load_key_file(write_key_file(tmp_path / "keys", all_keys(IDS)))
    store = EpochStore(tmp_path / "keys.epoch")
    e1 = store.next()
    sim1, n1 = _party("classic", ring, None, e1), _party("classic", ring, 1, e1)
    first = []
    for k in range(20):
        meas, sync = _tick(sim1, k, codec)
        assert n1.verify(meas) is not None and n1.verify(sync) is not None
        cmd = n1.protect(codec.encode("Cmd", 1, {"PowerSetpoint": 0.1, "Mode": 1}, counter=k))
        first += [meas, sync, cmd]
    e2 = store.next()
    assert e2 == e1 + 1 and EpochStore(tmp_path / "keys.epoch").current() == e2
    sim2 = _party("classic", ring, None, e2)
    _meas, sync = _tick(sim2, 0, codec)
    assert n1.verify(sync) is not None and n1.epoch == e2
    for k in range(1, 20):
        _m, s = _tick(sim2, k, codec)
        n1.verify(s)
        sim2.verify(first[3 * k + 2])
        n1.verify(first[3 * k]), n1.verify(first[3 * k + 1])
    assert sim2.accepted == 0 and sim2.drops["stale_freshness"] == 19
    assert n1.drops["stale_freshness"] == 38


def test_key_ids_not_keys_in_record():
    ring = simulation_keys(3, ["sync"])
    key = ring.auth("sync")
    assert key is not None
    assert ring.record()["key_ids"]["sync"] == key_id(
        "sync", simulation_keys(3, ["sync"])._keys["sync"]
    )


@pytest.mark.parametrize(("profile", "name", "length", "fd"), [
    ("classic", "bess_hil_secoc.dbc", 8, False), ("fd", "bess_hil_secoc_fd.dbc", 24, True),
])  # fmt: skip
def test_profile_dbc_loads_in_cantools_with_the_secured_layout(profile, name, length, fd):
    import cantools

    from dbc import DBC_PATH

    db = cantools.database.load_file(str(DBC_PATH.with_name(name)), strict=True)
    est = db.get_message_by_name("Est_5")
    assert (est.frame_id, est.length, est.is_fd) == (0x185, length, fd)
    mac = {"classic": ["Mac"], "fd": ["MacLo", "MacHi"]}[profile]
    assert [s.name for s in est.signals if s.name.startswith("Mac")] == mac
    assert db.get_message_by_name("Heartbeat_5").length == 1
    # a secured frame of ours decodes with plain cantools at the values we sent
    ring = simulation_keys(1, all_keys(IDS))
    tx = _party(profile, ring, 1)
    tx.sync_tick = 7
    plain = get_codec().encode("Est", 1, {"PowerEstimate": 0.0625, "SocEstimate": 0.5}, counter=7)
    sec = tx.protect(plain)
    got = db.decode_message(sec.arbitration_id, bytes(sec.data))
    assert got["PowerEstimate"] == pytest.approx(0.0625) and got["Freshness"] == 7


def test_bess_hil_dbc_profile_prints_the_secured_layout():
    out = subprocess.run(
        [sys.executable, "-m", "bus_sim", "dbc", "--profile", "classic"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "Est          8 classic    24" in out.stdout and "0..3      Freshness" in out.stdout
