"""The repository points only at itself: no path outside it, no tracker number, no dated figure in the code.

Someone who clones the repository has its files and nothing else, so every text file that git tracks
(README, docs, code, docstrings, comments, tests, configuration, launch files) is scanned for

* paths outside the repository: a parent folder's notes (``../`` + ``shared``, its ``reference`` and
  ``paper`` folders), absolute paths of the machines it was written on (``/`` + ``work/``, home folders),
  and Markdown links whose target is not a file of the repository;
* issue-tracker numbers ("issue" followed by a number, with or without ``#``): the tracker is not part of
  the clone, so a comment says what it means instead;
* dates in Python files (``YYYY-MM-DD``): measured figures live in docs/ tables, where each table states
  its machine and date once; a docstring or comment says what and why.

Each failure names the file and the line. The patterns below are assembled from pieces so that this file
does not match itself.
"""

import os
import re
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

_ISSUE = "iss" + "ue"
# The word followed by a number ("... 10", "... #3", plural, hyphenated, in an identifier as "..._8"); not the
# possessive, "tissue" or "issued".
ISSUE_NUMBER = re.compile(r"(?<![a-z])" + _ISSUE + r"s?[ \t_]*[-#]?[ \t_]*#?\d+", re.IGNORECASE)
OUTSIDE_PATHS = [
    re.compile(re.escape("../" + "shared")),
    re.compile(r"\b" + "shared" + r"/(?:reference|paper)\b"),
    re.compile(r"(?<![\w.])/" + "work" + r"/"),
    re.compile(r"(?<![\w.])/(?:" + "home" + "|" + "Users" + r")/[A-Za-z_][\w.-]*"),
    re.compile(r"(?<![\w.])/" + "root" + r"/"),
]
DATE = re.compile(r"\b20\d\d-[01]\d-[0-3]\d\b")
# [text](target): a relative target, not a URL, an anchor or an e-mail address.
MARKDOWN_LINK = re.compile(r"\]\(([^)\s]+)\)")


def tracked_files():
    """Repository-relative paths of the tracked files (git ls-files), or of every file outside caches."""
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
        return sorted(p for p in out.decode("utf-8").split("\0") if p)
    except (OSError, subprocess.CalledProcessError):  # not a git checkout (an unpacked source archive)
        skip = {".git", ".venv", "__pycache__", "build", "install", "log", ".pytest_cache"}
        found = []
        for folder, dirs, files in os.walk(ROOT):
            dirs[:] = [d for d in dirs if d not in skip and not d.endswith(".egg-info")]
            found += [os.path.relpath(os.path.join(folder, f), ROOT) for f in files]
        return sorted(found)


def text_lines(path):
    """The lines of a text file, or None for a binary one (a NUL byte, or not UTF-8)."""
    try:
        with open(os.path.join(ROOT, path), "rb") as f:
            data = f.read()
    except FileNotFoundError:  # deleted in the work tree, not yet in git
        return None
    if b"\0" in data:
        return None
    try:
        return data.decode("utf-8").splitlines()
    except UnicodeDecodeError:
        return None


def link_problem(path, target):
    """Why a Markdown link target of ``path`` leaves the repository or points at nothing (None if fine)."""
    if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.IGNORECASE) or target.startswith(("#", "<")):
        return None  # a URL (https:, mailto:, ws:) or an anchor in the same page
    file_part = target.split("#", 1)[0]
    if not file_part:
        return None
    if file_part.startswith("/"):
        return f"absolute link {target}"
    resolved = os.path.normpath(os.path.join(ROOT, os.path.dirname(path), file_part))
    if os.path.relpath(resolved, ROOT).startswith(".."):
        return f"link {target} leaves the repository"
    if not os.path.exists(resolved):
        return f"link {target} points at no file of the repository"
    return None


def problems_in(path, lines):
    """Every reference outside the repository in one file: ``path:line: what``."""
    found = []
    for number, line in enumerate(lines, 1):
        where = f"{path}:{number}"
        for pattern in OUTSIDE_PATHS:
            for match in pattern.finditer(line):
                found.append(f"{where}: path outside the repository {match.group(0)!r}: {line.strip()}")
        for match in ISSUE_NUMBER.finditer(line):
            found.append(f"{where}: tracker number {match.group(0)!r}: {line.strip()}")
        if path.endswith(".py"):
            for match in DATE.finditer(line):
                found.append(f"{where}: date {match.group(0)} in code (figures and dates live in docs/): "
                             f"{line.strip()}")
        if path.endswith(".md"):
            for match in MARKDOWN_LINK.finditer(line):
                why = link_problem(path, match.group(1))
                if why:
                    found.append(f"{where}: {why}")
    return found


def test_every_tracked_file_points_only_inside_the_repository():
    files = tracked_files()
    assert "README.md" in files, files[:20]
    found = []
    scanned = 0
    for path in files:
        lines = text_lines(path)
        if lines is None:
            continue
        scanned += 1
        found += problems_in(path, lines)
    assert scanned > 50, f"only {scanned} text files found under {ROOT}"
    assert not found, f"{len(found)} reference(s) outside the repository:\n" + "\n".join(found)


@pytest.mark.parametrize("line", [
    "see " + _ISSUE + " 10, section 3",
    "(" + _ISSUE.capitalize() + " #3)",
    _ISSUE + "s 4 and 5",
    "from " + "../" + "shared" + "/reference/benchmarks.md",
    "the " + "shared" + "/paper notes",
    "cd /" + "work" + "/main",
    "written in /" + "home" + "/alice/notes",
])
def test_the_scan_flags_a_reference_outside(line):
    assert problems_in("x.md", [line]), line


@pytest.mark.parametrize("line", [
    "the " + _ISSUE + "'s targets",
    "a t" + _ISSUE + " 5 of",
    "it " + _ISSUE + "d 3 warnings",
    "docs/ros.md and ../msg_docs/README.md",
    "launch_ros writes /tmp/launch_params_* files",
    "2 cores, 12,300 steps/s",
])
def test_the_scan_leaves_ordinary_text_alone(line):
    assert problems_in("x.txt", [line]) == [], line


def test_the_scan_checks_markdown_links_and_dates_in_code():
    assert problems_in("docs/x.md", ["[a](no_such_page.md)"])                 # a missing page
    assert problems_in("docs/x.md", ["[a](../../elsewhere.md)"])              # leaves the repository
    assert problems_in("docs/x.md", ["[a](https://example.org/x) [b](#top)"]) == []
    assert problems_in("README.md", ["[a](docs/kernels.md#speed)"]) == []
    assert problems_in("m.py", ["# measured on " + "2026" + "-12-16: 3 s"])
    assert problems_in("m.md", ["measured on " + "2026" + "-12-16"]) == []  # docs tables carry dates
