"""One process, two LLVMs: load triton's before Mesa's, or importing torch._dynamo later segfaults.

Headless rendering goes through Mesa (EGL llvmpipe, or OSMesa), whose driver loader opens its LLVM
with ``RTLD_GLOBAL``. ``import mujoco`` with ``MUJOCO_GL=egl`` already does (it opens the EGL display).
Triton's ``libtriton.so`` carries an LLVM of its own; loaded *after* Mesa's, it binds to Mesa's global
LLVM symbols and the process dies with "Fatal Python error: Segmentation fault". PyPI's default torch
build (CUDA, with triton) imports triton whenever ``torch._dynamo`` is imported, which torch's
optimizers do: a user who renders and trains in one process, and our own test run, crashed there.
Loaded *first* (Python's imports use ``RTLD_LOCAL``), triton keeps its LLVM to itself and Mesa's loads
beside it. ``benchmarks/two_llvms.py`` reproduces the crash and checks this fix on a CUDA torch build.

CPU torch builds have no triton: then nothing is loaded. ``B2FF_PRELOAD_TRITON=0`` turns this off.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import warnings


def load_triton_first() -> bool:
    """Import triton before anything loads Mesa, where triton is installed; returns whether it is loaded.

    Called by ``import b2ff_gym`` before it (or LIBERO) imports mujoco. If mujoco's GL was already
    loaded by an earlier import, importing triton now would crash: warn instead, naming the fix.
    """
    if os.environ.get("B2FF_PRELOAD_TRITON", "1").strip().lower() in ("0", "false", "off", "no"):
        return "triton" in sys.modules
    if "triton" in sys.modules:
        return True
    try:
        if importlib.util.find_spec("triton") is None:
            return False
    except (ImportError, ValueError):
        return False
    if any(m in sys.modules for m in ("mujoco.egl", "mujoco.osmesa", "OpenGL.osmesa")):
        warnings.warn(
            "mujoco's Mesa GL was loaded before b2ff_gym, and triton is installed: importing torch._dynamo "
            "(torch's optimizers, torch.compile) in this process will segfault (two LLVMs). Import b2ff_gym "
            "or triton before mujoco.",
            RuntimeWarning,
            stacklevel=3,
        )
        return False
    try:
        import triton  # noqa: F401
    except Exception as err:  # a broken triton install must not break the benchmark
        msg = f"could not preload triton ({err!r}); rendering and torch._dynamo in one process may crash"
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
        return False
    return True
