"""numba's cache folder: keyed by the sources the kernels depend on, the user's left alone."""

import os
import subprocess
import sys

from broker_free_sim.kernel_cache import source_digest
from tests.support import ROOT
SHOW = ("import os, broker_free_sim; core = os.environ['NUMBA_CACHE_DIR']; import agents; "
        "from numba.core import config; print(core, os.environ['NUMBA_CACHE_DIR'], config.CACHE_DIR)")


def folders(env: dict) -> list[str]:
    out = subprocess.run([sys.executable, "-c", SHOW], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


def clean_env(tmp_path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "FORMATION_MPC_KERNEL_CACHE")}
    return {**env, "XDG_CACHE_HOME": str(tmp_path)}


def test_each_package_keys_the_cache_by_what_its_kernels_depend_on(tmp_path):
    core, controllers, numba_reads = folders(clean_env(tmp_path))
    assert core.startswith(str(tmp_path)) and controllers.startswith(str(tmp_path))
    assert core != controllers and numba_reads == controllers
    # a child process started by one that had imported the controllers keys its own again
    env = {**clean_env(tmp_path), "NUMBA_CACHE_DIR": controllers, "FORMATION_MPC_KERNEL_CACHE": controllers}
    assert folders(env) == [core, controllers, controllers]


def test_a_users_cache_folder_is_left_alone(tmp_path):
    mine = str(tmp_path / "mine")
    assert folders({**clean_env(tmp_path), "NUMBA_CACHE_DIR": mine}) == [mine, mine, mine]


def test_the_digest_changes_with_any_source_and_only_with_the_sources(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    (a / "x.py").write_text("X = 1\n")
    (b / "y.py").write_text("Y = 1\n")
    before = source_digest(a, b)
    (a / "notes.txt").write_text("not a source")
    assert source_digest(a, b) == before
    (b / "y.py").write_text("Y = 2\n")
    assert source_digest(a, b) != before
    assert source_digest(a) != source_digest(a, b)
