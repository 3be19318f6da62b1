"""foam_md: three-dimensional wet foams on jax-md.

Bubbles are jax-md particles with radii. Two bubble-bubble interactions are
provided as models that build jax-md style energies: the pairwise Durian
model (``foam_md.models.Durian``, factories in ``foam_md.durian``) and the
many-body Morse-Witten model (``foam_md.models.MorseWitten``, factories in
``foam_md.morse_witten``). Units: surface tension 1, reference radius 1; the
physics is in ``docs/physics.md``.

Importing foam_md changes one thing in the process: if ``jax_md`` has not been
imported yet, it is registered without running its package initialiser
(:func:`foam_md._jax_md_import.install`; 1.3 s instead of 5 s on 2 cores).
``import jax_md`` and ``jax_md.<module>`` keep working; set
``FOAM_MD_FULL_JAX_MD=1`` to import jax-md as usual instead.
"""
import os

from foam_md import _jax_md_import

if os.environ.get('FOAM_MD_FULL_JAX_MD', '') in ('', '0'):
  _jax_md_import.install()

__version__ = '0.1.0'
