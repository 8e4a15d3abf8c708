"""Sphinx configuration of the torch-incsfa documentation.

Build (the CI command; it must finish without a single warning)::

    .venv/bin/python -m sphinx -W --keep-going -b html docs docs/_build/html
"""

from __future__ import annotations

import re
from pathlib import Path

import torch_incsfa

DOCS = Path(__file__).resolve().parent

# -- Project -----------------------------------------------------------------------
project = "torch-incsfa"
author = "torch-incsfa developers"
copyright = "2026, torch-incsfa developers"
release = torch_incsfa.__version__
version = ".".join(release.split(".")[:2])

# -- General -----------------------------------------------------------------------
extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    # MathJax from the build's own _static/mathjax, not from a CDN: the pages are read
    # offline too (docs/check_offline.py, run by .ci/test, checks every page).
    "sphinx-mathjax-offline",
    "sphinx.ext.viewcode",
    "sphinx.ext.intersphinx",
    "myst_parser",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]
nitpicky = False

# -- autodoc / napoleon ------------------------------------------------------------
autodoc_typehints = "description"
autodoc_typehints_description_target = "documented_params"
autodoc_member_order = "bysource"
autodoc_class_signature = "mixed"
# The layers are torch.nn.Module subclasses: do not pull torch's own docstrings into
# methods we override without documenting (``extra_repr``, ...).
autodoc_inherit_docstrings = False

napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_include_init_with_doc = False
napoleon_use_rtype = False
# "Shape:" (torch.nn convention) is rendered as its own section.
napoleon_custom_sections = ["Shape"]

# -- intersphinx -------------------------------------------------------------------
# Links to PyTorch, NumPy, scikit-learn, torchrl and tensordict from inventories written
# here (the build is offline; docs/_inventories.py lists the linked names).
import sys  # noqa: E402

sys.path.insert(0, str(DOCS))
from _inventories import write_inventories  # noqa: E402

intersphinx_mapping = write_inventories(DOCS / "_build" / "inventories")

# -- MyST --------------------------------------------------------------------------
myst_enable_extensions = ["dollarmath"]
myst_heading_anchors = 3

# -- HTML --------------------------------------------------------------------------
html_theme = "alabaster"
html_title = f"torch-incsfa {release}"
html_static_path: list[str] = []

# -- Optional pages ----------------------------------------------------------------
# Pages written by other work streams appear in the toctree of index.rst only once
# their source file exists. A toctree glob would do this too, but Sphinx warns about a
# glob that matches nothing (and -W makes that fatal), so index.rst lists every page
# and the lines of *optional* pages that do not exist yet are dropped while it is read.
OPTIONAL_PAGES = (
    "sklearn",
    "visual_room",
    "results",
    "comparison",
    "performance",
    "hierarchy",
    "torchrl",
    "distributed",
)


def _drop_missing_optional_pages(app, docname: str, source: list[str]) -> None:
    if docname != root_doc:
        return
    missing = [page for page in OPTIONAL_PAGES if page not in app.env.found_docs]
    for page in missing:
        source[0] = re.sub(rf"(?m)^[ \t]+{re.escape(page)}[ \t]*\n", "", source[0])


def _reread_index_when_pages_change(app, env, added, changed, removed) -> list[str]:
    # An incremental build must re-read index.rst when a page appears or disappears,
    # as Sphinx does for documents with glob toctrees.
    return [root_doc] if (added or removed) else []


# -- Cross-references to submodule paths -------------------------------------------
# The API page documents the public names (torch_incsfa.cimca_update); docstrings may
# refer to the defining module (torch_incsfa.cimca.cimca_update). autodoc records such
# canonical names for classes only, so resolve the other ones to the public name.
_SUBMODULES = ("amnesic", "ccipca", "cimca", "incsfa")


def _resolve_submodule_alias(app, env, node, contnode):
    if node.get("refdomain") != "py":
        return None
    parts = node.get("reftarget", "").split(".")
    if len(parts) < 3 or parts[0] != "torch_incsfa" or parts[1] not in _SUBMODULES:
        return None
    public = ".".join(["torch_incsfa", *parts[2:]])
    return env.get_domain("py").resolve_xref(
        env, node["refdoc"], app.builder, node["reftype"], public, node, contnode
    )


def setup(app) -> None:
    app.connect("source-read", _drop_missing_optional_pages)
    app.connect("env-get-outdated", _reread_index_when_pages_change)
    app.connect("missing-reference", _resolve_submodule_alias)
