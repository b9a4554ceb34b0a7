import gc
import os
import tempfile

import jax
import pytest

jax.config.update("jax_enable_x64", True)
# the command line keeps compiled programs on disk (jaxsph.compile_cache): a fresh folder per test
# session keeps the suite independent of earlier runs and of the user's own cache
os.environ.setdefault("JAXSPH_CACHE_DIR", tempfile.mkdtemp(prefix="jaxsph-test-xla-"))


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop compiled executables after each test module.

    Every test builds its own models, so one pytest process compiles hundreds of
    XLA programs; XLA:CPU's JIT keeps each in its own memory mappings, and a full
    run (slow tests included) hit the kernel's limit of 65 530 mappings per
    process (vm.max_map_count) and aborted inside LLVM.  Clearing JAX's caches
    lets the executables, and their mappings, be freed.
    """
    yield
    jax.clear_caches()
    gc.collect()
