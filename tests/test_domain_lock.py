"""The test runs' ROS domain ids (tests/domain_lock.py): concurrent holders never share one."""

import os
import subprocess
import sys
import textwrap

import pytest

import conftest
import domain_lock

HERE = os.path.dirname(os.path.abspath(__file__))

# Takes an id, says which, holds it until its stdin closes.
HOLDER = textwrap.dedent("""
    import sys
    sys.path.insert(0, sys.argv[1])
    import domain_lock
    folder, first, stop = sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    wanted = int(sys.argv[5]) if len(sys.argv) > 5 else None
    try:
        domain_id, fd = domain_lock.acquire(range(first, stop), folder, wanted)
    except domain_lock.NoFreeDomain as exc:
        print("none", exc, flush=True)
        sys.exit(3)
    print(domain_id, flush=True)
    sys.stdin.read()
""")


def start_holder(folder, ids, wanted=None):
    args = [sys.executable, "-c", HOLDER, HERE, str(folder), str(ids.start), str(ids.stop)]
    return subprocess.Popen(args + ([] if wanted is None else [str(wanted)]), stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)


def answer(holder):
    return holder.stdout.readline().strip()


def release(*holders):
    for h in holders:
        h.stdin.close()
        h.wait(timeout=30)


def test_this_run_holds_its_domain_id():
    assert os.environ["ROS_DOMAIN_ID"] == str(conftest.DOMAIN_ID)
    assert conftest.DOMAIN_ID in domain_lock.DOMAIN_IDS or "MCSPS_TEST_DOMAIN_ID" in os.environ
    # Asking for our own id from another process must fail while this run lives.
    holder = start_holder(domain_lock.LOCK_DIR, domain_lock.DOMAIN_IDS, wanted=conftest.DOMAIN_ID)
    try:
        reply = answer(holder)
        assert reply.startswith("none") and f"pid {os.getpid()}" in reply, reply
    finally:
        release(holder)
    assert holder.returncode == 3


def test_concurrent_holders_of_the_shared_folder_get_distinct_ids():
    holders = [start_holder(domain_lock.LOCK_DIR, domain_lock.DOMAIN_IDS) for _ in range(2)]
    try:
        ids = [int(answer(h)) for h in holders]
    finally:
        release(*holders)
    assert len(set(ids)) == 2 and conftest.DOMAIN_ID not in ids


def test_holders_started_together_share_nothing_and_the_last_is_refused(tmp_path):
    ids = range(40, 45)
    holders = [start_holder(tmp_path, ids) for _ in range(len(ids))]   # all racing for the same files
    try:
        got = [int(answer(h)) for h in holders]
        assert sorted(got) == list(ids)
        extra = start_holder(tmp_path, ids)
        reply = answer(extra)
        assert extra.wait(timeout=30) == 3
        assert reply.startswith("none") and "no free ROS domain id in 40..44" in reply, reply
        # An id comes free when its holder ends, whatever way: the kernel drops the lock.
        holders[0].kill()
        holders[0].wait(timeout=30)
        again = start_holder(tmp_path, ids)
        assert answer(again) == str(got[0])
        release(again)
    finally:
        for h in holders:
            if h.poll() is None:
                release(h)


def test_explicit_id_is_refused_while_held(tmp_path):
    with pytest.raises(domain_lock.NoFreeDomain, match="ROS domain 7 .* is held by another test run"):
        first = start_holder(tmp_path, range(1, 102), wanted=7)
        try:
            assert answer(first) == "7"
            domain_lock.acquire(folder=str(tmp_path), wanted=7)
        finally:
            release(first)
