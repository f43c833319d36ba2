"""``--policy remote,uri=ws://host:8000``: a foresight policy behind ``b2ff serve``, by calls.

    b2ff leaderboard --policy remote,uri=ws://gpu-box:8000,api_key_env=B2FF_API_KEY --suites Goal

``RemotePolicy`` implements ``ForesightPolicy`` with one request per call (``SCHEMA.md``). Before any
episode it reads the server's metadata frame and takes from it the suite's chunk length, feature dim,
observation mode and keys, declared capabilities and the policy fingerprint (rows carry the served
fingerprint, so a resume against another server model is refused as for a local one).

What a network adds is handled here: connecting retries with backoff and says which uri it could not
reach; every call has a timeout; a dropped connection is reopened and the last ``reset`` replayed (a
deterministic policy's call is then retried; otherwise the episode ends). A call that still fails raises
``protocol.TransportError``: the harness marks that instance's rows, leaves them out of the board and
reruns them on resume. An error the server's policy raised comes back as ``RemoteError`` (a policy
failure: the run stops as it would in-process).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from b2ff_policy.protocol import ActionChunk, Milestone, Observation, TaskInfo, TransportError
from b2ff_policy.remote import wire
from b2ff_policy.remote.wire import api_key_from


class CallTimedOut(TransportError):
    """A call got no answer within the timeout."""


class RemoteError(RuntimeError):
    """The server answered with an error frame (the served policy raised, or the request was refused)."""


class Connection:
    """One websocket to a policy server: openpi's conventions (a metadata frame on connect, one msgpack
    map each way per call, a text frame is an error, ``Authorization: Api-Key <key>``)."""

    def __init__(
        self,
        uri: str,
        *,
        api_key: str | None = None,
        timeout: float = 60.0,
        connect_timeout: float = 10.0,
        retries: int = 5,
        backoff: float = 0.5,
        max_message_bytes: int = wire.MAX_MESSAGE_BYTES,
    ) -> None:
        if not uri.startswith(("ws://", "wss://")):
            uri = f"ws://{uri}"
        self.uri, self.api_key, self.timeout = uri, api_key, float(timeout)
        self.connect_timeout, self.retries, self.backoff = float(connect_timeout), int(retries), float(backoff)
        self.max_message_bytes = int(max_message_bytes)
        self.ws: Any = None
        self.metadata: dict[str, Any] = {}
        self.bytes_sent = self.bytes_received = self.calls = 0
        self.server_ms: float | None = None  # the server's time in the last call (its "server_timing")
        self.connect()

    def connect(self) -> dict[str, Any]:
        """Open the websocket (retrying with exponential backoff) and read the metadata frame."""
        from websockets.exceptions import InvalidStatus, WebSocketException
        from websockets.sync.client import connect

        self.close()
        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        last: BaseException | None = None
        for attempt in range(self.retries + 1):
            if attempt:
                time.sleep(self.backoff * 2 ** (attempt - 1))
            try:
                ws = connect(
                    self.uri,
                    open_timeout=self.connect_timeout,
                    max_size=self.max_message_bytes,
                    compression=None,
                    additional_headers=headers,
                ).__enter__()  # owned by this object (``close``): websockets >= 17.1 wants that said
            except InvalidStatus as err:
                status = err.response.status_code
                if status == 401:
                    raise PermissionError(
                        f"{self.uri} refused the API key (401): set the server's key in the variable named by "
                        "api_key_env"
                    ) from None
                last = err
                continue
            except (OSError, TimeoutError, WebSocketException) as err:
                last = err
                continue
            try:
                first = ws.recv(timeout=self.connect_timeout)
            except (TimeoutError, WebSocketException, OSError) as err:
                ws.close()
                last = err
                continue
            if isinstance(first, str):
                ws.close()
                raise RemoteError(f"{self.uri} answered the handshake with an error: {first}")
            self.ws, self.metadata = ws, wire.unpackb(first)
            return self.metadata
        raise TransportError(
            f"cannot reach a policy server at {self.uri} after {self.retries + 1} tries "
            f"({type(last).__name__}: {last}); is `b2ff serve` running there?"
        )

    def call(self, request: dict[str, Any]) -> dict[str, Any]:
        """Send one request and return its response. Raises ``TransportError`` on a timeout or a dropped
        connection (the connection is then closed), ``RemoteError`` on an error frame."""
        from websockets.exceptions import ConnectionClosed

        if self.ws is None:  # closed after a failure: open again (retrying) before this call
            self.connect()
        what = request.get("mode", "infer")
        data = wire.packb(request)
        try:
            self.ws.send(data)
            answer = self.ws.recv(timeout=self.timeout)
        except TimeoutError:
            self.close()  # a late answer must not be read as the next call's
            raise CallTimedOut(f"{what} timed out after {self.timeout:g} s at {self.uri}") from None
        except (ConnectionClosed, OSError) as err:
            self.close()
            raise TransportError(f"the connection to {self.uri} was lost during {what} ({err})") from None
        self.calls += 1
        self.bytes_sent += len(data)
        self.bytes_received += len(answer)
        if isinstance(answer, str):
            raise RemoteError(f"{self.uri}: {answer}")
        out = wire.unpackb(answer)
        if not isinstance(out, dict):
            raise RemoteError(f"{self.uri} answered {what} with a {type(out).__name__}, not a map")
        timing = out.get("server_timing")
        self.server_ms = float(timing.get("infer_ms", 0.0)) if isinstance(timing, dict) else None
        return out

    def close(self) -> None:
        if self.ws is not None:
            try:
                self.ws.close()
            except Exception:  # already gone
                pass
            self.ws = None


class RemotePolicy:
    """A ``ForesightPolicy`` served by ``b2ff serve`` at ``uri`` for ``suite``."""

    def __init__(self, connection: Connection, suite: str) -> None:
        self.conn, self.suite = connection, suite
        meta = connection.metadata
        if meta.get("protocol") != wire.PROTOCOL:
            raise ValueError(
                f"{connection.uri} speaks {meta.get('protocol')!r}, not {wire.PROTOCOL!r}: is it a b2ff server? "
                "(for a plain openpi server use --policy openpi,uri=...)"
            )
        served = meta.get("suites") or {}
        if suite not in served:
            raise ValueError(f"{connection.uri} does not serve {suite} (it serves {', '.join(served) or 'nothing'})")
        d = self.description = served[suite]
        caps = d["capabilities"]
        self.chunk_length: int = int(d["chunk_length"])
        self.feature_dim: int = int(d["feature_dim"])
        self.obs_mode: str = d["obs_mode"]
        if d.get("obs_keys") is not None:
            self.obs_keys = tuple(d["obs_keys"])
        if d.get("camera_size") is not None:
            self.camera_size = int(d["camera_size"])
        self.deterministic: bool = bool(caps["deterministic"])
        self.actions_only = not caps["foresight"]
        if caps.get("jitter"):
            self.jitter_milestone = self._jitter  # protocol.JittersMilestones, on the server
        self._fingerprint = dict(d["fingerprint"])
        self._reset: dict[str, Any] | None = None

    # ------------------------------------------------------------------ calls
    def _call(self, request: dict[str, Any]) -> dict[str, Any]:
        try:
            return self.conn.call(request)
        except CallTimedOut:
            raise  # a slow server: this episode fails with the reason, the next one reconnects
        except TransportError as lost:  # dropped (a server restart): reconnect, same model, replay the reset
            self.conn.connect()
            now = ((self.conn.metadata.get("suites") or {}).get(self.suite) or {}).get("fingerprint", {})
            if now.get("sha") != self._fingerprint.get("sha"):
                raise TransportError(
                    f"{self.conn.uri} came back with another {self.suite} policy (fingerprint "
                    f"{now.get('sha')} instead of {self._fingerprint.get('sha')})"
                ) from None
            if request.get("mode") == "reset":
                return self.conn.call(request)
            if self._reset is not None:
                self.conn.call(self._reset)
            if not self.deterministic:  # its episode state is gone with the connection
                raise TransportError(
                    f"{lost}; reconnected, but a non-deterministic policy's episode cannot resume"
                ) from None
            return self.conn.call(request)  # exact: a deterministic policy's calls do not change its state

    def reset(self, instruction: str, *, seed: int | None = None, task: TaskInfo | None = None) -> None:
        req = {"mode": "reset", "suite": self.suite, "instruction": instruction, "seed": seed}
        req["task"] = wire.task_to_wire(task)
        self._reset = None
        self._call(req)
        self._reset = req

    def predict(self, obs: Observation) -> tuple[Milestone, ActionChunk]:
        out = self._call({"mode": "predict", "obs": wire.obs_to_wire(obs)})
        return wire.milestone_from_wire(out.get("milestone")), _chunk(out)  # type: ignore[return-value]

    def act(self, obs: Observation, milestone: Milestone) -> ActionChunk:
        req = {"mode": "act", "obs": wire.obs_to_wire(obs), "milestone": wire.milestone_to_wire(milestone)}
        return _chunk(self._call(req))

    def imagine(self, milestone: Milestone) -> Milestone:
        return self._milestone(self._call({"mode": "imagine", "milestone": wire.milestone_to_wire(milestone)}))

    def milestone_from_obs(self, obs: Observation) -> Milestone:
        return self._milestone(self._call({"mode": "milestone_from_obs", "obs": wire.obs_to_wire(obs)}))

    def encode(self, x: Observation | Milestone) -> np.ndarray:
        return self.encode_many([x])[0]

    def encode_many(self, xs: list[Any]) -> np.ndarray:
        """Features of several observations / milestones: one round trip per ``max_batch`` items."""
        step = int(self.conn.metadata.get("max_batch", wire.MAX_BATCH))
        parts = []
        for k in range(0, len(xs), step):
            items = [
                {"milestone": wire.milestone_to_wire(x)} if isinstance(x, Milestone) else {"obs": wire.obs_to_wire(x)}
                for x in xs[k : k + step]
            ]
            z = np.asarray(self._call({"mode": "encode", "items": items}).get("features"), np.float32)
            if z.shape != (len(items), self.feature_dim):
                raise RemoteError(f"encode answered shape {z.shape}, expected {(len(items), self.feature_dim)}")
            parts.append(z)
        return np.concatenate(parts)

    def _jitter(self, milestone: Milestone, rng: np.random.Generator, sigma: float, reference: Milestone) -> Milestone:
        """The served policy's own jitter, on this rng's exact state (which comes back advanced)."""
        req = {
            "mode": "jitter",
            "milestone": wire.milestone_to_wire(milestone),
            "reference": wire.milestone_to_wire(reference),
            "sigma": float(sigma),
            "rng": wire.rng_to_wire(rng),
        }
        out = self._call(req)
        rng.bit_generator.state = wire.rng_from_wire(out.get("rng")).bit_generator.state
        return self._milestone(out)

    @staticmethod
    def _milestone(out: dict[str, Any]) -> Milestone:
        v = wire.milestone_from_wire(out.get("milestone"))
        if v is None:
            raise RemoteError("the server answered no milestone")
        return v

    def fingerprint(self) -> dict[str, Any]:
        """The served policy's fingerprint, unchanged: rows of the same model match across the network."""
        return dict(self._fingerprint)

    def close(self) -> None:
        self.conn.close()


def _chunk(out: dict[str, Any]) -> ActionChunk:
    a = out.get("actions")
    if not isinstance(a, np.ndarray):
        raise RemoteError(f"the server answered no action array (keys: {', '.join(map(str, out))})")
    return a  # validated by the episode loop (shape, finite, range), like any policy's chunk


def make_remote(
    suite: str,
    uri: str,
    api_key_env: str | None = None,
    timeout: float = 60.0,
    connect_timeout: float = 10.0,
    retries: int = 5,
    max_message_bytes: int = wire.MAX_MESSAGE_BYTES,
) -> RemotePolicy:
    """The ``remote`` policy spec: ``remote,uri=ws://host:port[,api_key_env=VAR,timeout=60,retries=5]``."""
    conn = Connection(
        uri,
        api_key=api_key_from(api_key_env),
        timeout=timeout,
        connect_timeout=connect_timeout,
        retries=retries,
        max_message_bytes=max_message_bytes,
    )
    return RemotePolicy(conn, suite)
