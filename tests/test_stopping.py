"""mcsps_ros.stopping, the one signal mechanism, in child processes (a forced exit ends the process it runs in).

Each case is a short script: it puts the handler in, sends itself signals with ``os.kill`` (delivered
before ``os.kill`` returns, the handler runs at the next bytecode) and prints what it sees; the test
checks the exit status and every line of output, exactly. No ROS, no numpy.
"""

import os
import signal
import subprocess
import sys
import textwrap

import pytest

PRELUDE = """
import os, signal, sys
from mcsps_ros import stopping
restore = stopping.install("demo")
def say(*a):
    print(*a, flush=True)
"""


def run(body, preamble=PRELUDE):
    """``(status, stdout lines, stderr lines)`` of a child running ``preamble`` + ``body``."""
    done = subprocess.run([sys.executable, "-c", preamble + textwrap.dedent(body)], capture_output=True, text=True,
                          timeout=120, env=os.environ.copy())
    return done.returncode, done.stdout.splitlines(), done.stderr.splitlines()


def test_a_signal_is_only_recorded():
    code, out, err = run("""
        os.kill(os.getpid(), signal.SIGTERM)
        say("still here", stopping.received() == signal.SIGTERM)
        try:
            stopping.check()
        except stopping.Stopped as exc:
            say(exc.signal_name, exc)
    """)
    assert (code, out, err) == (0, ["still here True", "SIGTERM interrupted by SIGTERM"], [])


@pytest.mark.parametrize("second", ["SIGINT", "SIGTERM"])
def test_a_second_signal_exits_at_once_with_one_line(second):
    code, out, err = run(f"""
        stopping.SAME_REQUEST_SECONDS = 0.0  # any second signal counts (the relay window is tested below)
        os.kill(os.getpid(), signal.SIGINT)
        say("first recorded")
        os.kill(os.getpid(), signal.{second})
        say("not reached")
    """)
    assert (code, out, err) == (130, ["first recorded"], [f"demo: second {second}: exiting now"])


def test_a_signal_relayed_right_after_the_first_is_the_same_request():
    # ros2 launch and fleet pass the terminal's Ctrl-C on to children that got it already.
    code, out, err = run("""
        stopping.SAME_REQUEST_SECONDS = 1e9
        for _ in range(3):
            os.kill(os.getpid(), signal.SIGINT)
        say("recorded", len(stopping._received))
    """)
    assert (code, out, err) == (0, ["recorded 3"], [])


def test_prompt_exit_ends_the_process_on_the_first_signal():
    code, out, err = run("""
        with stopping.prompt_exit("compiling the kernels"):
            say("compiling")
            os.kill(os.getpid(), signal.SIGTERM)
            say("not reached")
    """)
    assert (code, out, err) == (130, ["compiling"], ["demo: SIGTERM while compiling the kernels: exiting"])


def test_prompt_exit_after_a_recorded_signal_exits_at_its_start_with_the_status_given():
    code, out, err = run("""
        os.kill(os.getpid(), signal.SIGINT)
        say("recorded")
        with stopping.prompt_exit("starting", 0):
            say("not reached")
    """)
    assert (code, out, err) == (0, ["recorded"], ["demo: SIGINT while starting: exiting"])


def test_a_forced_exit_waits_for_the_end_of_a_deferred_exit_block():
    code, out, err = run("""
        stopping.SAME_REQUEST_SECONDS = 0.0
        os.kill(os.getpid(), signal.SIGINT)
        with stopping.deferred_exit():
            os.kill(os.getpid(), signal.SIGINT)
            say("the write ends")
            with stopping.deferred_exit():
                say("nested")
            say("still inside")
        say("not reached")
    """)
    assert (code, out, err) == (130, ["the write ends", "nested", "still inside"],
                                ["demo: second SIGINT: exiting now"])


def test_raising_turns_the_first_signal_into_keyboard_interrupt_and_a_second_exits():
    code, out, err = run("""
        stopping.SAME_REQUEST_SECONDS = 0.0
        try:
            with stopping.raising():
                os.kill(os.getpid(), signal.SIGTERM)
                say("not reached")
        except KeyboardInterrupt:
            say("KeyboardInterrupt", stopping.signal_name(stopping.received()))
        os.kill(os.getpid(), signal.SIGINT)
        say("not reached")
    """)
    assert (code, out, err) == (130, ["KeyboardInterrupt SIGTERM"], ["demo: second SIGINT: exiting now"])


def test_raising_after_a_recorded_signal_raises_at_its_start():
    code, out, err = run("""
        os.kill(os.getpid(), signal.SIGINT)
        try:
            with stopping.raising():
                say("not reached")
        except KeyboardInterrupt:
            say("raised at the start")
    """)
    assert (code, out, err) == (0, ["raised at the start"], [])


def test_restore_puts_back_the_handlers_and_ignored_signals_stay_ignored():
    code, out, err = run("""
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # as a background job's SIGINT
        restore = stopping.install("demo")
        say(signal.getsignal(signal.SIGINT) is stopping.record, signal.getsignal(signal.SIGTERM) is signal.SIG_IGN)
        os.kill(os.getpid(), signal.SIGTERM)  # ignored: not recorded
        say(stopping.received())
        again = stopping.install("demo")  # ours already in: keeps them, restores nothing
        again()
        say(signal.getsignal(signal.SIGINT) is stopping.record)
        restore()
        say(signal.getsignal(signal.SIGINT) is signal.default_int_handler, stopping.installed())
    """, preamble="import os, signal\nfrom mcsps_ros import stopping\ndef say(*a):\n    print(*a, flush=True)\n")
    assert (code, out, err) == (0, ["True True", "None", "True", "True False"], [])


def test_without_install_prompt_exit_and_raising_change_nothing():
    code, out, err = run("""
        with stopping.prompt_exit("compiling the kernels"), stopping.raising():
            try:
                os.kill(os.getpid(), signal.SIGINT)  # Python's own handler
            except KeyboardInterrupt:
                say("Python's KeyboardInterrupt")
        say(stopping.received())
    """, preamble="import os, signal\nfrom mcsps_ros import stopping\ndef say(*a):\n    print(*a, flush=True)\n")
    assert (code, out, err) == (0, ["Python's KeyboardInterrupt", "None"], [])


def test_the_module_imports_neither_numpy_nor_rclpy():
    code, out, err = run("""
        say(sorted(m for m in ("numpy", "rclpy", "mcsps_ros.core") if m in sys.modules))
    """)
    assert (code, out, err) == (0, ["[]"], [])
