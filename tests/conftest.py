"""Test-session setup: commands run in-process (``cli.main([...])``) switch on the
persistent compilation cache; point it at a temporary folder instead of the
user's ``~/.cache/pomdpjax/jax``."""
import os
import tempfile

os.environ.setdefault("POMDPJAX_CACHE_DIR", tempfile.mkdtemp(prefix="pomdpjax-test-cache-"))
