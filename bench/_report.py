"""Shared by the benchmarks: machine facts, and writing results where people
(bench/results/<name>.md, one page per benchmark, indexed by bench/RESULTS.md) and
machines (bench/results/<name>.json) read them."""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
from datetime import datetime, timezone
from pathlib import Path

import _index  # bench/ is on a bench script's path
import torch

BENCH = Path(__file__).resolve().parent


def add_device(parser: argparse.ArgumentParser) -> None:
    """--device: the torch device the benchmark computes on (the solver, DeepReach, Ham-NN's
    networks); the figures name it (``machine()["gpu"]``)."""
    parser.add_argument("--device", default="cpu", type=device,
                        help="torch device to compute on: cpu (default), cuda, cuda:1, ...")


def device(text: str) -> str:
    """A torch device name this machine has; an argparse error otherwise."""
    try:
        chosen = torch.device(text)
    except (RuntimeError, ValueError) as e:
        raise argparse.ArgumentTypeError(f"--device {text!r}: {e}") from None
    if chosen.type == "cuda" and not torch.cuda.is_available():
        raise argparse.ArgumentTypeError(f"--device {text!r}: torch sees no CUDA device on this machine")
    if chosen.type not in ("cpu", "cuda"):
        raise argparse.ArgumentTypeError(f"--device {text!r}: the benchmarks run on cpu or cuda")
    return str(chosen)


def machine() -> dict:
    """CPU model, cores, threads torch uses, the GPU torch sees (None without one), versions."""
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "gpu": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    }


def command() -> str:
    return "python " + " ".join([os.path.relpath(sys.argv[0], BENCH.parent)] + sys.argv[1:])


def write(name: str, data: dict, markdown: str) -> None:
    """Write results/<name>.json and the page results/<name>.md (the markdown, its plots
    <name>.png and <name>_filter.png where the benchmark drew them), then the index RESULTS.md."""
    out = BENCH / "results"
    out.mkdir(exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(data, indent=2) + "\n")
    page(name, markdown)
    _index.rebuild()


def page(name: str, markdown: str) -> Path:
    """results/<name>.md: a page of its own, its first heading the page's title."""
    text = re.sub(r"^#+ ", "# ", markdown.strip(), count=1)
    plots = [p for p in (f"{name}.png", f"{name}_filter.png") if (BENCH / "results" / p).exists()]
    text += "".join(f"\n\n![{p}]({p})" for p in plots)
    path = BENCH / "results" / f"{name}.md"
    path.write_text(f"{text}\n\n[All benchmarks](../RESULTS.md)\n")
    return path
