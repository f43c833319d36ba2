"""The ``b2ff`` rule: v* = argmax_c F_phi(c | o_f, H_f, C_f) (paper Eq. (4), Sec. 3.3) with a trained
selector (``b2ff select-selector`` or ``b2ff train-selector``), and ``b2ff-abstain`` (issue 26): the same
over C_f + {no-fix}, where choosing no-fix executes the nominal policy (the no-fix branch).

A selector dir is either the App. C model (``b2ff-selector/1``) or a simple one (``linear``:
``b2ff-selector-linear/1``: the best constant per suite, a logistic or an uplift model); the shipped
ones are what ``b2ff select-selector`` chose and checked on held-out init states. A selector that fell
back to the constant says so (``note`` in its config.json, printed when the rule binds).

Bound at the start of a run to the policy and suite (``registry.Binds``), it loads the selector given
by path or, by default, the shipped one (``b2ff_policy/checkpoints/selectors/reference/``) if it was trained on
labels of this very policy (its fingerprint) for this suite. A selector without an input layer for
the suite, with another feature dim, or trained on another policy version raises before any episode.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from b2ff_policy.policies import fingerprint
from b2ff_policy.protocol import encode_many
from b2ff_policy.selection import Selection
from b2ff_policy.selector.data import Group
from b2ff_policy.selector.linear import choose
from b2ff_policy.selector.scorers import load_scorer

# the shipped selectors of the reference policy (one for the four suites), per rule
SHIPPED = Path(__file__).resolve().parent.parent / "checkpoints" / "selectors" / "reference"
SHIPPED_ABSTAIN = SHIPPED.parent / "reference-abstain"
# what `b2ff select-selector` writes by default (one dir per rule): the leaderboard's next default
SELECT_OUT = Path("runs/selector_select")
LEARNED = ("b2ff", "b2ff-abstain")  # the rules that need a selector trained for the policy


def selector_path(selector: str | Path | Sequence[str] | None, rule: str) -> Path | None:
    """The selector dir that ``--selector`` names for ``rule`` (None: the default, see ``find_selector``).

    ``--selector`` takes a selector dir (config.json: both learned rules use it), a ``select-selector``
    output that holds one per rule (``DIR/b2ff``, ``DIR/b2ff-abstain``), or one dir per rule
    (``b2ff=DIR b2ff-abstain=DIR``; a rule not named gets the default)."""
    if selector is None or isinstance(selector, (str, Path)):
        items = () if selector in (None, "") else (str(selector),)
    else:
        items = tuple(str(x) for x in selector)
    per_rule: dict[str, str] = {}
    plain = []
    for item in items:
        name, eq, where = item.partition("=")
        if not eq:
            plain.append(item)
        elif name not in LEARNED:
            raise ValueError(f"--selector {item!r}: {name!r} is not a learned rule ({', '.join(LEARNED)})")
        else:
            per_rule[name] = where
    if len(plain) > 1:
        raise ValueError(f"--selector takes one plain dir, or RULE=DIR per rule; got {', '.join(plain)}")
    if rule in per_rule:
        return Path(per_rule[rule])
    if not plain:
        return None
    where = Path(plain[0])
    if not (where / "config.json").exists() and (where / rule / "config.json").exists():
        return where / rule  # a select-selector output
    return where


def _meta(path: Path) -> dict[str, Any]:

    return json.loads((path / "config.json").read_text())


def selector_mismatch(path: str | Path, policy: Any, suite: str, label: str | None = None) -> str | None:
    """Why the selector at ``path`` cannot serve ``policy`` (named ``label``, its spec) on ``suite``, or None."""
    path = Path(path)
    if not (path / "config.json").exists():
        return f"no selector at {path} (config.json + model.safetensors)"
    meta = _meta(path)
    dims = {s: int(d) for s, d in meta["model"]["input_dims"]}
    if suite not in dims:
        return f"the selector at {path} has no input layer for suite {suite!r} (it has {', '.join(dims)})"
    fp = fingerprint(policy)
    sha = fp["sha"]
    trained = meta["lineage"]["policy_sha"].get(suite, [])
    if sha not in trained:
        specs = meta["lineage"].get("policy", {}).get(suite, [])
        made_for = f"policy {' / '.join(map(repr, specs))} " if specs else "policy "
        current = label or fp.get("class") or type(policy).__name__
        return (
            f"the selector at {path} was made for {made_for}(version {', '.join(trained) or '?'}) on {suite}, not "
            f"for this one ({current!r}, version {sha}): collect labels with this policy and choose a selector "
            "for it (b2ff collect-labels --policy SPEC, then b2ff select-selector), or pass --selector"
        )
    if dims[suite] != int(policy.feature_dim):
        d = policy.feature_dim
        return f"the selector at {path} reads {dims[suite]}-d features on {suite}; the policy encodes {d}"
    return None


def find_selector(
    policy: Any, suite: str, path: str | Path | None = None, rule: str = "b2ff", label: str | None = None
) -> Path:
    """The selector for (policy, suite): ``path`` if given; else the shipped one if it was made for this
    policy, else ``select-selector``'s default output for the rule (``runs/selector_select/<rule>``) if
    that was; a clear error otherwise (naming each place tried)."""
    if path is not None:
        why = selector_mismatch(path, policy, suite, label)
        if why:
            raise ValueError(f"rule {rule!r}: {why}")
        return Path(path)
    tried = []
    for where in ((SHIPPED_ABSTAIN if rule == "b2ff-abstain" else SHIPPED), SELECT_OUT / rule):
        why = selector_mismatch(where, policy, suite, label)
        if why is None:
            return where
        tried.append(why)
    raise ValueError(f"rule {rule!r}: " + "; and ".join(tried))


def selector_sha(path: str | Path) -> str:
    """A fingerprint of the selector at ``path`` (its config.json and weights): rows carry it, so a
    resumed board never mixes rows of two selectors."""
    path = Path(path)
    h = hashlib.sha256()
    for name in ("config.json", "model.safetensors"):
        if (path / name).exists():
            h.update((path / name).read_bytes())
    return h.hexdigest()[:16]


class B2FFSelector:
    """The learned recoverability-aware selector as a selection rule (holds v* for the W chunks)."""

    name = "b2ff"
    uses_bank = True
    holds_selection = True
    needs_snapshot = False
    abstain = False  # may choose no-fix (b2ff-abstain)

    def __init__(self, selector: str | Path | None = None) -> None:
        self.path = selector
        self.model: Any = None
        self.suite: str | None = None
        self.note = ""
        self.selector_sha: str | None = None

    def bind(self, *, policy: Any, suite: str | None) -> None:
        if suite is None:
            raise ValueError(f"rule {self.name!r} needs the suite its selector serves")
        path = find_selector(policy, suite, self.path, self.name)
        self.model = load_scorer(path)
        self.selector_sha = selector_sha(path)
        self.suite = suite
        self.note = str(_meta(path).get("note", ""))

    def group(self, ctx: Any) -> Any:
        """The recovery context as a label-free ``Group``: encode(o_f), encode(H_f), encode(C_f), as far
        as the selector reads them (``inputs``): a constant reads the offsets alone, a linear model o_f,
        the oldest of H_f and C_f; the App. C model all of them."""
        if self.model is None:
            raise RuntimeError(
                f"rule {self.name!r} is not bound: create it with make_rule({self.name!r}, policy=..., suite=...)"
            )
        if not ctx.candidates:
            raise ValueError(f"empty candidate set at f={ctx.f}")
        need = getattr(self.model, "inputs", "all")
        enc = ctx.policy.encode
        n = len(ctx.candidates)
        if need == "offsets":
            obs, hist, cands = np.zeros(1, np.float32), np.zeros((1, 1), np.float32), np.zeros((n, 1), np.float32)
        else:
            seen = ctx.history if need == "all" else ctx.history[:1]
            hist = encode_many(ctx.policy, list(seen))  # one round trip for a remote policy
            same = bool(ctx.history) and ctx.history[-1] is ctx.obs and len(seen) == len(ctx.history)
            obs = hist[-1] if same else np.asarray(enc(ctx.obs), np.float32)  # H_f ends with o_f: encode it once
            cands = ctx.encodings().astype(np.float32)
        return Group(
            suite=self.suite or "",
            instance="",
            type="",
            bin=0,
            obs=obs,
            history=hist,
            candidates=cands,
            labels=np.zeros(n, bool),
            offsets=np.asarray([c.offset for c in ctx.candidates], np.int64),
            no_fix_success=None,
            policy_sha="",
            f=int(ctx.f),
        )

    def select(self, ctx: Any) -> Any:

        # the same scoring as offline evaluation (selector/evaluate.py), so offline = online by construction
        group = self.group(ctx)
        scores = np.asarray(self.model.scores(group), np.float64)  # C_f, then no-fix
        i = choose(scores, self.abstain)
        shown = [float(x) for x in (scores if self.abstain else scores[:-1])]
        if i == len(ctx.candidates):  # no-fix: stay nominal (the no-fix branch)
            return Selection(None, None, shown, abstained=True)
        return Selection(ctx.candidates[i].milestone, i, shown)

    def chunk_milestone(self, sel: Any, k: int, obs: Any, ctx: Any) -> Any:
        return sel.milestone  # held fixed for all W chunks (Algorithm 1)


class B2FFAbstain(B2FFSelector):
    """``b2ff-abstain`` (issue 26): the selector over C_f + {no-fix}; choosing no-fix executes the nominal
    policy, exactly the no-fix branch. Its shipped selector is ``checkpoints/selectors/reference-abstain``."""

    name = "b2ff-abstain"
    abstain = True
