"""Seconds to compile the numba kernels of each executable's warm-up, cold (empty cache) and warm (cached).

Each case runs :func:`mcsps_ros.core.warmup.compile_kernels` as the executable
calls it, in a fresh process with an empty ``NUMBA_CACHE_DIR`` (cold: numba
compiles and caches every kernel), then in a second fresh process with the
same folder (warm: numba loads them). Printed per case: the warm-up's wall
time and the process's CPU time, cold and warm, and how many kernels it
compiled cold; ``--kernels`` adds each compiled kernel's own CPU time
(its nested compilations not counted) from numba's ``numba:compile`` events.
The repository's own cache (``__pycache__``) is never touched.

``--optimizer`` also runs the quick start's command, ``optimizer`` with its
defaults, in a fresh cache folder and in a temporary working folder (its MCAP
goes there), and reports the seconds to its ``iteration 0`` line, to its end,
and its CPU time.

    python benchmarks/compile_time.py                       # every case
    python benchmarks/compile_time.py --cases optimizer-pendulum --kernels
    python benchmarks/compile_time.py --optimizer --cases   # only the optimizer's own run
    python benchmarks/compile_time.py --json docs/data/compile_time.json

On a machine shared with other jobs the wall times stretch; the CPU times
much less (compiling is one thread).
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import run_info

# name: (compile_kernels keyword arguments, what runs it)
CASES = {
    "optimizer-pendulum": (dict(benchmark="pendulum", trajectories=1, retest_trajectories=500, record_episodes=3),
                           "optimizer (the quick start), pendulum"),
    "optimizer-mountain_car": (dict(benchmark="mountain_car", trajectories=30, retest_trajectories=1000,
                                    record_episodes=3), "optimizer -p benchmark:=mountain_car"),
    "optimizer-acrobot": (dict(benchmark="acrobot", trajectories=1, retest_trajectories=1, record_episodes=3),
                          "optimizer -p benchmark:=acrobot"),
    "train-pendulum": (dict(benchmark="pendulum", trajectories=1, retest_trajectories=500), "train"),
    "experiment-pendulum-vector": (dict(benchmark="pendulum", maths="vector", trajectories=1,
                                        retest_trajectories=500), "experiment --maths vector"),
    "experiment-pendulum-gradient": (dict(benchmark="pendulum", trajectories=10, retest_trajectories=500,
                                          method="gradient", gradient_batch=10), "experiment --method gradient"),
    "simulator-pendulum": (dict(benchmark="pendulum", role="simulator"), "simulator"),
    "controller-pendulum": (dict(benchmark="pendulum", role="controller"), "controller"),
    "simulator-acrobot": (dict(benchmark="acrobot", role="simulator"), "simulator -p benchmark:=acrobot"),
    "controller-acrobot": (dict(benchmark="acrobot", role="controller"), "controller -p benchmark:=acrobot"),
}
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def child(case, per_kernel):
    """In the measured process: the warm-up of ``case``; prints one JSON line of its figures."""
    started = time.monotonic()
    from numba.core import event

    from mcsps_ros.core import warmup

    imported = time.monotonic()
    compiled = []
    stack = []

    class Kernels(event.Listener):
        def on_start(self, ev):
            stack.append([time.thread_time(), 0.0])

        def on_end(self, ev):
            begun, nested = stack.pop()
            spent = time.thread_time() - begun
            if stack:
                stack[-1][1] += spent
            d = ev.data["dispatcher"]
            name = getattr(d, "py_func", d).__qualname__
            compiled.append({"kernel": f"{getattr(d, 'py_func', d).__module__}.{name}", "depth": len(stack),
                             "own_cpu_s": round(spent - nested, 3),
                             "args": [str(a) for a in ev.data["args"]] if per_kernel else None})

    with event.install_listener("numba:compile", Kernels()):
        warmup.compile_kernels(log=lambda line: None, **CASES[case][0])
    done = time.monotonic()
    usage = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"import_s": imported - started, "warmup_s": done - imported,
                      "cpu_s": usage.ru_utime + usage.ru_stime,
                      "kernels": sum(1 for k in compiled if k["depth"] == 0),
                      "compiled": [k for k in compiled if k["kernel"].startswith("mcsps_ros.")]}))


def run_child(case, cache_dir, per_kernel):
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
    cmd = [sys.executable, os.path.abspath(__file__), "--child", case] + (["--kernels"] if per_kernel else [])
    started = time.monotonic()
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
    wall = time.monotonic() - started
    if out.returncode != 0:
        raise SystemExit(f"compile_time: case {case} failed (exit {out.returncode}): {out.stderr.strip()[-2000:]}")
    figures = json.loads(out.stdout.strip().splitlines()[-1])
    figures["process_s"] = wall
    return figures


def run_optimizer(cache_dir):
    """The quick start's ``optimizer`` in a temporary folder with ``cache_dir``: seconds to iteration 0 and to
    the end, and CPU seconds."""
    exe = os.path.join(os.path.dirname(sys.executable), "optimizer")
    with tempfile.TemporaryDirectory(prefix="compile_time_run_") as cwd:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        started = time.monotonic()
        proc = subprocess.Popen([exe], cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)
        first = compiling = None
        for line in proc.stdout:
            now = time.monotonic() - started
            if compiling is None and "compiling the" in line:
                compiling = now
            if first is None and "iteration     0" in line:
                first = now
        status = proc.wait()
        total = time.monotonic() - started
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if status != 0:
        raise SystemExit(f"compile_time: optimizer exited {status}")
    return {"case": "optimizer-run", "compile_line_s": compiling, "iteration0_s": first, "total_s": total,
            "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", nargs="*", choices=sorted(CASES), default=None,
                        help="warm-ups to measure (default: all; none with --optimizer alone)")
    parser.add_argument("--kernels", action="store_true", help="each compiled kernel's own CPU time")
    parser.add_argument("--optimizer", action="store_true",
                        help="also run the quick start's optimizer cold, then warm, and time its lines")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    run_info.add_json_argument(parser)
    args = parser.parse_args(argv)
    if args.child:
        return child(args.child, args.kernels)
    out = sys.stderr if args.json else sys.stdout
    cases = sorted(CASES) if args.cases is None else args.cases
    rows = []
    print(f"{'case':30s} {'cold s':>7s} {'cold cpu s':>10s} {'kernels':>7s} {'warm s':>7s} {'warm cpu s':>10s}  "
          f"runs as", file=out)
    for case in cases:
        with tempfile.TemporaryDirectory(prefix="compile_time_cache_") as cache:
            cold = run_child(case, cache, args.kernels)
            warm = run_child(case, cache, False)
        row = {"case": case, "runs_as": CASES[case][1], "cold_s": round(cold["warmup_s"], 2),
               "cold_cpu_s": round(cold["cpu_s"], 2), "cold_process_s": round(cold["process_s"], 2),
               "kernels_compiled": cold["kernels"], "warm_s": round(warm["warmup_s"], 2),
               "warm_cpu_s": round(warm["cpu_s"], 2), "warm_process_s": round(warm["process_s"], 2)}
        if args.kernels:
            row["compiled"] = cold["compiled"]
        rows.append(row)
        print(f"{case:30s} {row['cold_s']:7.1f} {row['cold_cpu_s']:10.1f} {row['kernels_compiled']:7d} "
              f"{row['warm_s']:7.2f} {row['warm_cpu_s']:10.2f}  {CASES[case][1]}", file=out, flush=True)
        if args.kernels:
            for k in sorted(cold["compiled"], key=lambda k: -k["own_cpu_s"]):
                if k["own_cpu_s"] >= 0.05:
                    print(f"    {k['own_cpu_s']:6.2f} s  {'  ' * k['depth']}{k['kernel']}", file=out)
    if args.optimizer:
        with tempfile.TemporaryDirectory(prefix="compile_time_cache_") as cache:
            for label in ("cold", "warm"):
                row = {**run_optimizer(cache), "cache": label}
                rows.append(row)
                line0 = "-" if row["compile_line_s"] is None else f"{row['compile_line_s']:.1f}"
                print(f"optimizer, {label}: compile line at {line0} s, iteration 0 at {row['iteration0_s']:.1f} s, "
                      f"exit at {row['total_s']:.1f} s, {row['cpu_s']:.1f} s CPU", file=out, flush=True)
    if args.json:
        import numba

        run_info.write(run_info.document("compile_time", rows, argv, numba=numba.__version__), args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
