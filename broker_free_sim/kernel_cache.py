"""Where numba keeps the compiled kernels (`cache=True`), and the digest of a package's sources.

numba's on-disk cache checks only the stamp of a kernel's own file, not of the kernels it
calls from other files: after an update, a stale cache can run old machine code on new
array layouts (a segfault, seen here). So the cache lives in a folder of its own per
version of the sources the kernels depend on: any change compiles afresh, once. Each
package keys the cache by what its own kernels depend on before it defines them: the core
by its own sources (`broker_free_sim/__init__.py`), the controllers by the core's and
theirs (`agents/__init__.py`). A core kernel compiled under the controllers' key is keyed
by a superset of its sources, so it is safe wherever it is compiled.

A user's own NUMBA_CACHE_DIR is left alone.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

_OURS = "FORMATION_MPC_KERNEL_CACHE"  # the folder this module chose (inherited by child processes)


def source_digest(*packages: Path) -> str:
    """A digest of the packages' Python sources (names and contents, in name order)."""
    digest = hashlib.sha256()
    for package in packages:
        for path in sorted(Path(package).glob("*.py")):
            digest.update(f"{Path(package).name}/{path.name}".encode() + path.read_bytes())
    return digest.hexdigest()[:16]


def use_for(*packages: Path) -> None:
    """Key numba's cache by these packages' sources, unless the user chose the folder.
    numba reads the folder when a kernel is defined, so this is called before any is."""
    chosen = os.environ.get("NUMBA_CACHE_DIR")
    if chosen is not None and chosen != os.environ.get(_OURS):
        return  # the user's
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    folder = str(root / "formation-mpc" / "numba" / source_digest(*packages))
    os.environ["NUMBA_CACHE_DIR"] = os.environ[_OURS] = folder
    if "numba" in sys.modules:  # loaded already: its configuration has read the variable
        from numba.core import config  # noqa: PLC0415
        config.CACHE_DIR = folder
