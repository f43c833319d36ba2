"""Remote policies on loopback (fake env, fake policies): ``b2ff serve`` + the ``remote`` client give
the in-process rows; the server survives bad clients; transport failures are not results; the real
``openpi-client`` drives a b2ff-served policy; an actions-only policy runs no-fix without a bank."""

from __future__ import annotations

import dataclasses
import threading
import time
import urllib.request

import msgpack
import numpy as np
import pytest
from fake_policies import DeterministicFake, DictMilestones, FakeInjectEnv, fake_instance, fake_obs

from b2ff_policy.harness import EvalConfig, run_instance
from b2ff_policy.protocol import Milestone, TransportError, capabilities, is_foresight
from b2ff_policy.remote import wire
from b2ff_policy.remote.client import Connection, RemotePolicy, make_remote
from b2ff_policy.remote.server import PolicyServer, ServeConfig
from b2ff_policy.rules import deployable_rules

ORACLE = "oracle"
TIMING = ("seconds", "bank_seconds", "select_seconds", "policy_seconds")


def _server(policies: dict, **kw) -> PolicyServer:
    return PolicyServer(ServeConfig(policy="fake", port=0, **kw), policies=policies).start()


def _same_rows(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        x, y = ({k: v for k, v in r.items() if k not in TIMING} for r in (x, y))
        assert x == y


@pytest.mark.parametrize("make", [DeterministicFake, DictMilestones], ids=["array", "dict+jitter"])
def test_remote_rows_equal_in_process_rows(make):
    online = tuple(r for r in deployable_rules() if not r.startswith("b2ff"))  # no selector for the fake
    cfg = EvalConfig(rules=(*online, ORACLE), seed=3, draws=2)
    local = run_instance(FakeInjectEnv(), make(), fake_instance(), cfg)
    with _server({"Fake": make()}) as srv:
        remote = make_remote("Fake", srv.uri)
        assert capabilities(remote).deterministic and is_foresight(remote)
        rows = run_instance(FakeInjectEnv(), remote, fake_instance(), cfg)
        assert remote.conn.calls > 0
    _same_rows(rows, local)
    assert any(r["rule"] == "jittered-nominal" for r in rows)


def test_batched_encode_is_bitwise_per_item_encode():
    pol = DeterministicFake()
    with _server({"Fake": DeterministicFake()}) as srv:
        remote = make_remote("Fake", srv.uri)
        remote.reset("fake", seed=0)
        xs = [fake_obs(k) for k in range(3)] + [pol.milestone_from_obs(fake_obs(k)) for k in range(3)]
        batched = remote.encode_many(xs)
        single = np.stack([remote.encode(x) for x in xs])
    assert batched.dtype == np.float32 and batched.shape == (6, 4)
    assert batched.tobytes() == single.tobytes() == np.stack([pol.encode(x) for x in xs]).tobytes()


def test_metadata_is_checked_before_any_episode():
    with _server({"Fake": DeterministicFake()}) as srv:
        meta = Connection(srv.uri).metadata
        assert meta["protocol"] == wire.PROTOCOL
        d = meta["suites"]["Fake"]
        assert (d["chunk_length"], d["feature_dim"], d["obs_mode"]) == (5, 4, "state")
        assert d["capabilities"]["deterministic"] and d["fingerprint"]["sha"]
        with pytest.raises(ValueError, match="does not serve Goal"):
            make_remote("Goal", srv.uri)
        from b2ff_policy.policies import fingerprint

        assert fingerprint(make_remote("Fake", srv.uri))["sha"] == fingerprint(DeterministicFake())["sha"]


def test_api_key_refused_when_missing_or_wrong(monkeypatch):
    monkeypatch.setenv("B2FF_TEST_KEY", "s3cret")
    with _server({"Fake": DeterministicFake()}, api_key_env="B2FF_TEST_KEY") as srv:
        with pytest.raises(PermissionError, match="401"):
            Connection(srv.uri, retries=0)
        with pytest.raises(PermissionError, match="401"):
            Connection(srv.uri, api_key="wrong", retries=0)
        monkeypatch.setenv("CLIENT_KEY", "s3cret")
        remote = make_remote("Fake", srv.uri, api_key_env="CLIENT_KEY")
        remote.reset("fake")
        assert remote.predict(fake_obs(0))[1].shape == (5, 7)
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}/healthz", timeout=5) as r:  # no key needed
            assert r.status == 200
    monkeypatch.delenv("B2FF_TEST_KEY")
    with pytest.raises(ValueError, match="B2FF_TEST_KEY"):
        ServeConfig(api_key_env="B2FF_TEST_KEY").api_key()


def _raw(srv: PolicyServer):
    from websockets.sync.client import connect

    ws = connect(srv.uri, max_size=None).__enter__()
    wire.unpackb(ws.recv(timeout=5))  # metadata
    return ws


def _ask(ws, frame) -> object:
    ws.send(frame)
    got = ws.recv(timeout=5)
    return got if isinstance(got, str) else wire.unpackb(got)


def test_the_server_survives_bad_frames_and_answers_correctly_afterwards():
    pol = DeterministicFake()
    pol.reset("fake", seed=0)
    want = pol.predict(fake_obs(1))[1]
    good = wire.packb({"mode": "predict", "obs": wire.obs_to_wire(fake_obs(1))})
    reset = wire.packb({"mode": "reset", "suite": "Fake", "instruction": "fake", "seed": 0})
    bad_dtype = msgpack.packb(
        {"mode": "predict", "obs": {"state": {b"__ndarray__": True, b"data": b"x" * 8, b"dtype": "|O", b"shape": [1]}}}
    )
    short_buffer = msgpack.packb(
        {
            "mode": "predict",
            "obs": {"state": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "<f4", b"shape": [16]}},
        }
    )
    nan = wire.packb({"mode": "predict", "obs": {"state": np.full(16, np.nan, np.float32)}})
    wrong_shape = wire.packb({"mode": "predict", "obs": {"state": np.zeros((2, 3), np.float32)}})
    with _server({"Fake": DeterministicFake()}, max_message_bytes=2**16) as srv:
        ws = _raw(srv)
        assert "before any reset" in _ask(ws, good)
        assert _ask(ws, reset)["ok"] is True
        for frame, says in [
            (b"\xc1garbage", "not a msgpack frame"),
            (good[: len(good) // 2], "not a msgpack frame"),  # truncated
            (wire.packb([1, 2, 3]), "a request is a map"),
            (wire.packb({"mode": "teleport"}), "unknown mode"),
            (bad_dtype, "not numeric"),
            (short_buffer, "does not hold shape [16]"),
            (nan, "non-finite"),
            (wrong_shape, "predict failed"),
            (wire.packb({"mode": "encode", "items": []}), "non-empty list"),
            (wire.packb({"mode": "act", "obs": wire.obs_to_wire(fake_obs(0)), "milestone": None}), "got nil"),
            (wire.packb({"prompt": 3}), "'prompt'"),
        ]:
            got = _ask(ws, frame)
            assert isinstance(got, str) and got.startswith("error:") and says in got, (says, got)
            assert "Traceback" not in got
        ws.send("a text frame")
        assert "text frames" in ws.recv(timeout=5)
        got = _ask(ws, good)  # the same connection still answers correctly
        assert np.array_equal(got["actions"], want)
        # a frame over the limit closes that connection only
        from websockets.exceptions import ConnectionClosed

        with pytest.raises(ConnectionClosed):
            _ask(ws, wire.packb({"mode": "predict", "obs": {"state": np.zeros(2**15, np.float32)}}))
        ws2 = _raw(srv)
        assert _ask(ws2, reset)["ok"] is True
        assert np.array_equal(_ask(ws2, good)["actions"], want)
        ws2.close()


def test_concurrent_clients_never_mix_episodes():
    cfg = EvalConfig(rules=("no-fix", "fixed-current", ORACLE), seed=1)
    want = {
        i: run_instance(FakeInjectEnv(inject_step=8 + i), DeterministicFake(), fake_instance(i), cfg) for i in range(4)
    }
    got: dict[int, list] = {}
    with _server({"Fake": DeterministicFake()}) as srv:

        def client(i: int) -> None:
            remote = make_remote("Fake", srv.uri)
            for _ in range(2):  # bounded
                got[i] = run_instance(FakeInjectEnv(inject_step=8 + i), remote, fake_instance(i), cfg)

        threads = [threading.Thread(target=client, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        assert srv.connections == 4
    for i in range(4):
        _same_rows(got[i], want[i])


class Slow(DeterministicFake):
    delay = 0.0

    def predict(self, obs):
        time.sleep(self.delay)
        return super().predict(obs)


def test_a_call_timeout_is_a_transport_error_and_the_next_episode_reconnects():
    from b2ff_policy.leaderboard import finished, transport_rows

    slow = Slow()
    with _server({"Fake": slow}) as srv:
        remote = make_remote("Fake", srv.uri, timeout=0.3, retries=1)
        Slow.delay = 1.0
        with pytest.raises(TransportError, match="timed out after 0.3 s"):
            run_instance(FakeInjectEnv(), remote, fake_instance(), EvalConfig(rules=("no-fix",)))
        Slow.delay = 0.0
        time.sleep(1.0)  # the late answer arrives on the closed connection, not on the next one
        rows = run_instance(FakeInjectEnv(), remote, fake_instance(), EvalConfig(rules=("no-fix",)))
    _same_rows(rows, run_instance(FakeInjectEnv(), DeterministicFake(), fake_instance(), EvalConfig(rules=("no-fix",))))
    marked = transport_rows(fake_instance(), ("no-fix", "fixed-current"), (0,), 0, "predict timed out")
    assert len(marked) == 2 and all(r["transport_error"] and not r["success"] for r in marked)
    assert finished({i: r for i, r in enumerate(marked)} | {9: rows[0]}) == {9: rows[0]}


def test_unreachable_server_names_the_uri():
    with pytest.raises(TransportError, match="ws://127.0.0.1:9.*after 2 tries"):
        Connection("ws://127.0.0.1:9", retries=1, backoff=0.01, connect_timeout=1)


def test_reconnect_after_a_server_restart_replays_the_reset():
    srv = _server({"Fake": DeterministicFake()})
    port = srv.port
    remote = make_remote("Fake", srv.uri, retries=8)
    remote.reset("fake", seed=0)
    first = remote.predict(fake_obs(0))[1]
    srv.stop()
    srv = PolicyServer(ServeConfig(policy="fake", port=port), policies={"Fake": DeterministicFake()}).start()
    try:
        again = remote.predict(fake_obs(0))[1]  # the connection is gone: reconnect, replay reset, retry
    finally:
        srv.stop()
    assert np.array_equal(first, again)


class ActionsOnly:
    """A plain VLA: actions, no milestones."""

    chunk_length = 5
    actions_only = True

    def reset(self, instruction, *, seed=None, task=None):
        self.prompt = instruction

    def predict(self, obs):
        a = np.zeros((5, 7), np.float32)
        a[:, 0] = 1.0
        return None, a


def test_an_actions_only_policy_runs_no_fix_without_a_bank():
    with _server({"Fake": ActionsOnly()}) as srv:
        remote = make_remote("Fake", srv.uri)
        assert not is_foresight(remote)
        rows = run_instance(FakeInjectEnv(), remote, fake_instance(), EvalConfig(rules=("no-fix",), branching="off"))
        assert rows[0]["success"] and rows[0]["f"] is not None and rows[0]["modes"] == "j" * len(rows[0]["modes"])
        assert rows[0]["bank_seconds"] == 0
        with pytest.raises(ValueError, match="actions-only.*cannot run fixed-current.*can run no-fix"):
            run_instance(FakeInjectEnv(), remote, fake_instance(), EvalConfig(rules=("no-fix", "fixed-current")))
    local = run_instance(FakeInjectEnv(), ActionsOnly(), fake_instance(), EvalConfig(rules=("no-fix",)))
    assert local[0]["success"] == rows[0]["success"] and local[0]["sim_steps"] == rows[0]["sim_steps"]


def test_the_real_openpi_client_drives_a_b2ff_served_policy():
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    pol = DeterministicFake()
    pol.reset("fake")
    with _server({"Fake": DeterministicFake()}) as srv:
        client = WebsocketClientPolicy(srv.uri)
        assert client.get_server_metadata()["protocol"] == wire.PROTOCOL
        client.reset()
        for k in range(3):  # stateless: each request alone gives the answer
            out = client.infer({"state": fake_obs(k)["state"], "prompt": "fake"})
            assert np.array_equal(out["actions"], pol.predict(fake_obs(k))[1])
        with pytest.raises(RuntimeError, match="Error in inference server"):
            client.infer({"state": fake_obs(0)["state"]})  # no prompt


class OpenPIFake:
    """Stands in for an openpi LIBERO policy behind a server: reads openpi's keys, answers 10 actions."""

    chunk_length = 10
    actions_only = True

    def reset(self, instruction, *, seed=None, task=None):
        pass

    def predict(self, obs):
        assert obs["observation/image"].shape == (224, 224, 3) and obs["observation/image"].dtype == np.uint8
        a = np.tile(np.r_[obs["observation/state"][:6], 2.0].astype(np.float32), (10, 1))
        a[:, 0] = np.arange(10)
        return None, a


def test_openpi_policy_sends_the_libero_example_observation():
    from b2ff_policy.remote.openpi import make_openpi, openpi_image, openpi_state, quat2axisangle

    img = np.zeros((128, 128, 3), np.uint8)
    img[:, :10] = 255  # a bright left edge
    out = openpi_image(img)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    assert out[:, -10:].mean() > 200 and out[:, :10].mean() < 5  # mirrored: openpi's 180-degree turn of raw frames
    q = np.array([0, 0, np.sin(0.25), np.cos(0.25)])  # 0.5 rad about z, (x, y, z, w)
    assert np.allclose(quat2axisangle(q), [0, 0, 0.5])
    s = np.arange(16, dtype=np.float32)
    s[3:7] = q
    st = openpi_state(s)
    assert st.shape == (8,) and np.allclose(st[:3], [0, 1, 2]) and np.allclose(st[6:], [7, 8])
    with _server({"Fake": OpenPIFake()}) as srv:
        pol = make_openpi("Fake", srv.uri, chunk_length=5)
        assert pol.actions_only and capabilities(pol).camera_size == 256
        pol.reset("put the bowl on the plate")
        obs = {"agentview_image": img, "wrist_image": img, "state": s}
        _, a = pol.predict(obs)
    assert a.shape == (5, 7) and a.dtype == np.float32
    assert np.array_equal(a[:, 0], [0, 1, 1, 1, 1]) and np.all(a[:, 6] == 1.0)  # first 5, clipped


def test_make_policy_takes_remote_specs():
    from b2ff_policy.policies import make_policy

    with _server({"Goal": DeterministicFake()}) as srv:
        p = make_policy(f"remote,uri={srv.uri}", "Goal")
        assert isinstance(p, RemotePolicy) and p.chunk_length == 5
        p.close()
        with pytest.raises(ValueError, match="does not serve Spatial"):
            make_policy(f"remote,uri={srv.uri}", "Spatial")


def test_milestones_round_trip_bitwise():
    m = Milestone(
        payload={"codes": np.arange(5, dtype=np.int16), "x": np.random.default_rng(0).normal(size=3)}, index=7
    )
    back = wire.milestone_from_wire(wire.unpackb(wire.packb(wire.milestone_to_wire(m))))
    assert back.equals(m) and back.index == 7
    rng = np.random.default_rng(5)
    rng.normal(size=3)
    r2 = wire.rng_from_wire(wire.unpackb(wire.packb(wire.rng_to_wire(rng))))
    assert np.array_equal(rng.normal(size=4), r2.normal(size=4))


class ImageFakeEnv(FakeInjectEnv):
    """The fake env with an agent-view camera (a frame that brightens with the state), chunks of 10."""

    def __init__(self) -> None:
        super().__init__(L=10, inject_step=20)

    def _with_image(self, obs: dict) -> dict:
        level = np.clip(128 + 200 * obs["state"][:3], 0, 255).astype(np.uint8)
        return obs | {"agentview_image": np.broadcast_to(level, (32, 32, 3)).copy()}

    def reset(self, seed=None, options=None):
        obs, info = super().reset(seed, options)
        return self._with_image(obs), info

    def step(self, chunk):
        obs, *rest = super().step(chunk)
        return (self._with_image(obs), *rest)

    def restore(self, snap):
        obs, info = super().restore(snap)
        return self._with_image(obs), info


def test_the_image_example_served_through_b2ff_serve_gives_its_in_process_rows():
    """The README's "wrap a real foresight VLA" twin: dict milestones (int16 tokens + latent) with images,
    its own jitter, rgb observations, all over the wire."""
    from b2ff_policy.examples.image_policy import make_policy

    online = tuple(r for r in deployable_rules() if not r.startswith("b2ff"))
    cfg = EvalConfig(rules=(*online, ORACLE), seed=2)
    local = run_instance(ImageFakeEnv(), make_policy("Fake"), fake_instance(), cfg)
    with _server({"Fake": make_policy("Fake")}) as srv:
        remote = make_remote("Fake", srv.uri)
        assert remote.obs_mode == "rgb" and remote.obs_keys == ("agentview_image",) and remote.jitter_milestone
        rows = run_instance(ImageFakeEnv(), remote, fake_instance(), cfg)
        remote.close()
    _same_rows(rows, local)
    assert {r["rule"] for r in rows} >= {"jittered-nominal", "visual-nearest", ORACLE}
    assert all(r["f"] is not None and r["injected"] for r in rows)


def test_trace_has_every_decision_point_and_the_summary_reads_it(tmp_path):
    from b2ff_policy.trace import TraceSummaryConfig, read_trace, trace_summary, write_trace

    cfg = EvalConfig(rules=("no-fix", "fixed-current", "fixed-near"), seed=0, trace=True)
    rows = run_instance(FakeInjectEnv(), DeterministicFake(), fake_instance(), cfg)
    plain = run_instance(FakeInjectEnv(), DeterministicFake(), fake_instance(), dataclasses.replace(cfg, trace=False))
    for r, p in zip(rows, plain, strict=True):
        steps = r["_trace"]
        assert [e["t"] for e in steps] == list(range(1, len(r["modes"]) + 1))
        assert "".join("j" if e["mode"] == "joint" else "a" for e in steps) == r["modes"]
        assert all((e["milestone"] is None) == (e["mode"] == "joint") for e in steps)
        assert all(np.asarray(e["action"]).shape == (5, 7) and e["seconds"] >= 0 for e in steps)
        assert "_trace" not in p and {k: v for k, v in r.items() if k != "_trace"}.keys() == p.keys()
    path = tmp_path / "trace.jsonl"
    for r in rows:
        r["policy"] = "fake"
    n = write_trace(path, rows)
    assert n == sum(len(r["modes"]) for r in rows) and all("_trace" not in r for r in rows)
    back = read_trace(path)
    assert len(back) == 3
    text = trace_summary(TraceSummaryConfig(path=path, out=tmp_path / "summary.md"))
    assert "| fixed-current | 1 |" in text and (tmp_path / "summary.md").read_text() == text


def test_b2ff_serve_command_serves_a_policy_spec(tmp_path):
    """The CLI: ``b2ff serve`` in a subprocess on a free port; a remote client gets the in-process chunk."""
    import os
    import re
    import subprocess
    import sys
    from pathlib import Path

    here = Path(__file__).resolve().parent
    env = os.environ | {"PYTHONPATH": os.pathsep.join([str(here), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "-m", "b2ff_policy.cli", "serve", "--policy", "fake_policies:make_fake"]
    proc = subprocess.Popen(
        [*cmd, "--suites", "Goal", "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    )
    try:
        uri = None
        for _ in range(200):  # bounded: the banner line comes first
            line = proc.stdout.readline()
            m = re.search(r"on (ws://\S+)", line)
            if m:
                uri = m.group(1)
                break
        assert uri, "no banner from b2ff serve"
        remote = make_remote("Goal", uri)
        remote.reset("fake", seed=0)
        pol = DeterministicFake()
        pol.reset("fake", seed=0)
        assert np.array_equal(remote.predict(fake_obs(2))[1], pol.predict(fake_obs(2))[1])
        remote.close()
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_the_leaderboard_runs_an_actions_only_policy_on_no_fix_and_says_so():
    from b2ff_policy.leaderboard import LeaderboardConfig
    from b2ff_policy.leaderboard.context import with_selectors
    from b2ff_policy.rules import RULES

    cfg = LeaderboardConfig(policy="openpi,uri=ws://x:1", suites=("Goal",))
    rules, notes, _ = with_selectors(cfg, lambda s: ActionsOnly(), ["Goal"], tuple(RULES))
    assert rules == ("no-fix",) and "actions-only" in notes[0]
    named = dataclasses.replace(cfg, eval=EvalConfig(rules=("no-fix", "b2ff")))
    with pytest.raises(ValueError, match="cannot run b2ff; it can run no-fix"):
        with_selectors(named, lambda s: ActionsOnly(), ["Goal"], ("no-fix", "b2ff"))


def test_a_plain_infer_without_a_suite_on_several_suites_names_infer_suite():
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    with _server({"Fake": DeterministicFake(), "Fake2": DeterministicFake()}) as srv:
        client = WebsocketClientPolicy(srv.uri)
        with pytest.raises(RuntimeError, match="--infer-suite SUITE"):
            client.infer({"state": fake_obs(0)["state"], "prompt": "fake"})
    with _server({"Fake": DeterministicFake(), "Fake2": DeterministicFake()}, infer_suite="Fake2") as srv:
        out = WebsocketClientPolicy(srv.uri).infer({"state": fake_obs(0)["state"], "prompt": "fake"})
        pol = DeterministicFake()
        pol.reset("fake")
        assert np.array_equal(out["actions"], pol.predict(fake_obs(0))[1])
