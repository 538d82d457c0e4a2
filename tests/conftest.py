"""Tests run in float64 with strict dtype promotion (as diffrax/equinox do).

Every process of one test session, the xdist workers and the commands the tests start, shares
one persistent compilation cache: a program compiled once (by any of them) is loaded by the
others instead of compiled again. The directory is new for each session (made by the process
pytest was started in, removed when it ends), so a run never reads an earlier run's programs.
A cached program is the compiled executable itself: loading it changes no number. The
documentation's and examples' runs build a user's environment without these variables.

The workers take tests one by one (``--dist loadgroup``), except a module's tests that share a
module-scoped fixture (one command run that several tests read), which stay together on one
worker; the end-to-end tests (``slow``) are handed out first, so that the quick ones fill in at
the end and the two workers finish together.
"""

import atexit
import os
import shutil
import tempfile

import pytest

SESSION_CACHE = "JAXFTC_TEST_SESSION_CACHE"
"""Environment variable: the session's compilation cache directory (set by the first process)."""

if "PYTEST_XDIST_WORKER" not in os.environ:  # the process pytest was started in
    _OWNED = tempfile.mkdtemp(prefix="jaxftc-test-xla-")
    os.environ[SESSION_CACHE] = _OWNED
    # At exit, not in pytest_unconfigure: a usage error ends pytest without unconfiguring.
    atexit.register(shutil.rmtree, _OWNED, ignore_errors=True)
_cache = os.environ[SESSION_CACHE]
os.environ.update(
    {
        "JAX_COMPILATION_CACHE_DIR": _cache,
        "JAXFTC_COMPILATION_CACHE": _cache,  # the commands' own cache (jaxftc montecarlo)
        # Every program, however quick to compile or small.
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
        # A size bound turns on JAX's file lock around each read and write: processes writing and
        # reading the same program at the same time (two workers, a command's processes) never
        # see a half-written entry.
        "JAX_COMPILATION_CACHE_MAX_SIZE": str(8 * 2**30),
    }
)

import jax  # noqa: E402  (after the variables, which JAX reads when imported)

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
jax.config.update("jax_compilation_cache_max_size", 8 * 2**30)


def _shares_a_module_fixture(item) -> bool:
    """Whether ``item`` reads a fixture its own module defines at module scope."""
    module = item.nodeid.split("::", 1)[0]
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return False
    for name in item.fixturenames:
        for fixture in info.name2fixturedefs.get(name, ()):
            if fixture.scope != "function" and fixture.baseid == module:
                return True
    return False


def pytest_collection_modifyitems(config, items):
    for item in items:
        if _shares_a_module_fixture(item):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
