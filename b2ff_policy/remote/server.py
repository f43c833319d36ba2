"""``b2ff serve``: any policy spec behind a websocket server (protocol ``b2ff-remote/1``, ``SCHEMA.md``).

    b2ff serve --policy reference                                   # the four shipped suites, ws://127.0.0.1:8000
    B2FF_API_KEY=... b2ff serve --policy my_pkg:make_vla --host 0.0.0.0 --api-key-env B2FF_API_KEY

The policy is made once per served suite (weights loaded once and shared); each connection gets its
own episode state (a shallow copy of the suite's policy made at its first ``reset``: a policy keeps
its episode state in attributes that ``reset`` assigns, as the reference policy does), so concurrent
clients never mix episodes. Calls run in the connection's thread with ``--threads`` torch threads
(default 1, the leaderboard workers' count, so served rows equal in-process rows bit for bit).

Safety: loopback by default; with ``--api-key-env VAR`` the key is read from that environment variable
(never the command line) and a handshake without ``Authorization: Api-Key <key>`` gets 401; frames
over ``--max-message-bytes`` close that connection (the server stays up); no pickle; a malformed frame
or an unknown mode gets an error text frame without a traceback (the traceback stays in the server
log) and the connection goes on. ``GET /healthz`` answers 200 without a key.
"""

from __future__ import annotations

import copy
import dataclasses
import hmac
import http
import logging
import threading
import time
from typing import Annotated, Any

import numpy as np
import tyro

from b2ff_gym.suites import get_suite
from b2ff_policy import __version__
from b2ff_policy.leaderboard import default_suites
from b2ff_policy.policies import PolicySpec, fingerprint, make_policy
from b2ff_policy.protocol import JittersMilestones, TaskInfo, capabilities, reset_policy
from b2ff_policy.remote import wire
from b2ff_policy.runs import set_torch_threads

log = logging.getLogger("b2ff.serve")
LOOPBACK = ("127.0.0.1", "localhost", "::1")


@dataclasses.dataclass(frozen=True)
class ServeConfig:
    """Serve a policy spec to remote clients (``--policy remote,uri=ws://HOST:PORT``, openpi clients)."""

    # policy spec: TARGET[,KEY=VALUE...] (b2ff_policy.policies), made once per served suite
    policy: str = "reference"
    # suites to run: the reference policy on its shipped checkpoints has them all
    suites: Annotated[
        tuple[str, ...], tyro.conf.arg(help_behavior_hint="(default: the shipped suites for reference, else all four)")
    ] = ()
    host: str = "127.0.0.1"  # loopback; 0.0.0.0 serves the network (then give an API key)
    port: int = 8000  # 0: any free port (printed)
    # name of the environment variable holding the API key (the key itself never goes on the command line)
    api_key_env: str | None = None
    threads: int = 1  # torch intra-op threads (1 = the leaderboard workers', for identical rows)
    max_message_bytes: int = wire.MAX_MESSAGE_BYTES  # larger frames close their connection
    # the suite of a plain openpi ``infer`` request that names none (default: the only served suite)
    infer_suite: str | None = None

    def api_key(self) -> str | None:
        return wire.api_key_from(self.api_key_env, "--api-key-env")


def describe(policy: Any) -> dict[str, Any]:
    """The metadata of one served suite's policy: what a client checks before any episode."""
    caps = capabilities(policy)
    keys = getattr(policy, "obs_keys", None)
    return {
        "chunk_length": int(policy.chunk_length),
        "feature_dim": int(getattr(policy, "feature_dim", 0) or 0),
        "obs_mode": caps.obs_mode,
        "obs_keys": None if keys is None else [str(k) for k in keys],
        "camera_size": caps.camera_size,
        "capabilities": {
            "foresight": caps.foresight,
            "deterministic": caps.deterministic,
            "renders_milestones": caps.renders_milestones,
            "jitter": isinstance(policy, JittersMilestones),
        },
        "fingerprint": fingerprint(policy),
    }


def metadata(policies: dict[str, Any], cfg: ServeConfig) -> dict[str, Any]:
    """The frame sent on connect (openpi clients read it as the server's metadata)."""
    return {
        "protocol": wire.PROTOCOL,
        "server": "b2ff",
        "b2ff_version": __version__,
        "policy": cfg.policy,
        "suites": {s: describe(p) for s, p in policies.items()},
        "modes": list(wire.MODES),
        "max_message_bytes": cfg.max_message_bytes,
        "max_batch": wire.MAX_BATCH,
        "infer_suite": _infer_suite(policies, cfg),
    }


def _infer_suite(policies: dict[str, Any], cfg: ServeConfig) -> str | None:
    if cfg.infer_suite is not None:
        return cfg.infer_suite
    return next(iter(policies)) if len(policies) == 1 else None


class _Session:
    """One connection's episode state: its own copy of a suite's policy, set by ``reset``."""

    def __init__(self, policies: dict[str, Any], infer_suite: str | None) -> None:
        self.policies, self.infer_suite = policies, infer_suite
        self.copies: dict[tuple[str, str], Any] = {}  # (purpose, suite) -> this connection's copy
        self.episode: Any = None

    def _copy(self, purpose: str, suite: Any) -> Any:
        if not isinstance(suite, str) or suite not in self.policies:
            raise wire.WireError(f"suite {suite!r} is not served here (serving {', '.join(self.policies)})")
        key = (purpose, suite)
        if key not in self.copies:
            self.copies[key] = copy.copy(self.policies[suite])
        return self.copies[key]

    def handle(self, req: Any) -> dict[str, Any]:
        if not isinstance(req, dict):
            raise wire.WireError(f"a request is a map, got {type(req).__name__}")
        mode = req.get("mode")
        if mode is None:
            return self.infer(req)
        if mode not in wire.MODES:
            raise wire.WireError(f"unknown mode {mode!r}; modes: {', '.join(wire.MODES)} (or none: openpi infer)")
        if mode == "reset":
            return self.reset(req)
        pol = self.episode
        if pol is None:
            raise wire.WireError(f"{mode} before any reset: send a reset first")
        if mode == "predict":
            v, a = pol.predict(wire.obs_from_wire(req.get("obs")))
            return {"milestone": wire.milestone_to_wire(v), "actions": np.asarray(a)}
        if mode == "act":
            v = _milestone(req)
            return {"actions": np.asarray(pol.act(wire.obs_from_wire(req.get("obs")), v))}
        if mode == "imagine":
            return {"milestone": wire.milestone_to_wire(pol.imagine(_milestone(req)))}
        if mode == "milestone_from_obs":
            return {"milestone": wire.milestone_to_wire(pol.milestone_from_obs(wire.obs_from_wire(req.get("obs"))))}
        if mode == "encode":
            return {"features": self.encode(pol, req.get("items"))}
        return self.jitter(pol, req)

    def reset(self, req: dict[str, Any]) -> dict[str, Any]:
        pol = self._copy("episode", req.get("suite"))
        seed = req.get("seed")
        if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
            raise wire.WireError("reset.seed: expected an int or nil")
        instruction = req.get("instruction")
        if not isinstance(instruction, str):
            raise wire.WireError("reset.instruction: expected a string")
        self.episode = None  # a reset that fails leaves no episode
        reset_policy(pol, instruction, seed=seed, task=wire.task_from_wire(req.get("task")))
        self.episode = pol
        return {"ok": True}

    @staticmethod
    def encode(pol: Any, items: Any) -> np.ndarray:
        if not isinstance(items, list) or not items:
            raise wire.WireError("encode.items: expected a non-empty list of {obs: ...} or {milestone: ...}")
        if len(items) > wire.MAX_BATCH:
            raise wire.WireError(f"encode.items: at most {wire.MAX_BATCH} per call, got {len(items)}")
        xs = []
        for i, it in enumerate(items):
            if not isinstance(it, dict) or len(it) != 1 or not ({"obs", "milestone"} & it.keys()):
                raise wire.WireError(f"encode.items[{i}]: expected {{obs: ...}} or {{milestone: ...}}")
            if "obs" in it:
                xs.append(wire.obs_from_wire(it["obs"], f"encode.items[{i}].obs"))
            else:
                xs.append(wire.milestone_from_wire(it["milestone"], f"encode.items[{i}].milestone"))
        # one call per item, stacked: bitwise the floats of per-item requests
        return np.stack([np.asarray(pol.encode(x), np.float32) for x in xs])

    @staticmethod
    def jitter(pol: Any, req: dict[str, Any]) -> dict[str, Any]:
        if not isinstance(pol, JittersMilestones):
            raise wire.WireError("this policy declares no jitter_milestone")
        rng = wire.rng_from_wire(req.get("rng"))
        ref = wire.milestone_from_wire(req.get("reference"), "reference")
        v = pol.jitter_milestone(_milestone(req), rng, wire.finite_float(req.get("sigma"), "sigma"), ref)
        return {"milestone": wire.milestone_to_wire(v), "rng": wire.rng_to_wire(rng)}

    def infer(self, req: dict[str, Any]) -> dict[str, Any]:
        """openpi's plain ``infer``, stateless: the observation keys and ``prompt`` (and optionally
        ``suite``) of this request alone; answers ``{"actions": ...}`` from ``predict``."""
        prompt = req.get("prompt")
        if not isinstance(prompt, str):
            raise wire.WireError("a request without a mode is openpi's infer: it needs a string 'prompt'")
        suite = req.get("suite", self.infer_suite)
        if suite is None:
            raise wire.WireError(
                f"this server serves {', '.join(self.policies)}: send 'suite' with the request, or start b2ff "
                "serve with --infer-suite SUITE (the suite of an infer that names none), or serve one suite"
            )
        pol = self._copy("infer", suite)
        obs = wire.obs_from_wire({k: v for k, v in req.items() if k not in ("prompt", "suite")})
        reset_policy(pol, prompt, seed=None, task=TaskInfo(suite=suite, task_id=None, instruction=prompt))
        _, a = pol.predict(obs)
        return {"actions": np.asarray(a)}


def _milestone(req: dict[str, Any]) -> Any:
    v = wire.milestone_from_wire(req.get("milestone"))
    if v is None:
        raise wire.WireError("milestone: expected a milestone, got nil")
    return v


class PolicyServer:
    """The server, startable in a thread (``with PolicyServer(cfg) as srv: srv.uri``) or in the foreground
    (``serve_forever``). ``policies`` (suite -> policy) skips making them from ``cfg.policy``."""

    def __init__(self, cfg: ServeConfig, policies: dict[str, Any] | None = None) -> None:
        from websockets.sync.server import serve

        self.cfg = cfg
        self.key = cfg.api_key()
        self.policies = policies if policies is not None else make_policies(cfg)
        self.meta = metadata(self.policies, cfg)
        self._meta_frame = wire.packb(self.meta)
        self._server = serve(
            self._handle,
            cfg.host,
            cfg.port,
            max_size=cfg.max_message_bytes,
            compression=None,
            process_request=self._process_request,
            close_timeout=2,  # a client that does not answer the closing handshake holds a shutdown this long
        )
        self.port = int(self._server.socket.getsockname()[1])
        self._thread: threading.Thread | None = None
        self.connections = 0

    @property
    def uri(self) -> str:
        host = "127.0.0.1" if self.cfg.host in ("0.0.0.0", "") else self.cfg.host
        return f"ws://{host}:{self.port}"

    def _process_request(self, connection: Any, request: Any) -> Any:
        if request.path.split("?", 1)[0] == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.key is not None:
            got = request.headers.get("Authorization", "")
            if not hmac.compare_digest(got.encode(), f"Api-Key {self.key}".encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        return None

    def _handle(self, connection: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        # a thread's OpenMP team size is its own: set it in every connection's thread, or torch runs this
        # connection's calls on every core (other floats than the workers', and spinning threads)
        set_torch_threads(self.cfg.threads)
        self.connections += 1
        session = _Session(self.policies, self.meta["infer_suite"])
        try:
            connection.send(self._meta_frame)
            for message in connection:
                if isinstance(message, str):
                    connection.send("error: text frames are not requests (send msgpack binary frames)")
                    continue
                mode = "?"
                try:
                    req = wire.unpackb(message)
                    mode = req.get("mode", "infer") if isinstance(req, dict) else "?"
                    t0 = time.perf_counter()
                    answer = session.handle(req)
                    answer["server_timing"] = {"infer_ms": 1000 * (time.perf_counter() - t0)}  # openpi's key
                    out = wire.packb(answer)
                except wire.WireError as err:
                    connection.send(f"error: {err}")
                    continue
                except Exception as err:  # the policy raised: say what, keep the traceback here
                    log.exception("%s failed", mode)
                    connection.send(f"error: {mode} failed: {type(err).__name__}: {err}")
                    continue
                connection.send(out)
        except ConnectionClosed:
            pass

    def serve_forever(self) -> None:
        self._server.serve_forever()

    def start(self) -> PolicyServer:
        """Serve in a daemon thread (once: a started server is returned as it is)."""
        if self._thread is not None:
            return self
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True, name="b2ff-serve")
        self._thread.start()
        return self

    def stop(self) -> None:
        self._server.shutdown()
        if self._thread is not None:
            self._thread.join(timeout=10)

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def make_policies(cfg: ServeConfig) -> dict[str, Any]:
    """The spec's policy for each served suite, made once (weights loaded once, shared by connections)."""
    spec = PolicySpec.parse(cfg.policy)
    if spec.target in ("remote", "openpi"):
        raise ValueError(f"b2ff serve serves a local policy, not {spec.target!r} (that is a client)")
    suites = [get_suite(s).name for s in cfg.suites] or default_suites(spec)
    return {s: make_policy(spec, s) for s in suites}


def serve(cfg: ServeConfig) -> None:
    """``b2ff serve``: make the policies, then answer until interrupted (Ctrl-C)."""
    if cfg.threads < 1:
        raise ValueError(f"threads must be >= 1, got {cfg.threads}")
    set_torch_threads(cfg.threads)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if cfg.host not in LOOPBACK and cfg.api_key_env is None:
        log.warning("serving %s without an API key: anyone who reaches this port can run the policy", cfg.host)
    srv = PolicyServer(cfg)
    for s, d in srv.meta["suites"].items():
        log.info("%s: %s (fingerprint %s)", s, cfg.policy, d["fingerprint"]["sha"])
    print(f"b2ff serve: {cfg.policy} on {srv.uri} (suites {', '.join(srv.policies)}); Ctrl-C stops", flush=True)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        srv.stop()
