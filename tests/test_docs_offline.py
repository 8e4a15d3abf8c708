"""docs/check_offline.py, the check that the built docs need no network: it finds what a
page would fetch from another host, and (with a browser) that MathJax rendered."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

SPEC = importlib.util.spec_from_file_location(
    "check_offline", Path(__file__).resolve().parents[1] / "docs" / "check_offline.py"
)
check_offline = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(check_offline)

PAGE = """<html><head>
<script src="_static/mathjax/tex-chtml.js"></script>{extra}
</head><body><a href="https://pytorch.org">links may go anywhere</a>
<span class="math notranslate nohighlight">\\(x\\)</span></body></html>"""


@pytest.mark.parametrize(
    "extra",
    [
        '<script src="https://cdn.jsdelivr.net/npm/mathjax@4/tex-mml-chtml.js"></script>',
        '<script src="//cdn.example.org/a.js"></script>',
        '<link rel="stylesheet" href="http://fonts.example.org/a.css">',
        '<img src="https://example.org/logo.png">',
        "<style>@import 'https://fonts.example.org/css';</style>",
        '<div style="background: url(https://example.org/bg.png)"></div>',
    ],
)
def test_a_remote_resource_is_found(tmp_path, extra) -> None:
    (tmp_path / "page.html").write_text(PAGE.format(extra=extra))
    found = check_offline.remote_references(tmp_path)
    assert len(found) == 1 and found[0].startswith("page.html: ")


def test_local_resources_and_links_pass(tmp_path) -> None:
    (tmp_path / "page.html").write_text(PAGE.format(extra='<link href="_static/a.css">'))
    (tmp_path / "_static").mkdir()
    (tmp_path / "_static" / "a.css").write_text("a { background: url(img/x.png) }")
    assert check_offline.remote_references(tmp_path) == []
    assert check_offline.pages_with_math(tmp_path) == [tmp_path / "page.html"]


def test_a_remote_import_in_a_stylesheet_is_found(tmp_path) -> None:
    (tmp_path / "a.css").write_text("@import url('https://fonts.example.org/x.css');")
    assert check_offline.remote_references(tmp_path) == [
        "a.css: css https://fonts.example.org/x.css"
    ]


def test_raw_tex_outside_scripts_counts_and_rendered_math_does_not() -> None:
    dom = "<p>\\(a\\)</p><script>var d = '\\\\(';</script><mjx-container>\\(b\\)</mjx-container>"
    assert len(check_offline._RAW_TEX.findall(check_offline._text_outside_scripts(dom))) == 1
