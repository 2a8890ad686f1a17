"""Sphinx configuration: the tutorials as a sphinx-gallery (``pip install -e ".[docs]"``).

    sphinx-build -b html docs docs/_build/html                    # runs every tutorial (minutes)
    sphinx-build -b html -D plot_gallery=0 docs docs/_build/html  # converts them without running

``TORCHRL_DUQ_TUTORIAL_FAST=1`` shrinks the tutorials' sizes for a quick executed build.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))  # _tutorial_order

project = "torchrl_duq"
extensions = ["sphinx_gallery.gen_gallery", "sphinx_design", "sphinx.ext.mathjax"]
exclude_patterns = ["_build"]
html_theme = "alabaster"

sphinx_gallery_conf = {
    "examples_dirs": "../tutorials",
    "gallery_dirs": "tutorials",
    "filename_pattern": r"\.py$",  # every tutorial is executed (the default runs plot_*.py only)
    "within_subsection_order": "_tutorial_order.ReadmeOrder",
    "download_all_examples": False,
}
