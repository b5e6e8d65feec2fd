"""Key files and the epoch (docs/secoc.md sections 2 and 4).

- The epoch belongs to the keys, not to the key file's path: a copy of the key file, a link to
  it, or the same keys after ``<key file>.epoch`` is gone continue the epoch, so an old run's
  Sync replayed later is stale. The keys' epoch state (a file named by a fingerprint of each key
  in the state directory) is written 0600, atomically, never through a link; a directory or a
  link there is refused in one line.
- A key file with a UTF-8 byte order mark is read; a UTF-16 one is named as such.
- The log's ``security`` record is JSON.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from bus_sim.core.secured import SecurityContext
from bus_sim.logs.log_trace import load_run
from bus_sim.runners.simbus_lockstep import run_simbus
from dbc.codec import get_codec
from dbc.errors import KeyFileError
from dbc.secoc import keys as K
from dbc.secoc.freshness import (
    SIMULATION_EPOCH,
    STATE_DIR_ENV,
    fingerprint,
    key_stores,
    next_epoch,
)
from hil_scenarios.loader import loads_scenario

ROOT = Path(__file__).resolve().parents[1]
CASE1 = ROOT / "hil_scenarios" / "case1.toml"
CODEC = get_codec()
KEY = "00112233445566778899aabbccddeeff"


def _text(hours: float = 0.05) -> str:
    text = re.sub(r"(?m)^duration_h = .*$", f"duration_h = {hours}", CASE1.read_text())
    return text + '\n[security]\nprofile = "classic"\n'


def _scenario(hours: float = 0.05):
    return loads_scenario(_text(hours), source=str(CASE1), base_dir=CASE1.parent)


@pytest.fixture
def state(tmp_path, monkeypatch):
    """A private state directory for the keys' epochs."""
    root = tmp_path / "state"
    monkeypatch.setenv(STATE_DIR_ENV, str(root))
    return root


@pytest.fixture
def key_file(tmp_path):
    return K.write_key_file(tmp_path / "keys.txt", K.all_keys(_scenario().node_ids))


def _epoch(sc, path) -> int:
    return SecurityContext.for_run(sc, str(path)).epoch


# ------------------------------------------------------------------ the epoch follows the keys
def test_copy_link_and_lost_epoch_file_continue_the_epoch(state, key_file, tmp_path):
    sc = _scenario()
    assert _epoch(sc, key_file) == 1
    copy = tmp_path / "elsewhere" / "copy.txt"
    copy.parent.mkdir()
    shutil.copy2(key_file, copy)  # mode 0600 kept
    assert _epoch(sc, copy) == 2  # before: 1 (a new path, a new epoch file)
    link = tmp_path / "link.txt"
    link.symlink_to(key_file)
    assert _epoch(sc, link) == 3  # before: 1
    for stale in tmp_path.glob("**/*.epoch"):
        stale.unlink()  # the old per-path epoch file: no longer what the epoch rests on
    assert _epoch(sc, key_file) == 4  # before: 1
    # the same keys in another file with a key more (another scenario's): still one epoch
    more = tmp_path / "more.txt"
    more.write_text(key_file.read_text() + f"spare {KEY}\n")
    more.chmod(0o600)
    assert _epoch(sc, more) == 5
    # the state names the keys by fingerprint, never holds a key
    names = sorted(p.name for p in state.iterdir())
    assert "epoch.lock" in names and len(names) == 1 + len(K.all_keys(sc.node_ids))
    secret = [line.split()[1] for line in key_file.read_text().splitlines()[1:]]
    for p in state.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
        blob = p.name + p.read_text()
        assert not any(k in blob for k in secret)
    assert stat.S_IMODE(state.stat().st_mode) == 0o700


def test_an_old_runs_sync_replayed_through_a_copy_is_stale(state, key_file, tmp_path):
    """Run 1 with the key file, run 2 with a copy of it: run 1's Sync frames are stale in run 2
    (before: both runs had epoch 1, and run 1's Sync of tick 10 was taken after tick 5)."""
    sc = _scenario()
    copy = tmp_path / "copy.txt"
    shutil.copy2(key_file, copy)
    old = []
    ctx1 = SecurityContext.for_run(sc, str(key_file))
    sim1 = ctx1.endpoint(None)
    for k in range(20):
        sim1.start_tick(k)
        old.append(sim1.protect(CODEC.encode("Sync", None, {"Tick": k, "PeriodMs": 10000})))
    ctx2 = SecurityContext.for_run(sc, str(copy))
    assert ctx2.epoch > ctx1.epoch
    sim2, node = ctx2.endpoint(None), ctx2.endpoint(1)
    for k in range(6):
        sim2.start_tick(k)
        sync = sim2.protect(CODEC.encode("Sync", None, {"Tick": k, "PeriodMs": 10000}))
        assert node.verify(sync) is not None
    assert all(node.verify(m) is None for m in old[6:])  # replayed: refused
    assert node.sync_tick == 5 and node.drops["stale_freshness"] == 14


def test_simulation_keys_keep_their_fixed_epoch(state):
    ctx = SecurityContext.for_run(_scenario())
    assert ctx.epoch == SIMULATION_EPOCH == 1
    assert not state.exists()  # nothing written for simulation keys


def test_default_state_dir_follows_xdg(monkeypatch, tmp_path):
    from dbc.secoc.freshness import state_dir

    monkeypatch.delenv(STATE_DIR_ENV, raising=False)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
    assert state_dir() == tmp_path / "xdg" / "bess-hil"
    monkeypatch.setenv("XDG_STATE_HOME", "relative/path")  # not absolute: ignored (XDG spec)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert state_dir() == tmp_path / "home" / ".local" / "state" / "bess-hil"


# ------------------------------------------------------------------ no link followed
def test_a_link_planted_at_the_temporary_path_is_not_followed(tmp_path):
    root = tmp_path / "state"
    fp = fingerprint(bytes.fromhex(KEY))
    (store,) = key_stores([fp], root)
    root.mkdir(mode=0o700)
    victim = tmp_path / "victim.txt"
    victim.write_text("not yours\n")
    tmp = store.path.with_name(store.path.name + ".tmp")
    tmp.symlink_to(victim)
    assert next_epoch([fp], root) == 1
    assert victim.read_text() == "not yours\n"  # the link was removed, not written through
    assert not tmp.exists() and not tmp.is_symlink()
    assert not store.path.is_symlink() and stat.S_IMODE(store.path.stat().st_mode) == 0o600
    assert json.loads(store.path.read_text()) == {"epoch": 1}
    assert next_epoch([fp], root) == 2


@pytest.mark.parametrize("what", ["directory", "symlink"])
def test_a_directory_or_link_at_the_state_path_is_one_line(tmp_path, what):
    keys = K.write_key_file(tmp_path / "keys.txt", K.all_keys(_scenario().node_ids))
    ring = K.load_key_file(keys)
    root = tmp_path / "state"
    root.mkdir(mode=0o700)
    victim = tmp_path / "victim.json"
    victim.write_text('{"epoch": 7}')
    target = key_stores(ring.fingerprints(), root)[0].path
    if what == "directory":
        target.mkdir()
    else:
        target.symlink_to(victim)
    with pytest.raises(KeyFileError, match=r"directory|symbolic link"):
        next_epoch(ring.fingerprints(), root)
    scenario = tmp_path / "sc.toml"
    scenario.write_text(_text(0.025))
    env = {**os.environ, STATE_DIR_ENV: str(root)}
    out = subprocess.run(
        [sys.executable, "-m", "bus_sim", "run", str(scenario), "-q", "-o",
         str(tmp_path / "x.mcap"), "--key-file", str(keys)],
        capture_output=True, text=True, timeout=120, env=env, cwd=ROOT,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr
    err = out.stderr.strip()
    assert err.count("\n") == 0 and "Traceback" not in err, err
    assert str(target) in err and ("is a directory" in err or "symbolic link" in err), err
    assert victim.read_text() == '{"epoch": 7}'


# ------------------------------------------------------------------ byte order marks
def _keyfile(tmp_path, raw: bytes) -> Path:
    path = tmp_path / "bom.txt"
    path.write_bytes(raw)
    path.chmod(0o600)
    return path


@pytest.mark.parametrize("first", ["# my keys\n", ""])
def test_a_utf8_byte_order_mark_is_skipped(tmp_path, first):
    path = _keyfile(tmp_path, ("\ufeff" + first + f"sync {KEY}\n").encode("utf-8"))
    ring = K.load_key_file(path)  # before: "bom.txt:1: expected '<name> <32 hex digits>'"
    assert "sync" in ring and list(ring.ids()) == ["sync"]  # before: the key '\ufeffsync'


def test_a_utf16_key_file_is_named_in_one_line(tmp_path):
    path = _keyfile(tmp_path, f"sync {KEY}\n".encode("utf-16"))
    with pytest.raises(KeyFileError) as err:
        K.load_key_file(path)
    assert "UTF-16" in str(err.value) and "UTF-8" in str(err.value)
    assert "\n" not in str(err.value)


def test_an_invisible_character_in_a_key_name_is_named(tmp_path):
    path = _keyfile(tmp_path, f"\u200bsync {KEY}\n".encode())
    with pytest.raises(KeyFileError, match=r":1: key name .* not ASCII"):
        K.load_key_file(path)


# ------------------------------------------------------------------ the log's security record
def test_the_security_record_is_json(tmp_path):
    log = tmp_path / "s.mcap"
    run_simbus(_scenario(0.025), str(log))
    text = load_run(str(log)).run_info["security"]
    record = json.loads(text)  # before: a Python repr ("{'profile': 'classic', ...}")
    assert record["profile"] == "classic" and record["epoch"] == SIMULATION_EPOCH
    assert record["source"] == "simulation" and record["key_ids"]["sync"].startswith("sync:")
