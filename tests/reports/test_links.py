"""raccon.reports.links: local references in written reports must resolve relative to the file."""

from __future__ import annotations

from pathlib import Path

import pytest

from raccon.reports.links import broken_links, check_report, main, references

PNG = b"\x89PNG\r\n\x1a\n"  # the checker only needs the file to exist


def _report(tmp_path: Path) -> Path:
    """A report folder with figures in subfolders: report/figs/a.png, report/run/1/b.png."""
    rep = tmp_path / "report"
    (rep / "figs").mkdir(parents=True)
    (rep / "run" / "1").mkdir(parents=True)
    (rep / "tables").mkdir()
    (rep / "figs" / "a.png").write_bytes(PNG)
    (rep / "run" / "1" / "b c.png").write_bytes(PNG)
    (rep / "tables" / "t.csv").write_text("a\n1\n")
    return rep


GOOD_MD = """\
# Report

![a](figs/a.png "title") and ![b](run/1/b%20c.png) and ![b again](<run/1/b c.png>)

| table | figure |
|---|---|
| [csv](tables/t.csv) | ![a](./figs/a.png?v=2#top) |

See [the tables](tables/), [section](#report), [paper](https://example.org/p.pdf),
[mail](mailto:someone@example.org), ![inline](data:image/png;base64,iVBORw0KGgo=),
[ref-style][r] and <img src="figs/a.png"> too.

[r]: run/1/b%20c.png
"""

GOOD_HTML = """\
<!doctype html><html><head><meta charset="utf-8"><title>t</title>
<link rel="stylesheet" href="https://cdn.example.org/x.css"></head><body>
<h1 id="top">Report</h1>
<img src="figs/a.png" alt="a"><img src="run/1/b%20c.png"><img src="run/1/b c.png">
<a href="#top">top</a> <a href="tables/t.csv?x=1">csv</a> <a href="tables/">tables</a>
<a href="http://example.org">ext</a> <a href="mailto:a@b">m</a>
<img src="data:image/png;base64,iVBORw0KGgo="> <a href="">self</a>
</body></html>
"""


def test_good_markdown_and_html_pass(tmp_path: Path) -> None:
    rep = _report(tmp_path)
    (rep / "index.md").write_text(GOOD_MD)
    (rep / "index.html").write_text(GOOD_HTML)
    assert broken_links(rep / "index.md") == []
    assert broken_links(rep / "index.html") == []
    assert check_report(rep) == []
    # the references really were seen (and not silently skipped)
    md_targets = {r.target for r in references(rep / "index.md")}
    assert {"figs/a.png", "run/1/b%20c.png", "tables/t.csv", "https://example.org/p.pdf"} <= (
        md_targets
    )
    assert len([r for r in references(rep / "index.html") if r.kind == "<img> src"]) == 4


def test_missing_image_is_reported(tmp_path: Path) -> None:
    rep = _report(tmp_path)
    md = rep / "index.md"
    md.write_text("# R\n\nok ![a](figs/a.png)\n\n![gone](figs/missing.png)\n")
    problems = broken_links(md)
    assert len(problems) == 1
    assert "figs/missing.png" in problems[0]
    assert "not found" in problems[0]
    assert f"{md}:5:" in problems[0]  # file and line of the reference

    html = rep / "index.html"
    html.write_text('<p>\n<img src="figs/a.png">\n<img src="figs/missing.png"></p>')
    problems = broken_links(html)
    assert len(problems) == 1
    assert "figs/missing.png" in problems[0] and f"{html}:3:" in problems[0]


def test_cwd_relative_path_is_reported(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """'report/figs/a.png' written inside report/ resolves from the cwd, not from the file."""
    rep = _report(tmp_path)
    monkeypatch.chdir(tmp_path)  # from here the wrong path happens to exist
    assert Path("report/figs/a.png").is_file()
    (rep / "index.md").write_text("![a](report/figs/a.png)\n")
    (rep / "index.html").write_text('<img src="report/figs/a.png">')
    (rep / "report.md").write_text("[table](report/tables/t.csv)\n")
    problems = check_report(rep)
    assert len(problems) == 3
    assert all("not found" in p for p in problems)
    assert {Path(p.split(":")[0]).name for p in problems} == {"index.md", "index.html",
                                                               "report.md"}


def test_absolute_path_is_reported(tmp_path: Path) -> None:
    rep = _report(tmp_path)
    target = (rep / "figs" / "a.png").resolve()
    assert target.is_file()  # it exists, but the report would not survive a move
    (rep / "index.md").write_text(f"![a]({target.as_posix()})\n")
    (rep / "index.html").write_text(
        f'<img src="{target.as_posix()}"><img src="{target.as_uri()}">')
    md_problems = broken_links(rep / "index.md")
    html_problems = broken_links(rep / "index.html")
    assert len(md_problems) == 1 and "absolute path" in md_problems[0]
    assert len(html_problems) == 2 and all("absolute path" in p for p in html_problems)


def test_external_urls_and_anchors_are_ignored(tmp_path: Path) -> None:
    md = tmp_path / "x.md"
    md.write_text(
        "# Top\n\n[a](#top) [b](https://example.org/nope.png) ![c](http://example.org/c.png)\n"
        "[d](mailto:x@example.org) ![e](data:image/png;base64,iVBORw0KGgo=) [f](//cdn.org/x)\n")
    html = tmp_path / "x.html"
    html.write_text('<a href="#top">t</a><img src="https://example.org/i.png">'
                    '<a href="mailto:x@y">m</a><img src="data:image/png;base64,AAAA">')
    assert broken_links(md) == []
    assert broken_links(html) == []
    assert len(references(md)) == 6  # all seen, none local


def test_fragment_query_and_encoding_are_handled(tmp_path: Path) -> None:
    rep = _report(tmp_path)
    md = rep / "index.md"
    md.write_text("![a](figs/a.png#x) ![b](run/1/b%20c.png?v=1) ![c](run/1/b%20d.png#x)\n")
    problems = broken_links(md)
    assert len(problems) == 1 and "b%20d.png" in problems[0]
    assert "b d.png" in problems[0]  # decoded in the path it looked for


def test_directory_is_not_an_image(tmp_path: Path) -> None:
    rep = _report(tmp_path)
    (rep / "index.md").write_text("[folder link is fine](figs)\n\n![folder image](figs)\n")
    problems = broken_links(rep / "index.md")
    assert len(problems) == 1 and "not a file" in problems[0]


def test_report_folder_must_not_be_left(tmp_path: Path) -> None:
    """'../report/figs/a.png' exists, but breaks as soon as the folder is renamed."""
    rep = _report(tmp_path)
    (rep / "index.md").write_text("![a](../report/figs/a.png)\n")
    assert broken_links(rep / "index.md") == []  # a lone file: resolves, fine
    problems = check_report(rep)  # as a report folder: not relocatable
    assert len(problems) == 1 and "leaves the report folder" in problems[0]
    # going up and down inside the folder is fine
    (rep / "run" / "index.md").write_text("![a](../figs/a.png)\n")
    assert broken_links(rep / "run" / "index.md", root=rep) == []


def test_empty_report_folder_is_a_problem(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    problems = check_report(tmp_path / "empty")
    assert len(problems) == 1 and "no such file" in problems[0]


def test_main_exit_codes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rep = _report(tmp_path)
    (rep / "index.md").write_text("![a](figs/a.png) [t](tables/t.csv) [x](https://x.org)\n")
    (rep / "index.html").write_text('<img src="figs/a.png">')
    assert main([str(rep)]) == 0
    assert capsys.readouterr().out.strip() == "3 references OK"

    (rep / "index.html").write_text('<img src="figs/a.png"><img src="report/figs/a.png">')
    assert main([str(rep), str(rep / "index.md")]) == 1
    out = capsys.readouterr().out
    assert "report/figs/a.png" in out and "not found" in out
