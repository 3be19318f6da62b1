"""Test configuration: the accuracy tests run in float64.

``jax_enable_x64`` must be set before any JAX array is created. pytest imports
this file before any test module, so the update below runs before the test
modules import ``foam_md`` or ``jax_md``. (foam_md builds no JAX arrays when it
is imported, so importing it earlier would do no harm either: checked by
importing every foam_md module first and enabling x64 afterwards, which gives
the same float64 results.) Tests that need float32 (``test_stress.py``) switch
it off locally with the ``jax.enable_x64(False)`` context manager.
"""
import jax

jax.config.update('jax_enable_x64', True)

import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _x64_is_on():
  # a test that leaks a disabled x64 state would silently turn every later
  # test into a float32 test
  assert jax.config.jax_enable_x64
  yield
  assert jax.config.jax_enable_x64

