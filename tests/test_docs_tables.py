"""The tables of measured figures in README.md and docs/ are those scripts/write_tables.py writes from docs/data/.

The script runs as a user runs it (a subprocess on the repository, or on a copy of its pages and data):
on the committed data it must reproduce the committed pages exactly, so a figure edited by hand fails;
a table whose data changed is rewritten; a data file without a field stops it with one line naming the
file and the field, exit 2, and the pages untouched. And the README stays at most 15 KB.
"""

import json
import os
import re
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "scripts", "write_tables.py")


def write_tables(root, *args):
    return subprocess.run([sys.executable, SCRIPT, "--root", str(root), *args], capture_output=True, text=True,
                          timeout=120)


def copy_repository_pages(tmp_path):
    """README.md, docs/*.md and docs/data/*.json in a temporary folder with the repository's layout."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    shutil.copy(os.path.join(ROOT, "README.md"), tmp_path / "README.md")
    shutil.copytree(os.path.join(ROOT, "docs"), tmp_path / "docs", ignore=shutil.ignore_patterns("figures"))
    return tmp_path


def marked_tables(text):
    return text.count("<!-- table:")


def test_the_committed_tables_are_those_of_the_committed_data():
    done = write_tables(ROOT, "--check")
    assert done.returncode == 0, done.stderr + done.stdout
    pages = [os.path.join(ROOT, "README.md")] + [os.path.join(ROOT, "docs", f)
                                                  for f in os.listdir(os.path.join(ROOT, "docs")) if f.endswith(".md")]
    total = sum(marked_tables(open(p, encoding="utf-8").read()) for p in pages)
    readme = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
    # The README's two small tables and the docs' tables are all written from data.
    assert "<!-- table:readme_results -->" in readme and "<!-- table:readme_performance -->" in readme
    assert total >= 5, total
    # The README carries no dates (its tables link their data files, which do).
    assert not re.search(r"\b(19|20)\d\d-[01]\d-[0-3]\d\b", readme), re.search(r".*\b(19|20)\d\d-\d\d-\d\d.*", readme)


def test_a_hand_edit_is_found_and_rewritten(tmp_path):
    root = copy_repository_pages(tmp_path)
    page = root / "docs" / "performance.md"
    text = page.read_text(encoding="utf-8")
    start = text.index("<!-- table:rollout -->")
    row = text.index("\n| ", text.index("|---|", start)) + 1   # the first data row of the rollout table
    cell = text.index(" M |", row)
    edited = text[:cell - 1] + ("9" if text[cell - 1] != "9" else "8") + text[cell:]
    page.write_text(edited, encoding="utf-8")

    check = write_tables(root, "--check")
    assert check.returncode == 1, check.stderr + check.stdout
    assert "docs/performance.md: table rollout" in check.stderr
    assert page.read_text(encoding="utf-8") == edited  # --check changes nothing

    fixed = write_tables(root)
    assert fixed.returncode == 0, fixed.stderr
    assert page.read_text(encoding="utf-8") == text
    assert write_tables(root, "--check").returncode == 0


def test_new_data_rewrites_the_table_with_its_machine_and_date(tmp_path):
    root = copy_repository_pages(tmp_path)
    data = root / "docs" / "data" / "rollout.json"
    doc = json.loads(data.read_text(encoding="utf-8"))
    doc["date"], doc["commit"] = "1999-01-02", "abc1234"
    doc["machine"]["cpu"] = "Test CPU 9000"
    doc["rows"][0]["steps_per_s"] = 123_456_789
    data.write_text(json.dumps(doc), encoding="utf-8")
    assert write_tables(root).returncode == 0
    text = (root / "docs" / "performance.md").read_text(encoding="utf-8")
    block = text[text.index("<!-- table:rollout -->"):text.index("<!-- /table:rollout -->")]
    assert "Test CPU 9000" in block and "1999-01-02" in block and "abc1234" in block
    assert block.count("on 1999-01-02") == 1           # machine and date stated once per table
    assert "123.5 M" in block


@pytest.mark.parametrize("field, message", [
    ("date", "docs/data/rollout.json: missing field 'date'"),
    ("machine.cpu", "docs/data/rollout.json: missing field 'machine.cpu'"),
    ("rows.0.steps_per_s", "docs/data/rollout.json: missing field 'rows[0].steps_per_s'"),
])
def test_a_missing_field_is_one_line_naming_file_and_field(tmp_path, field, message):
    root = copy_repository_pages(tmp_path)
    data = root / "docs" / "data" / "rollout.json"
    doc = json.loads(data.read_text(encoding="utf-8"))
    *path, last = field.split(".")
    node = doc
    for part in path:
        node = node[int(part)] if isinstance(node, list) else node[part]
    del node[last]
    data.write_text(json.dumps(doc), encoding="utf-8")
    before = (root / "docs" / "performance.md").read_text(encoding="utf-8")

    done = write_tables(root)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [f"write_tables: {message}"], done.stderr
    assert "Traceback" not in done.stderr
    assert (root / "docs" / "performance.md").read_text(encoding="utf-8") == before


def test_bad_data_and_bad_markers_are_one_line_each(tmp_path):
    root = copy_repository_pages(tmp_path)
    (root / "docs" / "data" / "rollout.json").write_text("{not json", encoding="utf-8")
    done = write_tables(root)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert done.stderr.startswith("write_tables: docs/data/rollout.json: not a JSON document")

    root2 = copy_repository_pages(tmp_path / "second")
    (root2 / "docs" / "extra.md").write_text("a\n<!-- table:no_such_table -->\nb\n<!-- /table:no_such_table -->\n",
                                             encoding="utf-8")
    done = write_tables(root2)
    assert done.returncode == 2
    assert done.stderr.strip() == ("write_tables: docs/extra.md:2: unknown table 'no_such_table' (known: "
                                   + done.stderr.split("(known: ", 1)[1].strip())

    (root2 / "docs" / "extra.md").write_text("<!-- table:rollout -->\nno end\n", encoding="utf-8")
    done = write_tables(root2)
    assert done.returncode == 2
    assert done.stderr.strip() == "write_tables: docs/extra.md:1: table 'rollout' has no closing <!-- /table:rollout -->"


def test_the_readme_is_short_enough_to_read():
    """At most 15 KB, the tables included: the details live in docs/, one topic per page."""
    size = os.path.getsize(os.path.join(ROOT, "README.md"))
    assert size <= 15 * 1024, f"README.md is {size} bytes, more than 15 KB: move a section to docs/"
