"""The server over real Zenoh on loopback: a live `autombpo-env-server` subprocess per fixture
(see conftest.py), driven by a client session.  Every bad input gets its ErrorReply and the
server keeps serving every other env."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import threading
import time

import numpy as np
import pytest
import zenoh

from autombpo_env_server import keys
from autombpo_env_server.client import EnvClient, ServerError, server_alive, wait_for_server
from autombpo_env_server.codec import (
    EnvMakeRequest,
    EnvResetRequest,
    EnvStatusReply,
    EnvStatusRequest,
    EnvStepManyRequest,
    EnvStepReply,
    FORMAT_VERSION,
    EnvStepRequest,
    ErrorCode,
    ErrorReply,
    decode,
)
from autombpo_env_server.envs import make_env
from autombpo_env_server.server import zenoh_config

from .conftest import CALL_TIMEOUT_S, SERVER_SCRIPT, STARTUP_TIMEOUT_S, secs, start_server, stop_server

STATUS_SCRIPT = SERVER_SCRIPT.with_name("autombpo-env-status")

BOGUS_HANDLE = 12345


def expect_error(code: ErrorCode, fn, *args) -> ServerError:
    with pytest.raises(ServerError) as info:
        fn(*args)
    assert info.value.code == code, info.value
    return info.value


def raw_error(live, op: str, payload: bytes) -> ErrorReply:
    reply = decode(live.client.call_raw(op, payload))
    assert isinstance(reply, ErrorReply), reply
    return reply


@pytest.fixture(scope="module")
def witness(live):
    """An env that every error test steps afterwards: the server must keep serving it."""
    h = live.client.make("InvertedPendulum-v5", seed=0).handle
    live.client.reset(h)
    yield h
    live.client.close(h)


def still_serving(live, witness) -> None:
    c = live.client
    assert c.status().server == live.server_id
    r = c.step(witness, np.zeros(1, np.float32))
    if r.terminated or r.truncated:
        c.reset(witness)


def test_status_and_token_key(live):
    st = live.client.status()
    assert (st.server, st.max_envs) == (live.server_id, 64) and st.envs_open >= 0
    h = live.client.make("Pendulum-v1").handle
    # The fixture's server is shared by the module's tests, so its step counts are whatever they did.
    assert live.client.status() == EnvStatusReply(
        server=live.server_id, envs_open=st.envs_open + 1, max_envs=64, steps_network=st.steps_network, steps_local=0
    )
    live.client.close(h)
    assert live.client.status().envs_open == st.envs_open
    replies = list(live.session.liveliness().get(keys.env_alive_key(live.server_id), timeout=secs(5)))
    assert [str(r.ok.key_expr) for r in replies if r.ok] == [f"autombpo/alive/env/{live.server_id}"]


def test_status_answers_a_wildcard_query(live):
    replies = live.session.get(
        "autombpo/env/*/status",
        payload=EnvStatusRequest().encode(),
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=secs(5),
    )
    servers = {}
    for r in replies:
        assert r.ok is not None
        servers[str(r.ok.key_expr)] = decode(r.ok.payload.to_bytes(), EnvStatusReply).server
    assert servers[f"autombpo/env/{live.server_id}/status"] == live.server_id


@pytest.mark.parametrize("name", ["Hopper", "HopperBullet", "Walker2dBullet"])
def test_served_episode_is_bit_identical_to_in_process(live, name):
    c = live.client
    made = c.make(name, seed=31, client="test")
    local = make_env(name, seed=31)
    try:
        assert (made.obs_dim, made.act_dim, made.max_episode_steps) == (local.obs_dim, local.act_dim, 1000)
        np.testing.assert_array_equal(made.act_low, local.act_low)
        assert made.env == name
        assert c.reset(made.handle).obs.tobytes() == local.reset().tobytes()
        rng = np.random.default_rng(32)
        ends = 0
        for _ in range(150):
            a = rng.uniform(-1, 1, made.act_dim).astype(np.float32)
            r = c.step(made.handle, a)
            obs, reward, terminated, truncated = local.step(a)
            assert r.obs.tobytes() == obs.tobytes()
            assert r.reward == float(np.float32(reward))
            assert (r.terminated, r.truncated) == (terminated, truncated)
            if terminated or truncated:
                ends += 1
                assert c.reset(made.handle).obs.tobytes() == local.reset().tobytes()
        if name != "Hopper":
            assert ends > 0, "random actions make the PyBullet walkers fall"
    finally:
        local.close()
        c.close(made.handle)


def test_step_many_reports_each_item(live):
    c = live.client
    names = ["Hopper", "HopperBullet", "Pendulum-v1"]
    handles = [c.make(n, seed=40 + i).handle for i, n in enumerate(names)]
    locals_ = [make_env(n, seed=40 + i) for i, n in enumerate(names)]
    try:
        for h, e in zip(handles, locals_):
            assert c.reset(h).obs.tobytes() == e.reset().tobytes()
        h0, h1, h2 = handles
        closed = c.make("Pendulum-v1").handle
        c.close(closed)
        a0, a1, a2 = np.full(3, 0.3, np.float32), np.full(3, -0.2, np.float32), np.full(1, 1.0, np.float32)
        results = c.step_many(
            [
                (h0, a0),
                (BOGUS_HANDLE, a0),
                (h1, np.zeros(5, np.float32)),
                (h2, a2),
                (h0, np.array([0.0, np.nan, 0.0], np.float32)),
                (closed, a2),
                (h1, a1),
                (h0, a0),
            ]
        )
        assert [type(r) for r in results] == [EnvStepReply, ErrorReply, ErrorReply, EnvStepReply, ErrorReply, ErrorReply, EnvStepReply, EnvStepReply]
        assert [r.code for r in results if isinstance(r, ErrorReply)] == [
            ErrorCode.UnknownHandle,
            ErrorCode.BadAction,
            ErrorCode.BadAction,
            ErrorCode.Closed,
        ]
        for r, (e, a) in zip(
            [results[0], results[3], results[6], results[7]],
            [(locals_[0], a0), (locals_[2], a2), (locals_[1], a1), (locals_[0], a0)],
        ):
            obs, reward, terminated, truncated = e.step(a)
            assert r.obs.tobytes() == obs.tobytes() and r.reward == float(np.float32(reward))
            assert (r.terminated, r.truncated) == (terminated, truncated)
        assert [r.handle for r in results if isinstance(r, EnvStepReply)] == [h0, h2, h1, h0]
        assert c.step_many([]) == []
    finally:
        for h in handles:
            c.close(h)
        for e in locals_:
            e.close()


def header(kind: int, version: int = FORMAT_VERSION) -> bytes:
    return struct.pack("<HH", version, kind)


# Per operation: a frame of the right kind whose body is broken in a way only that body can be
# (a huge claimed length where the body has one, otherwise truncation or trailing bytes).
BROKEN_BODIES = {
    "make": header(20) + struct.pack("<Q", 2**64 - 1) + b"abc",
    "reset": header(22) + struct.pack("<Q", 1) + b"\x05",
    "step": header(24) + struct.pack("<QQ", 1, 2**64 - 4) + b"\x00" * 8,
    "step_many": header(26) + struct.pack("<Q", 2**64 - 1) + b"\x00" * 16,
    "close": header(28) + b"\x00" * 4,
    "status": header(30) + b"x",
}


@pytest.mark.parametrize("op", keys.ENV_OPS)
def test_malformed_requests(live, witness, op):
    for payload in [b"", b"\x01", b"\x01\x00\x1e", BROKEN_BODIES[op], BROKEN_BODIES[op] + bytes(range(200, 256))]:
        assert raw_error(live, op, payload).code == ErrorCode.Malformed, payload
    still_serving(live, witness)


def test_malformed_fields(live, witness):
    bad_utf8 = header(20) + struct.pack("<Q", 1) + b"\xff" + struct.pack("<Q", 6) + b"Hopper" + b"\x00"
    assert raw_error(live, "make", bad_utf8).code == ErrorCode.Malformed
    bad_option = header(22) + struct.pack("<QB", witness, 7)
    assert raw_error(live, "reset", bad_option).code == ErrorCode.Malformed
    odd_f32s = header(24) + struct.pack("<QQ", witness, 3) + b"\x00" * 3
    assert raw_error(live, "step", odd_f32s).code == ErrorCode.Malformed
    trailing = EnvStepRequest(witness, np.zeros(1, np.float32)).encode() + b"\x00"
    assert raw_error(live, "step", trailing).code == ErrorCode.Malformed
    still_serving(live, witness)


def test_version_mismatch(live, witness):
    frame = bytearray(EnvStatusRequest().encode())
    frame[0:2] = struct.pack("<H", FORMAT_VERSION + 1)
    err = raw_error(live, "status", bytes(frame))
    assert err.code == ErrorCode.VersionMismatch and f"version {FORMAT_VERSION + 1}" in err.message
    step = bytearray(EnvStepRequest(witness, np.zeros(1, np.float32)).encode())
    step[0:2] = struct.pack("<H", 0)
    assert raw_error(live, "step", bytes(step)).code == ErrorCode.VersionMismatch
    # Text is no frame: its first two bytes read as a version this server does not speak.
    assert raw_error(live, "make", b"garbage that is no frame").code == ErrorCode.VersionMismatch
    still_serving(live, witness)


def test_wrong_kind_for_key(live, witness):
    assert raw_error(live, "step", EnvResetRequest(witness, None).encode()).code == ErrorCode.WrongKind
    assert raw_error(live, "make", EnvStatusRequest().encode()).code == ErrorCode.WrongKind
    many = EnvStepManyRequest([EnvStepRequest(witness, np.zeros(1, np.float32))]).encode()
    assert raw_error(live, "step", many).code == ErrorCode.WrongKind
    assert raw_error(live, "close", header(11) + b"\x00" * 8).code == ErrorCode.WrongKind
    still_serving(live, witness)


def test_unknown_env(live, witness):
    c = live.client
    for name in ["NoSuchEnv-v0", "os:system-v0", ""]:
        expect_error(ErrorCode.UnknownEnv, c.make, name)
    expect_error(ErrorCode.InvalidArgument, c.make, "CartPole-v1")
    still_serving(live, witness)


def test_unknown_handle(live, witness):
    c = live.client
    expect_error(ErrorCode.UnknownHandle, c.step, BOGUS_HANDLE, np.zeros(1, np.float32))
    expect_error(ErrorCode.UnknownHandle, c.reset, BOGUS_HANDLE)
    expect_error(ErrorCode.UnknownHandle, c.close, BOGUS_HANDLE)
    expect_error(ErrorCode.UnknownHandle, c.step, witness + 10_000, np.zeros(1, np.float32))
    still_serving(live, witness)


def test_bad_actions(live, witness):
    c = live.client
    for a in [np.zeros(0, np.float32), np.zeros(2, np.float32), np.array([np.nan], np.float32), np.array([np.inf], np.float32), np.array([-np.inf], np.float32)]:
        expect_error(ErrorCode.BadAction, c.step, witness, a)
    # A rejected action leaves the episode as it was: stepping goes on normally.
    still_serving(live, witness)


def test_closed_handles(live, witness):
    c = live.client
    h = c.make("Pendulum-v1").handle
    c.reset(h)
    c.step(h, np.zeros(1, np.float32))
    assert c.close(h).handle == h
    expect_error(ErrorCode.Closed, c.step, h, np.zeros(1, np.float32))
    expect_error(ErrorCode.Closed, c.reset, h)
    # Closing again succeeds, so that a retried close is harmless.
    assert c.close(h).handle == h
    still_serving(live, witness)


def test_needs_reset(live, witness):
    c = live.client
    h = c.make("InvertedPendulum-v5", seed=1).handle
    try:
        expect_error(ErrorCode.NeedsReset, c.step, h, np.zeros(1, np.float32))
        c.reset(h)
        for _ in range(50):
            r = c.step(h, np.array([3.0], np.float32))
            if r.terminated:
                break
        assert r.terminated and not r.truncated
        expect_error(ErrorCode.NeedsReset, c.step, h, np.zeros(1, np.float32))
        c.reset(h)
        c.step(h, np.zeros(1, np.float32))
    finally:
        c.close(h)
    h = c.make("Pendulum-v1", seed=2).handle
    try:
        c.reset(h)
        results = [c.step(h, np.zeros(1, np.float32)) for _ in range(200)]
        assert [r.truncated for r in results] == [False] * 199 + [True]
        assert not any(r.terminated for r in results)
        expect_error(ErrorCode.NeedsReset, c.step, h, np.zeros(1, np.float32))
    finally:
        c.close(h)
    still_serving(live, witness)


def test_full_and_too_large(small):
    c = small.client
    a, b = c.make("Pendulum-v1").handle, c.make("HopperBullet").handle
    err = expect_error(ErrorCode.Full, c.make, "Pendulum-v1")
    assert "2" in err.message
    assert c.status().envs_open == 2
    c.close(a)
    a = c.make("Pendulum-v1").handle
    c.reset(b)
    big = EnvStepRequest(b, np.zeros(1100, np.float32)).encode()
    assert len(big) > 4096
    reply = decode(c.call_raw("step", big))
    assert isinstance(reply, ErrorReply) and reply.code == ErrorCode.TooLarge
    big_make = EnvMakeRequest("x" * 5000, "Pendulum-v1", None).encode()
    reply = decode(c.call_raw("make", big_make))
    assert isinstance(reply, ErrorReply) and reply.code == ErrorCode.TooLarge
    r = c.step(b, np.zeros(3, np.float32))
    assert r.handle == b and r.obs.shape == (15,)
    c.close(a)
    c.close(b)
    assert c.status().envs_open == 0


def test_concurrent_clients_on_one_server(live):
    """Threads stepping their own envs at once (MuJoCo and PyBullet) get exactly the results of
    a lone in-process env: no cross-talk between envs or threads."""
    names = ["Hopper", "Hopper", "HopperBullet", "Walker2dBullet"]
    made = [live.client.make(n, seed=50 + i, client=f"thread-{i}") for i, n in enumerate(names)]
    failures: list[str] = []
    served: dict[int, list[bytes]] = {}

    def worker(i: int) -> None:
        try:
            h, dim = made[i].handle, made[i].act_dim
            rng = np.random.default_rng(60 + i)
            out = [live.client.reset(h).obs.tobytes()]
            for _ in range(80):
                r = live.client.step(h, rng.uniform(-1, 1, dim).astype(np.float32))
                out.append(r.obs.tobytes() + struct.pack("<f??", r.reward, r.terminated, r.truncated))
                if r.terminated or r.truncated:
                    out.append(live.client.reset(h).obs.tobytes())
            served[i] = out
        except Exception as e:  # reported below: an assertion in a thread would be lost
            failures.append(f"thread {i}: {e!r}")

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(len(names))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=secs(120))
    try:
        assert not any(t.is_alive() for t in threads)
        assert not failures, failures
        for i, name in enumerate(names):
            e = make_env(name, seed=50 + i)
            rng = np.random.default_rng(60 + i)
            out = [e.reset().tobytes()]
            for _ in range(80):
                obs, reward, terminated, truncated = e.step(rng.uniform(-1, 1, e.act_dim).astype(np.float32))
                out.append(obs.tobytes() + struct.pack("<f??", reward, terminated, truncated))
                if terminated or truncated:
                    out.append(e.reset().tobytes())
            e.close()
            assert served[i] == out, f"{name} #{i} differs from its in-process run"
    finally:
        for m in made:
            live.client.close(m.handle)


def test_sigterm_closes_everything_and_drops_the_token(tmp_path):
    srv = start_server(tmp_path, "test-sigterm")
    try:
        events: list[zenoh.SampleKind] = []
        got_delete = threading.Event()

        def on_token(sample) -> None:
            events.append(sample.kind)
            if sample.kind == zenoh.SampleKind.DELETE:
                got_delete.set()

        sub = srv.session.liveliness().declare_subscriber(keys.env_alive_key("test-sigterm"), on_token, history=True)
        for name in ["Hopper", "HopperBullet"]:
            h = srv.client.make(name).handle
            srv.client.reset(h)
        assert server_alive(srv.session, "test-sigterm")
        t0 = time.monotonic()
        assert srv.terminate() == 0
        assert got_delete.wait(timeout=secs(10)), f"liveliness events seen: {events}"
        assert not server_alive(srv.session, "test-sigterm", timeout=1.0)
        assert time.monotonic() - t0 < secs(15)
        log = srv.log_text()
        assert log.count("INFO autombpo_env_server: close ") == 2, log
        assert "received SIGTERM" in log and "stopped" in log and "peak_rss_mib=" in log
        sub.undeclare()
    finally:
        srv.client.undeclare()
        srv.session.close()
        if srv.proc.poll() is None:
            srv.proc.kill()
            srv.proc.wait(timeout=secs(10))


def shard_children(pid: int) -> list[int]:
    """The live child processes of ``pid``, whichever of its threads started them."""
    children = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/children") as f:
            children += [int(c) for c in f.read().split()]
    return children


def test_sharded_server_steps_like_one_process_and_survives_a_dead_shard(tmp_path):
    """`--procs 2 --cpus`: a step-many over envs of both processes gives the in-process results;
    killing the shard fails its envs with Unavailable while the rest are served, and SIGTERM
    ends the shard with the server."""
    cpu = min(os.sched_getaffinity(0))
    srv = start_server(tmp_path, "test-sharded", "--procs", "2", "--cpus", f"{cpu},{cpu}")
    try:
        c = srv.client
        names = ["Hopper", "HopperBullet", "Hopper", "HopperBullet"]
        handles = [c.make(n, seed=90 + i).handle for i, n in enumerate(names)]
        locals_ = [make_env(n, seed=90 + i) for i, n in enumerate(names)]
        (shard,) = shard_children(srv.proc.pid)
        assert os.sched_getaffinity(shard) == {cpu}
        for h, e in zip(handles, locals_):
            assert c.reset(h).obs.tobytes() == e.reset().tobytes()
        rng = np.random.default_rng(91)
        for _ in range(40):
            actions = rng.uniform(-1, 1, (len(names), 3)).astype(np.float32)
            for h, e, a, r in zip(handles, locals_, actions, c.step_many(list(zip(handles, actions)))):
                obs, reward, terminated, truncated = e.step(a)
                assert r.obs.tobytes() == obs.tobytes() and r.reward == float(np.float32(reward))
                assert (r.terminated, r.truncated) == (terminated, truncated)
                if terminated or truncated:
                    assert c.reset(h).obs.tobytes() == e.reset().tobytes()
        os.kill(shard, signal.SIGKILL)
        results = c.step_many([(h, np.zeros(3, np.float32)) for h in handles])
        # Placement alternates, so the shard held the second and fourth env.
        assert [isinstance(r, ErrorReply) and r.code == ErrorCode.Unavailable for r in results] == [False, True, False, True]
        for h in handles:
            c.close(h)
        fresh = c.make("Hopper", seed=1).handle
        c.reset(fresh)
        assert c.step(fresh, np.zeros(3, np.float32)).obs.shape == (11,)
        (replacement,) = shard_children(srv.proc.pid)
        assert replacement != shard
        assert srv.terminate() == 0
        assert not os.path.exists(f"/proc/{replacement}")
        assert "env shard 1" in srv.log_text() and "died" in srv.log_text()
    finally:
        for e in locals_:
            e.close()
        stop_server(srv)


def test_local_listener_serves_the_same_envs_without_the_main_session(tmp_path):
    """--local-listen: a second, router-free session on this host's endpoint serves the same
    envs, so a client linked only there (a worker's --local-env) makes, steps and sees the envs
    the main session counts; the server shuts down cleanly with both."""
    srv = start_server(tmp_path, f"test-local-{os.getpid()}", local_listen=True)
    local = srv.local
    near = zenoh.open(zenoh_config("peer", [], [local], scouting=False))
    try:
        wait_for_server(near, srv.server_id, timeout=STARTUP_TIMEOUT_S)
        client = EnvClient(near, srv.server_id, timeout=CALL_TIMEOUT_S)
        handle = client.make("Hopper-v5", seed=3).handle
        client.reset(handle, seed=3)
        reply = client.step(handle, np.zeros(3, dtype=np.float32))
        assert len(reply.obs) == 11
        assert srv.client.status().envs_open == 1, "one service behind both sessions"
        client.close(handle)
        assert srv.client.status().envs_open == 0
        client.undeclare()
        assert "on this host's " + local in srv.log_text()
    finally:
        near.close()
        stop_server(srv)
    assert srv.proc.returncode == 0


def test_status_counts_steps_by_the_session_they_came_in_on(tmp_path):
    """Steps over the --local-listen session count as local, steps over the network session as
    network (a step-many's stepped items each, its failed ones not); autombpo-env-status, linked
    only to the local endpoint, reads the counts without the network session."""
    srv = start_server(tmp_path, f"test-steps-{os.getpid()}", local_listen=True)
    near = zenoh.open(zenoh_config("peer", [], [srv.local], scouting=False))
    try:
        wait_for_server(near, srv.server_id, timeout=STARTUP_TIMEOUT_S)
        local = EnvClient(near, srv.server_id, timeout=CALL_TIMEOUT_S)
        a = local.make("Pendulum-v1", seed=1).handle
        local.reset(a, seed=1)
        zero = np.zeros(1, dtype=np.float32)
        for _ in range(3):
            local.step(a, zero)
        b = srv.client.make("Pendulum-v1", seed=2).handle
        srv.client.reset(b, seed=2)
        srv.client.step(b, zero)
        results = srv.client.step_many([(a, zero), (b, zero), (BOGUS_HANDLE, zero)])
        assert [type(r).__name__ for r in results] == ["EnvStepReply", "EnvStepReply", "ErrorReply"]
        status = local.status()
        assert (status.steps_local, status.steps_network) == (3, 3), status
        assert srv.client.status().steps_local == 3
        out = subprocess.run(
            [str(STATUS_SCRIPT), "--connect", srv.local, "--id", srv.server_id, "--timeout", str(CALL_TIMEOUT_S)],
            capture_output=True,
            text=True,
            timeout=secs(60),
        )
        assert out.returncode == 0, out.stderr
        line = json.loads(out.stdout)
        assert line == {"server": srv.server_id, "envs_open": 2, "max_envs": 64, "steps_network": 3, "steps_local": 3}
        gone = subprocess.run(
            [str(STATUS_SCRIPT), "--connect", srv.local, "--id", "no-such-server", "--timeout", "1"],
            capture_output=True,
            text=True,
            timeout=secs(60),
        )
        assert gone.returncode == 1 and "no env server answered" in gone.stderr
        local.undeclare()
    finally:
        near.close()
        stop_server(srv)
