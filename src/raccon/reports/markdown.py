"""Markdown for the reports: links that resolve from the file that holds them, and HTML.

A report is a folder a reader may move, zip or open from anywhere, so every reference written
into it is relative to the file that holds it (never to the working directory, never
absolute). The HTML page is rendered by markdown-it-py (CommonMark plus GFM tables) with its
style inline: one self-contained file beside its figures.
"""

from __future__ import annotations

import html
import os
from pathlib import Path
from urllib.parse import quote

from markdown_it import MarkdownIt

__all__ = ["figure_markdown", "markdown_to_html", "relative_link"]


def relative_link(target: Path, holder_dir: Path) -> str:
    """The URL of ``target`` as seen from a file in ``holder_dir``: relative, POSIX, quoted.

    Both paths may be relative (to the working directory) or absolute; they are resolved
    first, so ``report/fig.png`` seen from ``report`` is ``fig.png``.
    """
    rel = os.path.relpath(Path(target).resolve(), Path(holder_dir).resolve())
    return quote(Path(rel).as_posix(), safe="/-_.~")


def figure_markdown(target: Path, holder_dir: Path, caption: str) -> str:
    """An image with its caption below it, as the reports write figures."""
    alt = caption.replace("[", "(").replace("]", ")")
    return f"![{alt}]({relative_link(target, holder_dir)})\n\n*{caption}*"


_STYLE = """
body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;
     line-height:1.45;color:#222}
h1,h2,h3{line-height:1.2}h2{border-bottom:1px solid #ddd;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;font-size:12px;margin:1em 0;display:block;overflow-x:auto}
td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}th{background:#f4f4f4}
td:first-child,th:first-child{text-align:left}
img{max-width:100%;display:block;margin:1em 0 .2em}
blockquote{background:#fff3cd;margin:1em 0;padding:.5em 1em;border-left:4px solid #e0b000}
code{background:#f4f4f4;padding:0 .2em}
"""


def markdown_to_html(md: str, title: str = "RACCON report") -> str:
    """A self-contained HTML page for ``md`` (tables, figures, captions; style inline)."""
    renderer = MarkdownIt("commonmark", {"html": False}).enable("table")
    body = renderer.render(md)
    return ("<!doctype html>\n<html lang='en'><head><meta charset='utf-8'>"
            "<meta name='viewport' content='width=device-width, initial-scale=1'>"
            f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head>\n"
            f"<body>\n{body}</body></html>\n")
