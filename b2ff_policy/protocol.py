"""The foresight-policy protocol that B2FF wraps (paper Sec. 3, Eq. (1); App. A.1; App. C.1).

A *foresight-driven* policy generates a future subgoal ``v`` (a milestone) and an action chunk
``a`` of ``L`` steps, and can also generate actions with the subgoal clamped to a given milestone:

    predict(o)      ~ pi(v, a | I, o)            joint subgoal-action generation (nominal execution)
    act(o, v*)      ~ pi(a | I, o; v <- v*)      action-only generation with a fixed subgoal (recovery)
    imagine(v)      ~ pi(v | I, v_prev)          the future marginal; the familiar-future bank is
                                                 v_m = imagine(v_{m-1}) from v_0 = milestone_from_obs(o_0)
    encode(x)       z(x) in R^D                   the frozen feature space (the paper's proxy-VQ
                                                 features) for observations and milestones alike

Any VLA (UD-VLA, a diffusion policy with a visual-foresight head, our CPU reference policy)
implements these few methods; ``b2ff_policy.checker.check_foresight_policy`` verifies an
implementation the way Gymnasium's env checker verifies an env.

What the harness may use beyond that is declared here too, as small optional Protocols that
``capabilities(policy)`` checks once at the start of a run: ``Deterministic`` (shared-prefix
branching), ``DeclaresObservations`` (which ``obs_mode`` the env is made with), ``RendersMilestones``
(bank filmstrips), ``Fingerprinted`` (which version of a policy produced a row), ``JittersMilestones``
(how the ``jittered-nominal`` control perturbs a milestone). ``Policy`` is what runs an episode: a
foresight policy's nominal mode (``NominalPolicy``) and ``RecoveryWrapper`` both satisfy it.
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

ActionChunk = NDArray[np.float32]
"""(L, 7) float32 in the env's action convention (LIBERO OSC delta pose + gripper, in [-1, 1])."""

Observation = Any
"""What the env returns (a dict of arrays for B2FF LIBERO envs); each policy says which keys it reads."""


@dataclasses.dataclass(frozen=True, eq=False)
class Milestone:
    """A future subgoal ``v`` (paper Eq. (1)): a policy-specific payload, cheap to store.

    ``payload`` is whatever the policy conditions on (UD-VLA: future-image tokens; the reference
    policy: a predicted low-dim state): an array, or a dict of arrays. ``images`` are optional
    renderings for display only (the bank filmstrip); nothing in B2FF reads them for decisions.
    ``index`` is the bank index m of an imagined milestone (None for milestones predicted online).
    """

    payload: NDArray[Any] | dict[str, NDArray[Any]]
    images: dict[str, NDArray[np.uint8]] | None = None
    index: int | None = None

    @property
    def nbytes(self) -> int:
        """Storage of the payload and the display images (the paper's 12-milestone UD-VLA bank is 68 KiB)."""
        return _nbytes(self.payload) + _nbytes(self.images)

    def equals(self, other: Milestone) -> bool:
        """Same payload, bitwise (dtype and shape included; a dict payload field by field)."""
        return _same(self.payload, other.payload)


def _nbytes(x: Any) -> int:
    if x is None:
        return 0
    if isinstance(x, dict):
        return sum(_nbytes(v) for v in x.values())
    if isinstance(x, (list, tuple)):
        return sum(_nbytes(v) for v in x)
    return int(np.asarray(x).nbytes)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, dict) or isinstance(b, dict):
        return (
            isinstance(a, dict) and isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
        )
    x, y = np.asarray(a), np.asarray(b)
    return x.dtype == y.dtype and x.shape == y.shape and bool(np.array_equal(x, y))


@dataclasses.dataclass(frozen=True)
class TaskInfo:
    """What a policy may know about the episode's task at ``reset`` (from the env's reset info).

    ``object_names`` are the task's objects in ``object_state`` slot order; ``object_mask`` /
    ``articulation_mask`` mark the real slots of a suite-padded ``object_state``.
    """

    suite: str | None
    task_id: int | None
    instruction: str
    object_names: tuple[str, ...] = ()
    object_mask: NDArray[np.bool_] | None = None
    articulation_mask: NDArray[np.bool_] | None = None

    @classmethod
    def from_info(cls, info: dict[str, Any], suite: str | None = None) -> TaskInfo:
        """From a B2FF env's ``reset`` info (``suite``: the env's suite, which info does not carry)."""

        def mask(k: str) -> NDArray[np.bool_] | None:
            return None if info.get(k) is None else np.asarray(info[k], bool)

        return cls(
            suite=suite,
            task_id=None if info.get("task_id") is None else int(info["task_id"]),
            instruction=str(info.get("instruction", "")),
            object_names=tuple(info.get("object_names") or ()),
            object_mask=mask("object_mask"),
            articulation_mask=mask("articulation_mask"),
        )


@runtime_checkable
class Policy(Protocol):
    """Anything that runs an episode: ``reset`` once, then one (L, 7) chunk per decision point.

    A foresight policy's nominal mode (``NominalPolicy``) and ``RecoveryWrapper`` both satisfy it.
    """

    chunk_length: int

    def reset(self, instruction: str, *, seed: int | None = None, task: TaskInfo | None = None) -> None: ...

    def step(self, obs: Observation, info: dict[str, Any] | None = None) -> ActionChunk: ...


@runtime_checkable
class ReportsExecution(Protocol):
    """A ``Policy`` told which chunk the env actually executed (its ``step``'s chunk after any draw's
    action noise) and what it led to: the episode loop calls ``executed(chunk, obs, info)`` after the env
    ran it. The ``RecoveryWrapper`` passes it on to a trigger that reads execution
    (``triggers.ObservesExecution``)."""

    def executed(self, chunk: ActionChunk, obs: Observation, info: dict[str, Any]) -> None: ...


@runtime_checkable
class ActsInRecovery(Protocol):
    """A ``Policy`` that acts otherwise once recovery has started: after the trigger fired, the
    ``RecoveryWrapper`` asks ``predict_recovering`` instead of ``predict`` for its joint-mode chunks (e.g. the
    residual RL baseline, ``b2ff_policy.rl.residual``). The wrapper's state says when, so such a policy stays
    stateless and forks like any other."""

    def predict_recovering(self, obs: Observation) -> tuple[Milestone, ActionChunk]: ...


@runtime_checkable
class ActionPolicy(Protocol):
    """An *actions-only* policy (a plain VLA, e.g. one behind an openpi server): ``predict`` gives a chunk
    and no usable milestone (``None``). It runs the ``-Inject-`` benchmark under ``no-fix`` (and the other
    rules that need no foresight, ``needs_foresight = False``) with no familiar-future bank."""

    chunk_length: int

    def reset(self, instruction: str, *, seed: int | None = None, task: TaskInfo | None = None) -> None: ...

    def predict(self, obs: Observation) -> tuple[Milestone | None, ActionChunk]: ...


class TransportError(RuntimeError):
    """A remote policy could not be reached, or did not answer in time: not a policy failure. The episode
    that met it is not a result: its rows are marked ``transport_error`` and rerun on resume."""


@runtime_checkable
class ForesightPolicy(Protocol):
    """A frozen foresight-driven policy with the two inference modes of paper Eq. (1).

    Attributes:
        chunk_length: L, env steps per action chunk (one decision point per chunk).
        feature_dim: D of ``encode``.

    Optional members are the Protocols below (``Deterministic``, ``DeclaresObservations``, ...).
    ``reset`` may omit the ``task`` keyword (older policies); the harness passes it only where accepted.
    """

    chunk_length: int
    feature_dim: int

    def reset(self, instruction: str, *, seed: int | None = None, task: TaskInfo | None = None) -> None:
        """Start an episode for ``instruction``; ``seed`` makes every later call reproducible; ``task``:
        the episode's task metadata (suite, task id, object names and masks)."""
        ...

    def predict(self, obs: Observation) -> tuple[Milestone, ActionChunk]:
        """Joint mode pi(v, a | I, o): the next subgoal and the (L, 7) float32 chunk toward it."""
        ...

    def act(self, obs: Observation, milestone: Milestone) -> ActionChunk:
        """Action-only mode pi(a | I, o; v <- milestone): the (L, 7) float32 chunk toward ``milestone``."""
        ...

    def imagine(self, milestone: Milestone) -> Milestone:
        """The future marginal pi(v | I, v_prev): the milestone one chunk after ``milestone``."""
        ...

    def milestone_from_obs(self, obs: Observation) -> Milestone:
        """v_0 = o_0: the observation as a milestone, where the bank's imagination starts (App. A.1)."""
        ...

    def encode(self, x: Observation | Milestone) -> NDArray[np.float32]:
        """(D,) float32 frozen features of an observation or a milestone, in one space (App. C.1)."""
        ...


# ---------------------------------------------------------------------- optional members
OBS_MODES = ("state", "rgb", "rgb+state")  # the B2FF env's observation modes (b2ff_gym.env.OBS_MODES)


@runtime_checkable
class Deterministic(Protocol):
    """``deterministic = True``: no call changes the policy's later outputs (no sampling state), so the
    harness branches every rule from one shared nominal prefix; without it each rule runs from reset."""

    deterministic: bool


@runtime_checkable
class DeclaresObservations(Protocol):
    """``obs_mode``: the env observation mode the policy reads (``state``, ``rgb`` or ``rgb+state``);
    undeclared: ``state``. Image modes render a frame at each decision point only. Optionally
    ``obs_keys``: the observation keys it reads, checked against the env's observation space, and
    ``camera_size``: the side in pixels of the frames it wants (the env renders them so)."""

    obs_mode: str


@runtime_checkable
class RendersMilestones(Protocol):
    """``render_milestone(env, milestone, like) -> {camera: image}``: pictures of a milestone for the bank
    filmstrip (display only). Without it the filmstrip shows the milestones' own ``images``, if any."""

    def render_milestone(self, env: Any, milestone: Milestone, like: Observation) -> dict[str, Any]: ...


@runtime_checkable
class Fingerprinted(Protocol):
    """``fingerprint() -> dict`` of JSON values (version, code hash, weights hash ...): which version of
    the policy produced a row; rows, label files and checkpoints carry it. Undeclared: a hash of the
    policy class's source file (``b2ff_policy.policies.fingerprint``)."""

    def fingerprint(self) -> dict[str, Any]: ...


@runtime_checkable
class JittersMilestones(Protocol):
    """``jitter_milestone(milestone, rng, sigma, reference) -> Milestone``: the ``jittered-nominal``
    control's perturbation (e.g. continuous fields only). Undeclared: Gaussian noise on the whole float
    payload, scaled by its distance to ``reference`` (the observation's own milestone)."""

    def jitter_milestone(
        self, milestone: Milestone, rng: np.random.Generator, sigma: float, reference: Milestone
    ) -> Milestone: ...


@runtime_checkable
class EncodesMany(Protocol):
    """``encode_many(xs) -> (N, D)``: ``encode`` of several observations or milestones in one call (a remote
    policy: one round trip for a candidate set), bitwise the rows of per-item ``encode`` calls."""

    def encode_many(self, xs: list[Any]) -> NDArray[np.float32]: ...


def encode_many(policy: Any, xs: list[Any]) -> NDArray[np.float32]:
    """(N, D) features of ``xs``: one ``encode_many`` call where the policy has it, else ``encode`` per item."""
    if isinstance(policy, EncodesMany):
        return np.asarray(policy.encode_many(list(xs)), np.float32)
    return np.stack([np.asarray(policy.encode(x), np.float32) for x in xs])


def is_foresight(policy: Any) -> bool:
    """Whether ``policy`` has the whole foresight protocol and does not declare ``actions_only`` (else it runs
    as an ``ActionPolicy``: no bank)."""
    return isinstance(policy, ForesightPolicy) and not getattr(policy, "actions_only", False)


@dataclasses.dataclass(frozen=True)
class Capabilities:
    """What the harness may rely on for one policy, checked once at the start of a run."""

    deterministic: bool
    obs_mode: str
    renders_milestones: bool
    accepts_task: bool
    foresight: bool = True  # the whole ForesightPolicy protocol (False: actions-only, no bank)
    camera_size: int | None = None  # the camera frames' side in px the policy wants (None: the env's default)

    @property
    def needs_images(self) -> bool:
        return self.obs_mode != "state"


def capabilities(policy: Any) -> Capabilities:
    """Check the optional members a policy declares and say what they enable; a clear error if one is
    declared wrongly (a non-bool ``deterministic``, an unknown ``obs_mode``)."""
    det = getattr(policy, "deterministic", False)
    if not isinstance(det, (bool, np.bool_)):
        raise TypeError(f"{type(policy).__name__}.deterministic must be a bool, got {det!r}")
    mode = getattr(policy, "obs_mode", "state")
    if mode not in OBS_MODES:
        raise ValueError(f"{type(policy).__name__}.obs_mode {mode!r} is not one of {', '.join(OBS_MODES)}")
    size = getattr(policy, "camera_size", None)
    if size is not None and (not isinstance(size, (int, np.integer)) or size < 8):
        raise ValueError(f"{type(policy).__name__}.camera_size must be an int >= 8 (pixels), got {size!r}")
    return Capabilities(
        deterministic=bool(det),
        obs_mode=mode,
        renders_milestones=isinstance(policy, RendersMilestones),
        accepts_task=accepts_task(policy),
        foresight=is_foresight(policy),
        camera_size=None if size is None else int(size),
    )


def env_kwargs(policy: Any) -> dict[str, Any]:
    """What a B2FF env is made with to run ``policy``: its observation mode, chunk length and camera size."""
    caps = capabilities(policy)
    kw: dict[str, Any] = {"obs_mode": caps.obs_mode, "action_chunk": policy.chunk_length}
    if caps.camera_size is not None and caps.needs_images:
        kw |= {"camera_height": caps.camera_size, "camera_width": caps.camera_size}
    return kw


def check_observations(policy: Any, env: Any) -> None:
    """A clear error, before anything runs, when ``env`` (possibly gym-wrapped) does not observe the keys
    the policy declares in ``obs_keys``; envs without a dict observation space are not checked."""
    keys = getattr(policy, "obs_keys", None)
    space = getattr(env, "observation_space", None)
    have = getattr(space, "spaces", None)
    if not keys or not isinstance(have, dict):
        return
    missing = [k for k in keys if k not in have]
    if missing:
        mode = capabilities(policy).obs_mode
        raise ValueError(
            f"{type(policy).__name__} reads {', '.join(missing)}, which the env does not observe "
            f"(it has {', '.join(have)}): make the env with obs_mode={mode!r}"
        )


def accepts_task(policy: Any) -> bool:
    """Whether ``policy.reset`` takes the ``task`` keyword (policies written before it do not)."""
    try:
        params = inspect.signature(getattr(policy, "reset", None)).parameters
    except (TypeError, ValueError):
        return False
    return "task" in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


def reset_policy(policy: Any, instruction: str, *, seed: int | None, task: TaskInfo | None) -> None:
    """``policy.reset`` with ``task`` where the policy accepts it (keeps older policies working)."""
    if task is not None and accepts_task(policy):
        policy.reset(instruction, seed=seed, task=task)
    else:
        policy.reset(instruction, seed=seed)


class NominalPolicy:
    """A foresight policy's nominal mode as a ``Policy``: ``step`` is the chunk of ``predict`` (joint mode)."""

    def __init__(self, policy: ForesightPolicy) -> None:
        self.policy = policy
        self.chunk_length = policy.chunk_length

    def reset(self, instruction: str, *, seed: int | None = None, task: TaskInfo | None = None) -> None:
        reset_policy(self.policy, instruction, seed=seed, task=task)

    def step(self, obs: Observation, info: dict[str, Any] | None = None) -> ActionChunk:
        return self.policy.predict(obs)[1]
