"""The system C compiler, for the exported C units' tools and tests: which one there is,
and a shared library built from one source file. A leaf module (no project imports)."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

#: the compilers tried, in order
COMPILERS = ("cc", "gcc", "clang")


def compiler() -> str | None:
    """The first of :data:`COMPILERS` on the PATH, or None."""
    return next((c for c in COMPILERS if shutil.which(c)), None)


def shared_library(cc: str, src, lib, include: Sequence = (), flags: Sequence[str] = ()
                   ) -> str | None:
    """Compiles ``src`` to the shared library ``lib`` (``-fPIC -shared``, linked with
    ``-lm``) with ``flags`` and the include folders ``include``. Returns None when it
    compiled, else the compiler's message (the caller names the file in its own error)."""
    cmd = [cc, *flags, "-fPIC", "-shared", *(f"-I{Path(d)}" for d in include), str(src),
           "-o", str(lib), "-lm"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    return None if r.returncode == 0 else (r.stderr or r.stdout).strip()
