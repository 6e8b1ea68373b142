"""The documentation's rules, checked on the repository's tracked text files.

* ``README.md`` is a short guide for users: at most :data:`README_LIMIT` bytes, and it names the
  two set-up commands, ``python3 dev.py main`` and ``python3 dev.py test``.
* No tracked text file (:data:`TEXT_SUFFIXES`) refers to material outside the repository (the
  parent directory's shared folder, the design-notes file), tells how the project was developed
  (numbered work sessions, periods of work) or quotes a test count.
* Every relative link in ``README.md``, ``deploy/README.md`` and ``docs/*.md`` resolves to an
  existing file.

Each rule is a function over text (or paths) that returns what breaks it; the tests apply them
to the repository and, separately, to samples that break each rule, so a rule that stopped
finding anything would fail too.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: the README's hard size limit, bytes
README_LIMIT = 12 * 1024
#: the commands the README must name
DEV_COMMANDS = ("python3 dev.py main", "python3 dev.py test")
#: the tracked files that are text the rules apply to
TEXT_SUFFIXES = (".py", ".md", ".toml", ".txt", ".json", ".service", ".sh", ".cfg", ".conf")
#: the Markdown files whose relative links must resolve
LINKED_DOCS = ("README.md", "deploy/README.md", "docs/*.md")

# The forbidden phrases are assembled from pieces so that this file does not contain them.
_OUTSIDE = re.compile(re.escape("../" + "shared") + "|" + re.escape("DESIGN" + ".md"))
_HISTORY = re.compile(r"(?i)\bsessions?[ \t]+\d+|\bwork[ \t]+periods?\b")
_TEST_COUNT = re.compile(r"(?i)\b\d[\d,]*[ \t]+(?:tests|passed)\b")
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def tracked_files() -> list[Path]:
    """The repository's tracked files (git), or every file outside .git and .venv without git."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=30
        ).stdout.decode()
        paths = [ROOT / p for p in out.split("\0") if p]
    except (OSError, subprocess.SubprocessError):
        skip = {".git", ".venv"}
        paths = [p for p in ROOT.rglob("*") if not skip & set(p.relative_to(ROOT).parts)]
    return [p for p in paths if p.is_file()]


def text_files() -> list[Path]:
    return [p for p in tracked_files() if p.name.endswith(TEXT_SUFFIXES)]


def forbidden_phrases(text: str) -> list[str]:
    """Every phrase of ``text`` that breaks the repository's wording rules."""
    found = []
    for pattern in (_OUTSIDE, _HISTORY, _TEST_COUNT):
        found += [m.group(0) for m in pattern.finditer(text)]
    return found


def relative_links(markdown: str) -> list[str]:
    """The link targets of ``markdown`` that point into the repository (no URL, no bare anchor),
    without their ``#fragment``."""
    out = []
    for target in _LINK.findall(markdown):
        if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target) or target.startswith("#"):
            continue  # https:, mailto:, ... or a link within the page
        out.append(target.split("#", 1)[0])
    return out


def broken_links(doc: Path) -> list[str]:
    """The relative links of ``doc`` whose file does not exist."""
    return [t for t in relative_links(doc.read_text()) if not (doc.parent / t).exists()]


def missing_commands(readme: str) -> list[str]:
    return [c for c in DEV_COMMANDS if c not in readme]


def linked_docs() -> list[Path]:
    docs: list[Path] = []
    for pattern in LINKED_DOCS:
        docs += sorted(ROOT.glob(pattern))
    return docs


# -- the repository ------------------------------------------------------------------------------


def test_the_readme_is_at_most_12_kb():
    size = len((ROOT / "README.md").read_bytes())
    assert size <= README_LIMIT, f"README.md is {size} bytes, the limit is {README_LIMIT}"


def test_the_readme_names_the_two_dev_commands():
    assert not missing_commands((ROOT / "README.md").read_text())


def test_no_tracked_text_file_has_a_forbidden_phrase():
    files = text_files()
    assert any(p.name == "README.md" for p in files)  # the walk found the repository
    bad = []
    for path in files:
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        bad += [f"{path.relative_to(ROOT)}: {phrase!r}" for phrase in forbidden_phrases(text)]
    assert not bad, "\n".join(bad)


def test_every_relative_link_in_the_docs_resolves():
    docs = linked_docs()
    assert ROOT / "README.md" in docs and len(docs) > 2
    bad = [f"{d.relative_to(ROOT)} -> {t}" for d in docs for t in broken_links(d)]
    assert not bad, "\n".join(bad)


# -- each rule catches what it forbids -----------------------------------------------------------


def test_the_phrase_rule_catches_each_forbidden_phrase():
    # (text, the phrase found), each split so that this file does not contain it
    samples = [
        (("see ../", "shared/paper"), ("../", "shared")),
        (("as DESIGN", ".md says"), ("DESIGN", ".md")),
        (("measured in sess", "ion 6's run"), ("sess", "ion 6")),
        (("Sess", "ions 3 and 4"), ("Sess", "ions 3")),
        (("the third work ", "period"), ("work ", "period")),
        (("all 954 ", "tests green"), ("954 ", "tests")),
        (("1,201 ", "passed in 4 min"), ("1,201 ", "passed")),
    ]
    for text, phrase in samples:
        assert forbidden_phrases("".join(text)) == ["".join(phrase)], text


def test_the_phrase_rule_leaves_ordinary_words_alone():
    for text in (
        "the Zenoh session closes",
        "every session it accepts",
        "tests/test_docs.py",
        "the tests pass",
        "3 runs: 2.50-3.20 %",
        "docs/design.md, Frames",
    ):
        assert forbidden_phrases(text) == [], text


def test_the_link_rule_finds_a_missing_file(tmp_path):
    (tmp_path / "there.md").write_text("x")
    (tmp_path / "sub").mkdir()
    doc = tmp_path / "doc.md"
    doc.write_text(
        "[ok](there.md) [dir](sub) [anchor](there.md#part) [web](https://example.org/x.md)\n"
        "[page](#local) ![img](missing.png) [gone](docs/gone.md) [up](../nowhere.md)\n"
    )
    assert broken_links(doc) == ["missing.png", "docs/gone.md", "../nowhere.md"]


def test_the_command_rule_catches_a_missing_command():
    assert missing_commands("run python3 dev.py main") == ["python3 dev.py test"]
    assert missing_commands("python3 dev.py main, then python3 dev.py test") == []
