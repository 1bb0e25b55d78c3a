"""Check that the local references in a written report resolve, relative to the file itself.

A report (``index.md``, ``index.html``, ``report.md``) must be relocatable: every image and
local link has to resolve relative to the file that holds it, never to the working directory,
and never through an absolute path. :func:`broken_links` checks one Markdown or HTML file,
:func:`check_report` a report folder (or a list of files). From the shell::

    python -m raccon.reports.links report/ eval-out/report.md

prints every problem and exits 1, or prints ``N references OK`` and exits 0.

What counts: in Markdown every image (``src``) and link (``href``), reference-style ones and
raw HTML included; in HTML every ``src`` and ``href`` attribute of any tag. URLs with a scheme
(``http:``, ``https:``, ``mailto:``, ``data:`` ...) and pure ``#fragment`` anchors are skipped;
``#fragment`` and ``?query`` are stripped from local paths, which are then URL-decoded. A
``file:`` URL or an absolute path is reported as such. Images and other ``src`` must name a
file; a link (``href``) may also name a folder.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from html.parser import HTMLParser
from pathlib import Path, PurePosixPath
from urllib.parse import unquote, urlsplit

from markdown_it import MarkdownIt
from markdown_it.token import Token

__all__ = [
    "REPORT_FILES",
    "Reference",
    "broken_links",
    "check_report",
    "check_targets",
    "main",
    "references",
]

#: The files that :func:`check_report` looks for in a report folder.
REPORT_FILES = ("index.md", "index.html", "report.md")
MARKDOWN_SUFFIXES = frozenset({".md", ".markdown"})
HTML_SUFFIXES = frozenset({".html", ".htm"})


@dataclass(frozen=True)
class Reference:
    """One reference as written: the file holding it, its line, its kind and its target."""

    file: Path
    line: int
    kind: str  # "image" or "link" (Markdown); "<tag> src" / "<tag> href" (HTML)
    target: str
    needs_file: bool  # an image or other ``src`` must be a file; a link may be a folder

    def where(self) -> str:
        return f"{self.file}:{self.line}: {self.kind} {self.target!r}"


# --- collecting -----------------------------------------------------------------------------


class _HtmlRefs(HTMLParser):
    """Every ``src`` and ``href`` attribute of an HTML text."""

    def __init__(self, file: Path, line_offset: int = 0) -> None:
        super().__init__(convert_charrefs=True)
        self.file = file
        self.line_offset = line_offset
        self.found: list[Reference] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        line = self.getpos()[0] + self.line_offset
        for name, value in attrs:
            if name in ("src", "href") and value is not None:
                self.found.append(Reference(self.file, line, f"<{tag}> {name}", value,
                                            needs_file=name == "src"))


def _html_references(text: str, file: Path, line_offset: int = 0) -> list[Reference]:
    parser = _HtmlRefs(file, line_offset)
    parser.feed(text)
    parser.close()
    return parser.found


def _markdown_parser() -> MarkdownIt:
    return MarkdownIt("commonmark", {"html": True}).enable(["table", "strikethrough"])


def _markdown_references(text: str, file: Path) -> list[Reference]:
    found: list[Reference] = []

    def walk(tokens: Sequence[Token], line: int) -> int:
        """Collect from ``tokens`` (starting on 1-based ``line``); returns the line reached."""
        for tok in tokens:
            if tok.map is not None:
                line = tok.map[0] + 1
            if tok.type == "image":
                found.append(Reference(file, line, "image", str(tok.attrGet("src") or ""),
                                       needs_file=True))
            elif tok.type == "link_open":
                found.append(Reference(file, line, "link", str(tok.attrGet("href") or ""),
                                       needs_file=False))
            elif tok.type in ("html_block", "html_inline"):
                found.extend(_html_references(tok.content, file, line - 1))
            if tok.type in ("softbreak", "hardbreak"):
                line += 1
            if tok.children:
                line = walk(tok.children, line)
        return line

    walk(_markdown_parser().parse(text), 1)
    return found


def references(path: Path) -> list[Reference]:
    """Every reference written in the Markdown or HTML file ``path`` (local or not)."""
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    suffix = path.suffix.lower()
    if suffix in MARKDOWN_SUFFIXES:
        return _markdown_references(text, path)
    if suffix in HTML_SUFFIXES:
        return _html_references(text, path)
    raise ValueError(f"{path}: not a Markdown or HTML file (suffix {path.suffix!r})")


# --- checking -------------------------------------------------------------------------------


def _local_part(target: str) -> str | None:
    """The URL-decoded local path of ``target``, or None if it is not a local file reference.

    Raises ValueError("absolute ...") for references that can never be relocatable.
    """
    target = target.strip()
    if not target or target.startswith(("#", "?")):
        return None  # the document itself
    if target.startswith("//"):
        return None  # scheme-relative URL: another host
    parts = urlsplit(target)
    scheme = parts.scheme.lower()
    if len(scheme) == 1 and target[1:2] == ":":  # a Windows drive letter, not a scheme
        raise ValueError("absolute path")
    if scheme == "file":
        raise ValueError("absolute path (file: URL)")
    if scheme:
        return None  # http(s):, mailto:, data:, ...
    local = unquote(parts.path)
    if not local:
        return None
    if local.startswith(("/", "\\")) or os.path.isabs(local):
        raise ValueError("absolute path")
    return local


def _leaves(root: Path, start: Path, rel: str) -> bool:
    """Whether walking ``rel`` from folder ``start`` ever steps outside ``root`` (lexically)."""
    try:
        depth = len(start.resolve().relative_to(root.resolve()).parts)
    except ValueError:
        return True
    for part in PurePosixPath(rel.replace("\\", "/")).parts:
        if part == "..":
            depth -= 1
            if depth < 0:
                return True
        elif part != ".":
            depth += 1
    return False


def _problem(ref: Reference, root: Path | None) -> str | None:
    """Why ``ref`` is broken, or None if it resolves (or is not a local reference)."""
    try:
        local = _local_part(ref.target)
    except ValueError as err:
        return f"{ref.where()}: {err}"
    if local is None:
        return None
    base = ref.file.parent
    resolved = base / local
    if not resolved.exists():
        return f"{ref.where()}: not found (looked for {resolved})"
    if ref.needs_file and not resolved.is_file():
        return f"{ref.where()}: not a file ({resolved})"
    if root is not None and _leaves(root, base, local):
        return f"{ref.where()}: leaves the report folder {root} (not relocatable)"
    return None


def _is_local(ref: Reference) -> bool:
    try:
        return _local_part(ref.target) is not None
    except ValueError:
        return True


def _scan(path: Path, root: Path | None) -> tuple[int, list[str]]:
    """(number of local references checked, problems) for one file."""
    path = Path(path)
    if not path.is_file():
        return 0, [f"{path}: no such file"]
    try:
        refs = references(path)
    except (ValueError, UnicodeDecodeError) as err:
        return 0, [f"{path}: cannot check: {err}"]
    problems = [p for p in (_problem(r, root) for r in refs) if p is not None]
    return sum(1 for r in refs if _is_local(r)), problems


def broken_links(path: Path, root: Path | None = None) -> list[str]:
    """Every local reference in the Markdown/HTML file ``path`` that does not resolve.

    Each entry reads ``FILE:LINE: KIND 'TARGET': WHY``. References resolve relative to the
    folder holding ``path``. With ``root`` (a report folder), a reference that steps outside it
    (even if the target exists, e.g. ``../report/fig.png``) is reported too.
    """
    return _scan(Path(path), root)[1]


def _expand(items: Path | str | Iterable[Path | str]) -> list[tuple[Path, Path | None]]:
    """(file, report root or None) for each file meant by ``items``; missing ones included."""
    if isinstance(items, (str, os.PathLike)):
        items = [items]
    out: list[tuple[Path, Path | None]] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            present = [p / name for name in REPORT_FILES if (p / name).is_file()]
            # an empty folder must not pass silently: point at what was expected
            out.extend((f, p) for f in present or [p / REPORT_FILES[0]])
        else:
            out.append((p, None))
    return out


def check_targets(items: Path | str | Iterable[Path | str]) -> tuple[int, list[str]]:
    """Like :func:`check_report`, also returning how many local references were checked."""
    checked, problems = 0, []
    for file, root in _expand(items):
        n, found = _scan(file, root)
        checked += n
        problems += found
    return checked, problems


def check_report(dir_or_files: Path | str | Iterable[Path | str]) -> list[str]:
    """Problems of a report: a folder (its ``index.md``, ``index.html``, ``report.md`` where
    present, none at all being a problem, and no reference may leave the folder), a file, or a
    list of either."""
    return check_targets(dir_or_files)[1]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m raccon.reports.links PATH...``: exit 1 and list problems, else 0."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or any(a in ("-h", "--help") for a in args):
        print("usage: python -m raccon.reports.links PATH...  (report folders, .md or .html "
              "files)", file=sys.stderr if not args else sys.stdout)
        return 2 if not args else 0
    checked, problems = check_targets(args)
    for p in problems:
        print(p)
    if problems:
        print(f"{len(problems)} broken reference(s) of {checked} checked", file=sys.stderr)
        return 1
    print(f"{checked} references OK")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
