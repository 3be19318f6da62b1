"""foam_md: three-dimensional wet foams on jax-md.

Bubbles are jax-md particles with radii. Two bubble-bubble interactions are
provided as jax-md style energy factories: the pairwise Durian model
(``foam_md.durian``) and the many-body Morse-Witten model
(``foam_md.morse_witten``). Units: surface tension 1, reference radius 1.
"""
from foam_md import _jax_md_import

_jax_md_import.install()

__version__ = '0.1.0'
