"""Benchmark (issue 15 item 5): the workstation up and usable after ``reflectlab-gui``.

Starts the workstation as ``reflectlab-gui`` does (``app.main``: the virtual
digitizer in a child process, the main window, connect) in a fresh interpreter
and prints, from the interpreter's start: the window shown, and the virtual
digitizer connected (its identity read over the serial protocol) -- "usable".
Baseline in the same run, also in a fresh interpreter: ``import
PySide6.QtWidgets`` and a QApplication with an empty window shown (what any Qt
program pays).  Each is the median of ``--repeats`` runs, in wall time and in the CPU
time of the GUI process (the child runs on the other core; on a loaded
machine the wall time mostly waits for the niced child); the ratios to the
baseline are the figures to compare across machines.

Needs a display (run under ``xvfb-run -a``).

    xvfb-run -a python benchmarks/bench_startup.py [--repeats 3]
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys

PROBE = r"""
import time, sys
t0 = time.perf_counter()
import reflectlab.app.main as entry
args = entry.build_parser().parse_args(["--settings", sys.argv[1], "--sim-size", "320x240"])
start = getattr(entry, "start_bench", None)   # absent in code from before issue 15
bench = start(args) if start else None        # as app.main.main: the child first
from PySide6.QtWidgets import QApplication
from PySide6.QtCore import QTimer
app = QApplication.instance() or QApplication(sys.argv[:1])
w = entry.create_window(args, confirm_close=False, bench=bench) if start else entry.create_window(args, confirm_close=False)
w.show()
app.processEvents()
shown = time.perf_counter() - t0
shown_cpu = time.process_time()
out = {}
def on_identity(text):
    out["usable"] = time.perf_counter() - t0
    out["cpu"] = time.process_time()
    QTimer.singleShot(0, app.quit)
w.device_panel.controller.identityChanged.connect(on_identity)
if w.device_panel.controller.identity is not None:
    on_identity("")
QTimer.singleShot(60000, app.quit)
app.exec()
print(f"shown {shown:.3f} usable {out.get('usable', float('nan')):.3f} shown_cpu {shown_cpu:.3f} "
      f"usable_cpu {out.get('cpu', float('nan')):.3f}")
w.close()
"""

BASELINE = r"""
import time, sys
t0 = time.perf_counter()
from PySide6.QtWidgets import QApplication, QMainWindow
app = QApplication(sys.argv[:1])
w = QMainWindow(); w.resize(800, 600); w.show(); app.processEvents()
print(f"shown {time.perf_counter() - t0:.3f} shown_cpu {time.process_time():.3f}")
"""


def run(code: str, *args: str, root: str = "") -> dict:
    """Seconds from the fresh interpreter's first statement, as printed by ``code``.

    ``root``: a folder holding a ``reflectlab`` package to run instead of the installed one.
    """
    import os

    env = dict(os.environ)
    if root:
        env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=180,
                         env=env)
    line = [x for x in out.stdout.splitlines() if x.startswith("shown")]
    if not line:
        raise SystemExit(f"the probe failed:\n{out.stdout}\n{out.stderr[-2000:]}")
    parts = line[-1].split()
    return {parts[i]: float(parts[i + 1]) for i in range(0, len(parts), 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--before", metavar="DIR", help="also measure the code in DIR (a folder holding a "
                    "'reflectlab' package, e.g. a symlink to a checkout of an earlier commit)")
    args = ap.parse_args()
    import tempfile

    keys = ("shown", "usable", "shown_cpu", "usable_cpu")
    rows = {k: [] for k in ("base", "base_cpu") + keys + tuple("old_" + k for k in keys)}
    with tempfile.TemporaryDirectory() as d:
        for _ in range(args.repeats):
            b = run(BASELINE)
            rows["base"].append(b["shown"])
            rows["base_cpu"].append(b["shown_cpu"])
            r = run(PROBE, f"{d}/settings.ini")
            for k in keys:
                rows[k].append(r[k])
            if args.before:
                r = run(PROBE, f"{d}/settings_old.ini", root=args.before)
                for k in keys:
                    rows["old_" + k].append(r[k])
    m = {k: statistics.median(v) if v else float("nan") for k, v in rows.items()}
    if args.before:
        print(f"before ({args.before}): window shown wall {m['old_shown']:.2f} s (CPU {m['old_shown_cpu']:.2f} s), "
              f"usable wall {m['old_usable']:.2f} s (CPU {m['old_usable_cpu']:.2f} s); ratios to the baseline: "
              f"shown {m['old_shown'] / m['base']:.1f}, usable {m['old_usable'] / m['base']:.1f}")
    print(f"baseline, import PySide6.QtWidgets + an empty window shown: wall {m['base']:.2f} s, "
          f"CPU {m['base_cpu']:.2f} s (median of {args.repeats})")
    print(f"reflectlab-gui: window shown wall {m['shown']:.2f} s (CPU of the GUI process {m['shown_cpu']:.2f} s), "
          f"usable = virtual digitizer connected: wall {m['usable']:.2f} s (CPU {m['usable_cpu']:.2f} s)")
    print(f"ratios to the baseline: shown {m['shown'] / m['base']:.1f} (CPU {m['shown_cpu'] / m['base_cpu']:.1f}), "
          f"usable {m['usable'] / m['base']:.1f} (CPU {m['usable_cpu'] / m['base_cpu']:.1f})")


if __name__ == "__main__":
    main()
