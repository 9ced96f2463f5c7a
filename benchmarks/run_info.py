"""The ``--json`` document every benchmark writes: what was run, where, when, on which code, and its figures.

One JSON object per run, so that a table in docs/ can always be traced to the run that measured it
(``scripts/write_tables.py`` builds the tables from these files)::

    {"benchmark": "rollout", "format": 1,
     "machine": {"cpu": "AMD EPYC 7B13", "cores": 2, "vector_isa": "avx2"},
     "date": "YYYY-MM-DD", "command": "python benchmarks/rollout.py --json ...",
     "commit": "9d9380a" (with "-dirty" if the work tree had changes),
     "rows": [...]}                          # the benchmark's own figures, one object per measurement

``--json`` alone prints the document on stdout (the human-readable lines go to stderr meanwhile);
``--json PATH`` writes it to PATH whole (:func:`mcsps_ros.files.write_text`: a temporary file in the same
folder, then a rename), so an interrupted run never leaves a torn data file under the final name.
"""

import datetime
import json
import math
import os
import platform
import shlex
import subprocess
import sys

from mcsps_ros import files

FORMAT = 1
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def add_json_argument(parser):
    parser.add_argument("--json", nargs="?", const="-", metavar="PATH",
                        help="write the run as one JSON document (machine, date, command, commit, rows) to PATH, "
                             "or to stdout without PATH")


def cpu_model():
    """The CPU's model name from /proc/cpuinfo (Linux), else platform.processor(), else 'unknown'."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return " ".join(line.split(":", 1)[1].split())
    except OSError:
        pass
    return platform.processor() or "unknown"


def vector_isa():
    """The widest x86 vector extension the CPU reports: 'avx512', 'avx2', 'sse' or 'unknown'."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        return "unknown"
    if "avx512f" in flags:
        return "avx512"
    if "avx2" in flags:
        return "avx2"
    return "sse" if flags else "unknown"


def git_commit():
    """The checkout's short commit, with '-dirty' if tracked files differ from it; 'unknown' outside git."""
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                                check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + ("-dirty" if dirty else "")


def _finite(value):
    """NaN and infinities as null (JSON has neither), recursively."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def document(benchmark, rows, argv=None, **extra):
    """The run's JSON document (a dict); ``argv`` defaults to this process's arguments."""
    script = os.path.relpath(os.path.abspath(sys.argv[0]), ROOT)
    args = sys.argv[1:] if argv is None else list(argv)
    doc = {"benchmark": benchmark, "format": FORMAT,
           "machine": {"cpu": cpu_model(), "cores": os.cpu_count(), "vector_isa": vector_isa()},
           "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d"),
           "command": " ".join(["python", shlex.quote(script)] + [shlex.quote(a) for a in args]),
           "commit": git_commit()}
    doc.update(extra)
    doc["rows"] = list(rows)
    return _finite(doc)


def write(doc, path):
    """Print ``doc`` (path '-') or write it to ``path`` atomically."""
    text = json.dumps(doc, indent=1, sort_keys=False) + "\n"
    if path == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    files.write_text(path, text)  # a temporary beside it, fsync, rename: whole or absent
    print(f"wrote {path}", file=sys.stderr)
