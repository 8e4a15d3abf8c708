"""Check that the built docs work without a network (run by .ci/test after the build).

1. No page or stylesheet of the build loads anything from another host: every
   ``<script src>``, ``<link href>`` (stylesheets, icons, preloads), ``<img src>`` and
   the like, and every CSS ``url(...)`` / ``@import``, is relative (links for the reader
   to follow, ``<a href>``, may go anywhere).
2. The math renders: the pages with math are opened in a real headless browser
   (Debian's ``chromium``, ``--dump-dom`` after MathJax ran) and must hold rendered
   math (``mjx-container`` elements, one per formula) and no raw TeX delimiters left in
   their text.

Usage: ``python docs/check_offline.py docs/_build/html [--page algorithms.html ...]``.
Without a browser (``$CHROMIUM`` or ``chromium`` on the PATH) step 2 is skipped with a
note; with ``CI`` set it is an error, since CI installs one (.ci/run).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from html.parser import HTMLParser
from pathlib import Path

# The attributes that make a browser fetch something when the page loads.
_FETCHED = {
    "script": ("src",),
    "link": ("href",),
    "img": ("src", "srcset"),
    "iframe": ("src",),
    "source": ("src", "srcset"),
    "video": ("src", "poster"),
    "audio": ("src",),
    "embed": ("src",),
    "object": ("data",),
}
_REMOTE = re.compile(r"^\s*(?:[a-z][a-z0-9+.-]*:)?//", re.IGNORECASE)
_CSS_REFERENCE = re.compile(r"""(?:url\(\s*['"]?|@import\s+['"])([^'")\s]+)""", re.IGNORECASE)
# MathJax's inline and display delimiters as Sphinx writes them.
_RAW_TEX = re.compile(r"\\\(|\\\[")
_MATH_SPAN = re.compile(r'class="math[ "]')


class _Fetches(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.remote: list[str] = []
        self.inline_css: list[str] = []
        self._in_style = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self._in_style = tag == "style"
        for name, value in attrs:
            if value is None:
                continue
            if name in _FETCHED.get(tag, ()) and _REMOTE.match(value):
                self.remote.append(f"<{tag} {name}={value!r}>")
            if name == "style":
                self.inline_css.append(value)

    def handle_endtag(self, tag: str) -> None:
        if tag == "style":
            self._in_style = False

    def handle_data(self, data: str) -> None:
        if self._in_style:
            self.inline_css.append(data)


def remote_references(build: Path) -> list[str]:
    """``file: what`` for every resource of the build fetched from another host."""
    found = []
    for page in sorted(build.rglob("*.html")):
        parser = _Fetches()
        parser.feed(page.read_text(encoding="utf-8"))
        css = "\n".join(parser.inline_css)
        remote = parser.remote + [f"css {ref}" for ref in _CSS_REFERENCE.findall(css)
                                  if _REMOTE.match(ref)]  # fmt: skip
        found += [f"{page.relative_to(build)}: {what}" for what in remote]
    for sheet in sorted(build.rglob("*.css")):
        for ref in _CSS_REFERENCE.findall(sheet.read_text(encoding="utf-8", errors="replace")):
            if _REMOTE.match(ref):
                found.append(f"{sheet.relative_to(build)}: css {ref}")
    return found


def pages_with_math(build: Path) -> list[Path]:
    return [p for p in sorted(build.rglob("*.html")) if _MATH_SPAN.search(p.read_text("utf-8"))]


def browser() -> str | None:
    return (
        os.environ.get("CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    )


def rendered_dom(executable: str, page: Path) -> str:
    """The page's DOM after its scripts ran, from headless Chromium with no network."""
    with tempfile.TemporaryDirectory() as profile:
        command = [
            executable, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            "--disable-quic", f"--user-data-dir={profile}",
            # the page's own time for MathJax to load from _static and typeset
            "--virtual-time-budget=20000", "--dump-dom", page.resolve().as_uri(),
        ]  # fmt: skip
        done = subprocess.run(command, capture_output=True, text=True, timeout=180, check=False)
    if done.returncode != 0 or "<html" not in done.stdout:
        raise RuntimeError(f"{executable} failed on {page}: {done.stderr.strip()[-800:]}")
    return done.stdout


def _text_outside_scripts(dom: str) -> str:
    dom = re.sub(r"(?is)<(script|style)\b.*?</\1>", "", dom)
    dom = re.sub(r"(?is)<mjx-container\b.*?</mjx-container>", "", dom)
    return dom


def render_problems(executable: str, page: Path) -> list[str]:
    """What is wrong with the math of one page as the browser shows it."""
    source = page.read_text("utf-8")
    formulas = len(_MATH_SPAN.findall(source))
    dom = rendered_dom(executable, page)
    rendered = dom.count("<mjx-container")
    problems = []
    if rendered < formulas:
        problems.append(f"{rendered} rendered formulas (mjx-container) of {formulas}")
    raw = _RAW_TEX.findall(_text_outside_scripts(dom))
    if raw:
        problems.append(f"{len(raw)} raw TeX delimiters left in the text")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("build", type=Path, help="the HTML build folder")
    parser.add_argument(
        "--page", action="append", default=None,
        help="render only these pages (default: every page with math)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    failures = remote_references(args.build)
    for line in failures:
        print(f"[docs] remote resource: {line}", file=sys.stderr)
    pages = [args.build / p for p in args.page] if args.page else pages_with_math(args.build)
    if not pages:
        failures.append("no page with math found: is this a build of the docs?")
    executable = browser()
    if executable is None:
        if os.environ.get("CI"):
            failures.append("no chromium to render the math with (CI installs it: .ci/run)")
        else:
            print("[docs] no chromium on the PATH: the math's rendering was not checked")
    else:
        for page in pages:
            for problem in render_problems(executable, page):
                failures.append(f"{page.relative_to(args.build)}: {problem}")
                print(f"[docs] {failures[-1]}", file=sys.stderr)
        if not failures:
            print(f"[docs] offline: no remote resources; math rendered on {len(pages)} pages")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
