"""Small CasADi functions compiled to machine code, cached on disk.

The NLP spends much of each iteration in three per-segment SX functions (residuals,
Jacobian, Hessian) evaluated by CasADi's virtual machine. Compiled with the system's C
compiler they run several times faster. The C code is generated every time, but compiled
once per distinct code (its hash names the library), so only the first build on a
machine pays the compiler's second or so. Without a compiler, or if compiling fails, the
SX functions are used as they are: same numbers, only slower.

``CC`` chooses the compiler (default ``cc``); ``STRATEGIST_CACHE`` the cache folder
(default ``~/.cache/solar-strategist``).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca

from strategist.model.memo import cache_dir

__all__ = ["compiled"]

FLAGS = ("-O2", "-fPIC", "-shared")


def compiled(functions: list[ca.Function], name: str) -> list[ca.Function]:
    """The functions, compiled into one library (or themselves where that fails)."""
    compiler = shutil.which(os.environ.get("CC", "cc"))
    if compiler is None:
        return functions
    gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    for f in functions:
        gen.add(f)
    code = gen.dump()
    digest = hashlib.sha256((code + " ".join(FLAGS)).encode()).hexdigest()[:16]
    lib = cache_dir() / f"{name}_{digest}.so"
    try:
        if not lib.exists():
            _compile(compiler, code, lib)
        return [ca.external(f.name(), str(lib)) for f in functions]
    except (OSError, RuntimeError, subprocess.SubprocessError) as e:
        warnings.warn(f"compiling {name} failed, using CasADi's virtual machine: {e}", RuntimeWarning, stacklevel=2)
        return functions


def _compile(compiler: str, code: str, lib: Path) -> None:
    lib.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        src, out = Path(tmp) / "code.c", Path(tmp) / lib.name
        src.write_text(code)
        subprocess.run([compiler, *FLAGS, str(src), "-o", str(out), "-lm"], check=True, capture_output=True,
                       timeout=300)
        os.replace(out, lib)  # atomic: a concurrent build sees the whole library or none
