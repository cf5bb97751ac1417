"""The documentation's links stay inside the repository and lead somewhere.

Every relative link and image in README.md, CHANGELOG.md and docs/**/*.md must name a file of
the repository (and, with ``#anchor``, a heading of that page); no page may name a path
outside the repository. ``make docs`` (mkdocs build --strict) checks the site as well; these
tests also cover the README, which is not part of the site, and run without mkdocs.
"""

from __future__ import annotations

import re
import unicodedata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted([ROOT / "README.md", ROOT / "CHANGELOG.md", *DOCS.rglob("*.md")])

_FENCE = re.compile(r"^( {0,8})(```|~~~).*?^\1\2[ \t]*$", re.S | re.M)
_CODE_SPAN = re.compile(r"(`+)(?!`).*?(?<!`)\1(?!`)", re.S)
_INLINE = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_REFERENCE = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+\"[^\"]*\")?\s*$", re.M)
_HTML = re.compile(r"""<(?:a|img)\b[^>]*?\b(?:href|src)\s*=\s*["']([^"']+)["']""", re.I)
_HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", re.M)
_CLICK = re.compile(r"^::: mkdocs-click\s*\n((?:[ \t]+:\w+:.*\n?)+)", re.M)

#: Names of places outside the repository that pages once pointed to: a note kept beside the
#: checkout, the shared test data folder, machine paths.
OUTSIDE = (
    re.compile(r"FORMATS\.md"),
    re.compile(r"DESIGN\.md"),
    re.compile(r"\.\./shared\b"),
    re.compile(r"(?<![\w.])shared/data\b"),
    re.compile(r"/work/"),
    re.compile(r"file://"),
)


def _prose(text: str) -> str:
    """``text`` without fenced code blocks and code spans: links in code are not links."""
    return _CODE_SPAN.sub("", _FENCE.sub("", text))


def links(text: str) -> list[str]:
    """Every link target of a Markdown page: inline links and images, reference
    definitions, HTML ``href`` / ``src``."""
    body = _prose(text)
    return [m.group(1) for rx in (_INLINE, _REFERENCE, _HTML) for m in rx.finditer(body)]


def is_relative(target: str) -> bool:
    return not re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target) and not target.startswith("//")


def slug(heading: str) -> str:
    """The anchor Python-Markdown's toc extension (mkdocs' default) gives a heading."""
    text = re.sub(r"<[^>]+>", "", heading)
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)  # a link's text only
    text = text.replace("`", "")
    text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode()
    text = re.sub(r"[^\w\s-]", "", text).strip().lower()
    return re.sub(r"[-\s]+", "-", text)


def _click_anchors(options: str) -> set[str]:
    """The headings mkdocs-click writes for a ``::: mkdocs-click`` block: one per command,
    named by its full command path (``ipmap build-cost-map``)."""
    import importlib

    opts = dict(re.findall(r":(\w+):\s*(.*)", options))
    group = getattr(importlib.import_module(opts["module"]), opts["command"])
    out: set[str] = set()

    def walk(cmd, path: str) -> None:
        out.add(slug(path))
        for name, sub in sorted(getattr(cmd, "commands", {}).items()):
            if not sub.hidden:
                walk(sub, f"{path} {name}")

    walk(group, opts.get("prog_name", opts["command"]))
    return out


def anchors(page: Path) -> set[str]:
    text = page.read_text(encoding="utf-8")
    found = {slug(h) for h in _HEADING.findall(_FENCE.sub("", text))}
    found |= set(re.findall(r"\{\s*#([\w-]+)", text))  # attr_list ids
    for block in _CLICK.findall(text):
        found |= _click_anchors(block)
    # pages that include another file (the changelog page includes CHANGELOG.md)
    for inc in re.findall(r'^--8<--\s+"([^"]+)"', text, re.M):
        found |= anchors(ROOT / inc)
    return found


def check_links(page: Path, text: str | None = None) -> list[str]:
    """What is wrong with the relative links of ``page`` (its ``text``, default: the file's)."""
    problems = []
    text = page.read_text(encoding="utf-8") if text is None else text
    for target in links(text):
        if not is_relative(target):
            continue
        path_part, _, anchor = target.partition("#")
        dest = (page.parent / path_part).resolve() if path_part else page
        where = f"{page.relative_to(ROOT).as_posix()}: link {target!r}"
        if not dest.is_relative_to(ROOT):
            problems.append(f"{where} leads outside the repository")
        elif not dest.exists():
            problems.append(f"{where}: {dest.relative_to(ROOT)} does not exist")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            problems.append(f"{where}: no heading #{anchor} in {dest.relative_to(ROOT)}")
    return problems


def test_every_page_is_checked():
    names = {p.relative_to(ROOT).as_posix() for p in PAGES}
    assert {"README.md", "CHANGELOG.md", "docs/index.md", "docs/cli.md"} <= names
    # links of every kind are found (so that a page full of links is not silently passed)
    sample = (
        '[a](x.md) ![b](img/y.png) [c](z.md#h) <a href="w.md">w</a>\n'
        "[ref]: v.md\n`[no](code.md)`\n```\n[no](fence.md)\n```\n"
    )
    assert links(sample) == ["x.md", "img/y.png", "z.md#h", "v.md", "w.md"]


def test_relative_links_lead_to_files_and_headings():
    problems = [p for page in PAGES for p in check_links(page)]
    assert not problems, "\n".join(problems)


def test_a_broken_link_is_reported():
    text = (
        "[gone](no-such-page.md) [out](../../etc/passwd) [anchor](cli.md#no-such-heading) "
        "[fine](cli.md#ipmap-fuse) ![fine](img/garage-esdf.png)\n"
    )
    problems = check_links(DOCS / "new-page.md", text)
    assert len(problems) == 3, problems
    assert "no-such-page.md does not exist" in problems[0]
    assert "leads outside the repository" in problems[1]
    assert "no heading #no-such-heading in docs/cli.md" in problems[2]


def test_reference_anchors_are_the_commands():
    ref = anchors(DOCS / "cli-reference.md")
    assert {"ipmap", "ipmap-build-cost-map", "ipmap-config-show", "ipmap-fuse"} <= ref


def test_no_page_names_a_path_outside_the_repository():
    problems = []
    for page in PAGES:
        for n, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1):
            if any(rx.search(line) for rx in OUTSIDE):
                problems.append(f"{page.relative_to(ROOT).as_posix()}:{n}: {line.strip()}")
    assert not problems, "\n".join(problems)


def test_figures_are_small_and_used():
    used = {
        (page.parent / t.partition("#")[0]).resolve()
        for page in PAGES
        for t in links(page.read_text(encoding="utf-8"))
        if is_relative(t)
    }
    pictures = sorted((DOCS / "img").glob("*.png"))
    assert pictures
    for png in pictures:
        assert png.stat().st_size < 150 * 1024, f"{png.name}: {png.stat().st_size} bytes"
        assert png.resolve() in used, f"{png.name} is not shown on any page"
