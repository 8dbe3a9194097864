"""Every document the repository cites is in the repository (issue 17: the repo must stand alone).

Scans the comments and string literals (docstrings included) of every .py file and the whole text of every
.md file, outside .venv, .git, node_modules and caches:

- a ``*.md`` name must be a file of the repository: relative to the citing file's directory, relative to
  the repository root (``docs/algorithms.md``), or, for a bare name (``README.md``), any file of that name;
  a path that leaves the repository does not count;
- ``docs/algorithms.md §N.M`` (and the lists and ranges after it, ``§5.3, 5.4``, ``§1.2-1.6``) must name
  section headings of docs/algorithms.md; likewise ``docs/architecture.md §N``; inside docs/algorithms.md a
  bare ``§N.M`` must name one of its own headings (a paper's section, ``[S3] §4.2``, is not checked);
- ``docs/algorithms.md`` followed directly by a number must write it as ``§N.M``, so that it is checked.

Documents of other projects are allowed by name only where the citing file names their project too
(``OTHER_PROJECTS``).
"""

from __future__ import annotations

import io
import re
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SKIP_DIRS = {".venv", "venv", ".git", "node_modules", "__pycache__", ".pytest_cache", ".mypy_cache",
             ".ruff_cache", ".hypothesis", ".tox", "build", "dist"}
# Another project's document -> the project, which the citing file must name (ros2/rmw_zenoh's design notes).
OTHER_PROJECTS = {"design.md": "rmw_zenoh"}

_MD = re.compile(r"(?<![\w./\\-])((?:\.\.?/)*(?:[\w.-]+/)*[\w-][\w.-]*\.md)(?![\w/-])")
_NUM = r"\d+(?:\.\d+)*"
_LIST = rf"({_NUM}(?:\s*(?:-|,|and)\s*{_NUM}(?![\w.]))*)"
_SECTIONED = {"algorithms.md": "docs/algorithms.md", "architecture.md": "docs/architecture.md"}
_CITE = re.compile(r"\b(?:docs/)?(algorithms|architecture)\.md\]?(?:\([\w./]*\))?`?\s*§\s*" + _LIST)
_UNMARKED = re.compile(r"\bdocs/(algorithms|architecture)\.md`?\s+(\d)")
_BARE = re.compile(r"(?<![\w.)`\]])(?<!\] )§\s*" + _LIST)
_HEADING = re.compile(rf"^#{{2,4}}\s+({_NUM})\.?\s", re.MULTILINE)


def _files() -> list[Path]:
    out = []
    stack = [ROOT]
    while stack:
        d = stack.pop()
        for p in d.iterdir():
            if p.is_dir():
                if p.name not in SKIP_DIRS and not p.name.endswith(".egg-info"):
                    stack.append(p)
            elif p.suffix in (".py", ".md"):
                out.append(p)
    return sorted(out)


def cited_text(path: Path, text: str) -> str:
    """The text of ``path`` that can cite a document: all of a .md file; a .py file's comments and strings."""
    if path.suffix != ".py":
        return text
    parts = []
    try:
        for tok in tokenize.generate_tokens(io.StringIO(text).readline):
            if tok.type == tokenize.COMMENT:
                parts.append(tok.string.lstrip("#"))
            elif tok.type == tokenize.STRING:
                parts.append(tok.string)
    except (tokenize.TokenError, SyntaxError):
        return text  # not valid Python: scan all of it
    return "\n".join(parts)


def section_numbers(markdown: str) -> set[str]:
    """Numbers of the ``##``-``####`` headings: ``## 1. Frames`` -> "1", ``### 1.4 Motion`` -> "1.4"."""
    return set(_HEADING.findall(markdown))


def _numbers(listed: str) -> list[str]:
    return re.findall(_NUM, listed)


def problems(path: Path, text: str, md_files: set[Path], sections: dict[str, set[str]]) -> list[str]:
    """What ``text`` (the content of ``path``) cites that the repository does not hold."""
    found = _problems(path, text, text, md_files, sections)
    if found and path.suffix == ".py":
        # Only comments and strings count. Tokenizing is the slow part and can only drop findings (those in
        # code), so it runs only for a file with findings in its raw text.
        found = _problems(path, cited_text(path, text), text, md_files, sections)
    return found


def _problems(path: Path, body: str, text: str, md_files: set[Path], sections: dict[str, set[str]]) -> list[str]:
    """Findings in ``body``, the citing part of ``text`` (the file's content)."""
    rel = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
    names = {p.name for p in md_files}
    out = []
    for m in _MD.finditer(body):
        name = m.group(1)
        base = name.rsplit("/", 1)[-1]
        if base in OTHER_PROJECTS and OTHER_PROJECTS[base] in text:
            continue
        candidates = [(path.parent / name).resolve(), (ROOT / name).resolve()]
        found = any(c in md_files for c in candidates)
        if not found and "/" not in name:
            found = name in names
        if not found:
            out.append(f"{rel}: cites {name}, which is not a file of the repository")
    for m in _CITE.finditer(body):
        doc = _SECTIONED[f"{m.group(1)}.md"]
        out += [f"{rel}: cites {doc} §{n}, which has no such section" for n in _numbers(m.group(2))
                if n not in sections[doc]]
    for m in _UNMARKED.finditer(body):
        out.append(f"{rel}: cites docs/{m.group(1)}.md {m.group(2)}...: write the section as §N.M")
    if rel == Path("docs/algorithms.md"):
        own = sections["docs/algorithms.md"]
        out += [f"{rel}: refers to §{n}, which has no such section" for m in _BARE.finditer(body)
                for n in _numbers(m.group(1)) if n not in own]
    return out


def _repo_state() -> tuple[list[Path], set[Path], dict[str, set[str]]]:
    files = _files()
    md_files = {p.resolve() for p in files if p.suffix == ".md"}
    sections = {doc: section_numbers((ROOT / doc).read_text(encoding="utf-8")) for doc in _SECTIONED.values()}
    return files, md_files, sections


def test_every_cited_document_and_section_is_in_the_repository() -> None:
    files, md_files, sections = _repo_state()
    assert len(files) > 100 and sections["docs/algorithms.md"] >= {"1.4", "2.4", "10.4"}
    found = []
    for path in files:
        found += problems(path, path.read_text(encoding="utf-8"), md_files, sections)
    assert not found, "\n".join(found)


def test_the_check_catches_bad_citations() -> None:
    """The checker itself: a missing document, a missing section, an unmarked section, a path out of the repo."""
    _, md_files, sections = _repo_state()
    md = ".m" + "d"  # never a literal name here, or the scan above would read it
    services = ROOT / "services" / "example.py"
    cases = {
        f'"""See NOWHERE{md} 1.4."""\n': "NOWHERE",
        f"# the rule of docs/nowhere{md}\n": "docs/nowhere",
        f"# docs/algorithms{md} §99.1\n": "§99.1",
        f"# docs/algorithms{md} §1.4, 99.2\n": "§99.2",
        f"# docs/algorithms{md} §1.2-99.3\n": "§99.3",
        f"# docs/architecture{md} §42\n": "§42",
        f"# docs/algorithms{md} 1.4\n": "write the section",
        f"# ../../shared/docs/zenoh{md}\n": "zenoh",
    }
    for text, expected in cases.items():
        found = problems(services, text, md_files, sections)
        assert any(expected in p for p in found), (text, found)
    good = f'"""docs/algorithms{md} §1.4 and 5.3, docs/zenoh{md}, README{md}; ../docs/protocol{md}."""\n'
    assert problems(services, good, md_files, sections) == []
    doc = ROOT / "docs" / "algorithms.md"
    assert problems(doc, "see §2.4 and §77.7, [S3] §4.2\n", md_files, sections) == [
        "docs/algorithms.md: refers to §77.7, which has no such section"]
