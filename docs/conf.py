"""Sphinx configuration of the foam_md documentation.

Build: ``sphinx-build -W -b html docs docs/_build/html`` (runs the examples of
``examples/`` for the gallery's pictures, about a minute on 2 cores);
``-D plot_gallery=0`` builds the gallery pages without running them, as
``tests/test_docs.py`` does. foam_md must be importable (an install, or
``PYTHONPATH`` at the checkout).
"""
from pathlib import Path

import foam_md

DOCS = Path(__file__).resolve().parent

project = 'foam_md'
author = 'the foam_md developers'
copyright = '2026, the foam_md developers'
release = version = foam_md.__version__

extensions = [
    'myst_parser',
    'sphinx.ext.autodoc',
    'sphinx.ext.napoleon',
    'sphinx.ext.mathjax',
    'sphinx.ext.viewcode',
    'sphinx_gallery.gen_gallery',
]
source_suffix = {'.rst': 'restructuredtext', '.md': 'markdown'}
root_doc = 'index'
exclude_patterns = ['_build', 'Thumbs.db', '.DS_Store', 'auto_examples/*.ipynb',
                    'auto_examples/*.py', 'auto_examples/*.zip', 'auto_examples/*.json',
                    'sg_execution_times.rst', 'columnar/*.json']

myst_enable_extensions = ['dollarmath', 'amsmath', 'colon_fence']
myst_heading_anchors = 3  # links to sections of the Markdown pages

autodoc_member_order = 'bysource'
autodoc_default_options = {'members': True, 'show-inheritance': False}
autodoc_typehints = 'none'  # the docstrings give shapes and units
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_ivar = True  # Attributes: sections, without duplicating dataclass fields

sphinx_gallery_conf = {
    'examples_dirs': str(DOCS.parent / 'examples'),
    'gallery_dirs': str(DOCS / 'auto_examples'),
    'filename_pattern': r'/plot_',  # run every plot_*.py
    'within_subsection_order': 'FileNameSortKey',
    'download_all_examples': False,
    'remove_config_comments': True,
}

html_theme = 'alabaster'
html_title = f'foam_md {release}'
html_static_path = []
