"""The documents are a manual, not a diary: no ticket numbers, no narrative of what changed, no
path of the machine the figures were measured on; every relative link resolves.

The scan reads prose only: every line of README.md, CHANGELOG.md and docs/**/*.md, and the
comments and docstrings (string statements) of gravfg/**/*.py, with the comments of the shipped
scenarios. tests/ and bench/ are held to the ticket numbers and machine paths, in their comments
and docstrings alone, so a test that builds a temporary directory in code passes. Each hit is
printed as file:line with the text that matched.
"""

from __future__ import annotations

import ast
import functools
import io
import re
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

README_MAX_LINES = 400
ARCHITECTURE_MAX_LINES = 250

#: A ticket number: "issue N", "Issues N", "#N" with N digits. Not the word "issue" without a
#: number, not a colour (hex digits after the hash), not a heading or a comment marker.
TICKET = re.compile(r"\b[Ii]ssues? ?#?\d+\b|(?<![\w&/#])#\d+\b")
#: Narrative of the code's history. Prose about the estimators' settings ("the paper's models",
#: a sensitivity column named by ``--models``) does not match.
HISTORY = re.compile(
    r"\bas before\b|\btoday'?s\b|\b(?:this|last|earlier) session\b|\bthe earlier machine\b"
    r"|\bbefore (?:the|its|this) (?:fix|change|restructure|shortcut|session)\b"
    r"|\((?:was|were) -?\d|[;,] was -?\d"
)
#: A path of the machine a figure was measured on, or data beside the checkout.
MACHINE = re.compile(r"/work/|/root/|/home/\w|\.\./shared\b|(?<![\w.])/tmp/\w")

ALL = (TICKET, HISTORY, MACHINE)
CODE_ONLY = (TICKET, MACHINE)


def _markdown() -> list[Path]:
    files = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md"))]
    return [f for f in files if f.exists()]


@functools.cache
def _python_prose(path: Path) -> tuple[tuple[int, str], ...]:
    """(line, text) of every comment and string statement (docstrings included) of a file."""
    src = path.read_text(encoding="utf-8")
    lines = src.splitlines()
    out = []
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            out.append((tok.start[0], tok.string))
    for node in ast.walk(ast.parse(src)):
        if (
            isinstance(node, ast.Expr)
            and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, str)
        ):
            out.extend((n, lines[n - 1]) for n in range(node.lineno, node.end_lineno + 1))
    return tuple(out)


def _toml_comments(path: Path) -> list[tuple[int, str]]:
    out = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if "#" in line:
            out.append((n, line[line.index("#") :]))
    return out


def _hits(items, path: Path, patterns) -> list[str]:
    rel = path.relative_to(ROOT)
    found = []
    for n, text in items:
        for p in patterns:
            for m in p.finditer(text):
                found.append(f"{rel}:{n}: {m.group(0)!r} in {text.strip()[:100]!r}")
    return found


def _report(found: list[str]) -> None:
    if found:
        print("\n".join(found))
    assert not found, f"{len(found)} hit(s), first: {found[0]}"


def test_markdown_has_no_history_tickets_or_machine_paths():
    found = []
    for f in _markdown():
        lines = f.read_text(encoding="utf-8").splitlines()
        found += _hits(enumerate(lines, 1), f, ALL)
    _report(found)


def test_package_prose_has_no_history_tickets_or_machine_paths():
    found = []
    for f in sorted((ROOT / "gravfg").rglob("*.py")):
        found += _hits(_python_prose(f), f, ALL)
    for f in sorted((ROOT / "scenarios").glob("*.toml")):
        found += _hits(_toml_comments(f), f, CODE_ONLY)
    _report(found)


def test_tests_and_bench_prose_have_no_tickets_or_machine_paths():
    found = []
    for d in ("tests", "bench"):
        for f in sorted((ROOT / d).rglob("*.py")):
            found += _hits(_python_prose(f), f, CODE_ONLY)
    _report(found)


def test_readme_and_architecture_stay_short():
    readme = len((ROOT / "README.md").read_text(encoding="utf-8").splitlines())
    arch = len((ROOT / "docs" / "architecture.md").read_text(encoding="utf-8").splitlines())
    assert readme <= README_MAX_LINES, f"README.md: {readme} lines, at most {README_MAX_LINES}"
    assert arch <= ARCHITECTURE_MAX_LINES, (
        f"docs/architecture.md: {arch} lines, at most {ARCHITECTURE_MAX_LINES}"
    )


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _headings(path: Path) -> tuple[set[str], set[str]]:
    """The anchors of a markdown file (duplicates numbered as GitHub does) and heading texts."""
    anchors, texts, seen = set(), set(), {}
    fenced = False
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            fenced = not fenced
        m = None if fenced else re.match(r"#{1,6} (.+)", line)
        if m:
            text = m.group(1).strip()
            texts.add(text.replace("`", ""))
            s = _slug(text)
            k = seen.get(s, 0)
            anchors.add(s if k == 0 else f"{s}-{k}")
            seen[s] = k + 1
    return anchors, texts


LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def test_relative_links_resolve_to_files_and_headings():
    bad = []
    for f in _markdown():
        fenced = False
        for n, line in enumerate(f.read_text(encoding="utf-8").splitlines(), 1):
            if line.startswith("```"):
                fenced = not fenced
            if fenced:
                continue
            for target in LINK.findall(line):
                if re.match(r"[a-z]+:", target):
                    continue  # http(s), mailto: not a file of the repository
                path, _, anchor = target.partition("#")
                dest = (f.parent / path).resolve() if path else f
                rel = f.relative_to(ROOT)
                if not dest.exists():
                    bad.append(f"{rel}:{n}: {target}: no such file")
                elif anchor and anchor not in _headings(dest)[0]:
                    bad.append(f"{rel}:{n}: {target}: no heading with anchor #{anchor}")
    _report(bad)


#: A code comment's pointer into a document: the file with an anchor, or the file, a comma and
#: a quoted heading (or the heading's beginning).
DOC_REF = re.compile(r"(docs/[\w/.-]+\.md)(?:#([\w-]+)|[,:] \"([^\"]+)\")?")


@pytest.mark.parametrize("tree", ["gravfg", "tests", "bench"])
def test_code_pointers_into_documents_resolve(tree):
    bad = []
    for f in sorted((ROOT / tree).rglob("*.py")):
        for n, text in _python_prose(f):
            for doc, anchor, heading in DOC_REF.findall(text):
                dest = ROOT / doc
                rel = f.relative_to(ROOT)
                if not dest.exists():
                    bad.append(f"{rel}:{n}: {doc}: no such file")
                    continue
                anchors, texts = _headings(dest)
                if anchor and anchor not in anchors:
                    bad.append(f"{rel}:{n}: {doc}#{anchor}: no such heading")
                if heading and not any(t.startswith(heading) for t in texts):
                    bad.append(f'{rel}:{n}: {doc}, "{heading}": no such heading')
    _report(bad)
