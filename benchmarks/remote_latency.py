"""What the network costs: each foresight call in-process against the same call through ``b2ff serve`` on
loopback, and the bytes on the wire per call and per milestone (issue target: <= 1 ms over the
in-process call per ``predict`` for the reference policy).

    python benchmarks/remote_latency.py --suite Object [--publish]

The server is ``b2ff serve --threads 1`` in its own process (``--server thread``: in this process, where
client and server share the GIL), the client the ``remote`` policy spec's ``RemotePolicy``; observations
come from a real env reset (no renderer). A UD-VLA-sized milestone (~700 int16 image tokens plus a
1024-d latent) is sized on the wire too. Writes ``runs/bench/remote_latency.json``; ``--publish`` appends a table to
``benchmarks/results/remote_latency.md``.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import tyro
from _publish import show  # benchmarks/_publish.py


@dataclasses.dataclass(frozen=True)
class Args:
    suite: str = "Object"
    policy: str = "reference"  # policy spec served (b2ff_policy.policies)
    task_id: int = 0
    repeats: int = 300  # timed calls per method
    out: Path = Path("runs/bench/remote_latency.json")
    publish: bool = False  # append a table to benchmarks/results/remote_latency.md
    # process: `b2ff serve` in its own process (as deployed: no GIL shared with the client);
    # thread: the server in this process (client and server then share the GIL)
    server: str = "process"


class _Served:
    """``b2ff serve --port 0`` in a subprocess; ``uri`` from its banner line."""

    def __init__(self, args: Args) -> None:
        import re
        import subprocess

        cmd = [sys.executable, "-m", "b2ff_policy.cli", "serve", "--policy", args.policy, "--suites", args.suite]
        self.proc = subprocess.Popen(
            [*cmd, "--port", "0", "--threads", "1"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        for _ in range(500):
            line = self.proc.stdout.readline()
            if m := re.search(r"on (ws://\S+)", line):
                self.uri = m.group(1)
                return
        self.proc.kill()
        raise RuntimeError("b2ff serve printed no banner")

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=30)


class _InThread:
    def __init__(self, args: Args, suite: str, policy: object) -> None:
        from b2ff_policy.remote.server import PolicyServer, ServeConfig

        cfg = ServeConfig(policy=args.policy, suites=(args.suite,), port=0)
        self.srv = PolicyServer(cfg, policies={suite: policy}).start()
        self.uri = self.srv.uri

    def stop(self) -> None:
        self.srv.stop()


def _times(fn, repeats: int) -> list[float]:
    for _ in range(5):  # warm-up
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    return ts


def _stats(ts: list[float]) -> dict[str, float]:
    return {"median_ms": round(statistics.median(ts), 4), "p90_ms": round(sorted(ts)[int(0.9 * len(ts))], 4)}


def main(args: Args) -> None:
    from b2ff_gym.env import B2FFLiberoEnv
    from b2ff_policy.policies import fingerprint, make_policy
    from b2ff_policy.protocol import Milestone, TaskInfo, capabilities, reset_policy
    from b2ff_policy.remote import wire
    from b2ff_policy.remote.client import make_remote
    from b2ff_policy.runs import set_torch_threads

    set_torch_threads(1)
    local = make_policy(args.policy, args.suite)
    env = B2FFLiberoEnv(
        args.suite, obs_mode=capabilities(local).obs_mode, task_id=args.task_id, action_chunk=local.chunk_length
    )
    obs, info = env.reset(seed=0, options={"init_state_id": 0})
    env.close()
    task = TaskInfo.from_info(info, suite=env.suite.name)
    srv = _Served(args) if args.server == "process" else _InThread(args, env.suite.name, local)
    try:
        remote = make_remote(env.suite.name, srv.uri)
        for p in (local, remote):
            reset_policy(p, info["instruction"], seed=0, task=task)
        v, _ = local.predict(obs)
        cands = [v] * 5
        calls = {
            "predict": lambda p: p.predict(obs),
            "act": lambda p: p.act(obs, v),
            "imagine": lambda p: p.imagine(v),
            "encode(obs)": lambda p: p.encode(obs),
            "encode C_f (5, batched)": lambda p: (
                p.encode_many(cands) if hasattr(p, "encode_many") else [p.encode(c) for c in cands]
            ),
        }
        rows = {}
        for name, fn in calls.items():
            # interleave the two so that machine noise hits both alike
            a, b, server = [], [], []

            def timed_remote(fn=fn, server=server) -> None:
                fn(remote)
                server.append(remote.conn.server_ms)

            for _ in range(3):
                a += _times(lambda fn=fn: fn(local), args.repeats // 3)
                b += _times(timed_remote, args.repeats // 3)
            sent0, got0 = remote.conn.bytes_sent, remote.conn.bytes_received
            fn(remote)
            rows[name] = {
                "in_process": _stats(a),
                "remote": _stats(b),
                "overhead_ms": round(statistics.median(b) - statistics.median(a), 4),
                # the served policy's own time per call (its server_timing): the rest is transport
                "server_ms": round(statistics.median(server), 4),
                "request_bytes": remote.conn.bytes_sent - sent0,
                "response_bytes": remote.conn.bytes_received - got0,
            }
        remote.close()
    finally:
        srv.stop()
    tokens = Milestone(
        payload={
            "tokens": np.zeros(700, np.int16),
            "latent": np.zeros(1024, np.float32),
        }
    )
    res = {
        "policy": args.policy,
        "server": args.server,
        "suite": env.suite.name,
        "policy_sha": fingerprint(local)["sha"],
        "calls": rows,
        "milestone_wire_bytes": len(wire.packb(wire.milestone_to_wire(v))),
        "milestone_payload_bytes": v.nbytes,
        "udvla_milestone_wire_bytes": len(wire.packb(wire.milestone_to_wire(tokens))),
        "udvla_milestone_payload_bytes": tokens.nbytes,
        "obs_wire_bytes": len(wire.packb(wire.obs_to_wire(obs))),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    show("remote_latency", _markdown(res), args.publish)


def _markdown(res: dict) -> str:
    lines = [
        f"- `{res['policy']}` on {res['suite']} (fingerprint `{res['policy_sha']}`), server "
        f"{'in its own process (`b2ff serve`)' if res['server'] == 'process' else 'in the client process'} on "
        "loopback, 1 torch thread each; a milestone is "
        f"{res['milestone_wire_bytes']} bytes on the wire ({res['milestone_payload_bytes']} of payload), "
        f"an observation {res['obs_wire_bytes']} bytes; a UD-VLA-sized milestone (700 int16 tokens + 1024-d "
        f"latent) {res['udvla_milestone_wire_bytes']} bytes ({res['udvla_milestone_payload_bytes']} of payload)",
        "",
        "| call | in-process median ms | remote median ms | remote p90 ms | overhead ms | served policy call ms "
        "| request B | response B |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for k, r in res["calls"].items():
        lines.append(
            f"| {k} | {r['in_process']['median_ms']} | {r['remote']['median_ms']} | {r['remote']['p90_ms']} | "
            f"{r['overhead_ms']} | {r['server_ms']} | {r['request_bytes']} | {r['response_bytes']} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main(tyro.cli(Args))
