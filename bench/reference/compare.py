#!/usr/bin/env python3
"""`just bench-compare`: Skyhook's planner and model benchmarks beside the same computations
in PyTorch (pets_torch.py), in one invocation on one machine, with the ratio Skyhook/PyTorch
of each figure (below 1: Skyhook takes less time; for throughputs the ratio is PyTorch's
time over Skyhook's, so below 1 is again Skyhook ahead).

PyTorch runs from a virtual environment of its own (default ~/.cache/skyhook/torch-venv);
`--install` creates it and installs torch from PyPI (about 5 GB with its CUDA libraries,
which the CPU benchmark does not use). Not part of the test suite.
"""

import argparse
import os
import pathlib
import subprocess
import sys

HERE = pathlib.Path(__file__).resolve().parent
DEFAULT_VENV = pathlib.Path.home() / ".cache" / "skyhook" / "torch-venv"

# (Skyhook's figure, PyTorch's figure, higher is better)
PAIRS = [
    ("planner.cem.plan_p50", "torch.planner.cem.plan_p50", False),
    ("planner.cem.plan_p99", "torch.planner.cem.plan_p99", False),
    ("planner.cem.one_network.plan_p50", "torch.planner.cem.one_network.plan_p50", False),
    ("planner.cem.one_network.plan_p99", "torch.planner.cem.one_network.plan_p99", False),
    ("model.train.throughput_p50", "torch.model.train.throughput_p50", True),
    ("model.test_time_step.50_p50", "torch.model.test_time_step.50_p50", False),
    ("model.test_time_step.200_p50", "torch.model.test_time_step.200_p50", False),
    ("model.test_time_step.1000_p50", "torch.model.test_time_step.1000_p50", False),
]


def run(cmd):
    print("$ " + " ".join(str(c) for c in cmd), file=sys.stderr, flush=True)
    out = subprocess.run(cmd, check=True, stdout=subprocess.PIPE, text=True).stdout
    sys.stdout.write(out)
    sys.stdout.flush()
    figures = {}
    for line in out.splitlines():
        name, sep, rest = line.partition(": ")
        if sep:
            try:
                figures[name] = float(rest.split()[0])
            except (ValueError, IndexError):
                pass
    return figures


def python_with_torch(venv, install):
    python = venv / "bin" / "python"
    has_torch = python.exists() and subprocess.run(
        [python, "-c", "import torch"], capture_output=True).returncode == 0
    if has_torch:
        return python
    if not install:
        sys.exit(f"no PyTorch in {venv}: run `just bench-compare --install` to create it "
                 "(pip install torch from PyPI, about 5 GB)")
    subprocess.run([sys.executable, "-m", "venv", venv], check=True)
    subprocess.run([python, "-m", "pip", "install", "--quiet", "torch", "numpy"], check=True)
    return python


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--skyhook", required=True, help="the skyhook binary")
    parser.add_argument("--venv", type=pathlib.Path,
                        default=pathlib.Path(os.environ.get("SKYHOOK_TORCH_VENV", DEFAULT_VENV)))
    parser.add_argument("--install", action="store_true",
                        help="create the virtual environment and install torch if missing")
    parser.add_argument("--plans", type=int, default=100)
    args = parser.parse_args()
    python = python_with_torch(args.venv, args.install)
    threads = os.cpu_count() or 1

    figures = run([args.skyhook, "bench", "planner", "--plans", str(args.plans)])
    figures |= run([args.skyhook, "bench", "model", "--transitions", "4000", "--max-epochs", "5"])
    figures |= run([python, HERE / "pets_torch.py", "--threads", str(threads),
                    "--plans", str(args.plans)])

    print(f"\n{'figure':40} {'skyhook':>12} {'pytorch':>12} {'skyhook/pytorch':>16}")
    for ours, theirs, higher_is_better in PAIRS:
        a, b = figures.get(ours), figures.get(theirs)
        if a is None or b is None:
            print(f"{ours:40} {'missing' if a is None else f'{a:12.3f}'} "
                  f"{'missing' if b is None else f'{b:12.3f}'}")
            continue
        ratio = b / a if higher_is_better else a / b
        print(f"{ours:40} {a:12.3f} {b:12.3f} {ratio:16.2f}")
    print("(ratios are of time: for throughput, PyTorch's rate over Skyhook's inverted)")


if __name__ == "__main__":
    main()
