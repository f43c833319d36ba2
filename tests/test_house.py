"""The house rules of ``../shared/STYLE.md`` that the code's own imports can check (AST only, nothing imported):

- no import cycle between the project's modules, function-level imports included;
- an import inside a function is only for a heavy or optional dependency (torch, mujoco, robosuite, libero,
  ray, websockets, matplotlib and the simulator's or policy side's extras) or for a project module that
  imports one at its top (directly or through other project modules);
- b2ff_gym never imports b2ff_policy or torch.

The reference policy's fingerprinted sources are exempt from the second rule: their text is part of every
shipped checkpoint's fingerprint, so an edit there would orphan the labels, selectors and calibrations made for
it (``ReferencePolicy.fingerprint``)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("b2ff_gym", "b2ff_policy")
HEAVY = {
    "torch",
    "mujoco",
    "robosuite",
    "libero",
    "ray",
    "websockets",
    "matplotlib",
    "numba",  # sim extra
    "imageio",  # sim extra
    "moviepy",  # sim extra
    "openpi_client",  # policy extra
    "stable_baselines3",  # test extra
    "triton",  # torch's, loaded first on purpose (b2ff_gym/_llvm.py)
    "safetensors.torch",  # imports torch
}
FINGERPRINTED = {
    "b2ff_policy.reference.policy",
    "b2ff_policy.reference.model",
    "b2ff_policy.reference.features",
    "b2ff_policy.reference.lookahead",
    "b2ff_policy.reference.task_centric",
}


def _modules() -> dict[str, ast.Module]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            out[name] = ast.parse(path.read_text(), str(path))
    return out


MODULES = _modules()


def _targets(node: ast.AST) -> list[str]:
    """The modules an import statement loads (``from pkg import sub`` loads pkg.sub when it is a module)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
        subs = [f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in MODULES]
        return subs or [node.module]
    return []


def _imports(tree: ast.Module) -> tuple[list[tuple[str, int]], list[tuple[str, int]]]:
    """(module-level imports, function-level imports) as (target, line); ``if TYPE_CHECKING:`` imports never run
    and are left out."""
    typing_only = {
        id(n)
        for b in ast.walk(tree)
        if isinstance(b, ast.If) and "TYPE_CHECKING" in ast.unparse(b.test)
        for n in ast.walk(b)
    }
    inner_nodes = {
        id(n)
        for f in ast.walk(tree)
        if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
        for n in ast.walk(f)
        if isinstance(n, (ast.Import, ast.ImportFrom))
    }
    top, inner = [], []
    for n in ast.walk(tree):
        if isinstance(n, (ast.Import, ast.ImportFrom)) and id(n) not in typing_only:
            (inner if id(n) in inner_nodes else top).extend((t, n.lineno) for t in _targets(n))
    return top, inner


IMPORTS = {m: _imports(t) for m, t in MODULES.items()}


def _is_heavy(target: str, seen: set[str] | None = None) -> bool:
    if any(target == h or target.startswith(h + ".") for h in HEAVY):
        return True
    seen = set() if seen is None else seen
    if target not in MODULES or target in seen:
        return False
    seen.add(target)
    return any(_is_heavy(t, seen) for t, _ in IMPORTS[target][0])


def test_no_import_cycle_function_level_imports_included():
    graph = {
        m: {t for t, _ in top + inner if t in MODULES and t != m and not m.startswith(t + ".")}
        for m, (top, inner) in IMPORTS.items()
    }
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycles.append([*path[path.index(t) :], t] if t in path else [m, t])
            elif t not in state:
                visit(t, [*path, t])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_function_level_imports_are_only_for_heavy_dependencies():
    light = [
        f"{m}:{line} imports {t}"
        for m, (_, inner) in IMPORTS.items()
        if m not in FINGERPRINTED
        for t, line in inner
        if not _is_heavy(t)
    ]
    assert not light, "function-level imports of light modules (import them at the top):\n" + "\n".join(light)


def test_b2ff_gym_imports_neither_b2ff_policy_nor_torch():
    bad = [
        f"{m}:{line} imports {t}"
        for m, (top, inner) in IMPORTS.items()
        if m.startswith("b2ff_gym")
        for t, line in top + inner
        if t.split(".")[0] in ("b2ff_policy", "torch")
    ]
    assert not bad, bad
