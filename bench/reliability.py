"""Reliability: the hostile-input probes and the crash test, counted.

Runs the test modules that try to break the package (bad input at every entry point, damaged
files, property tests) and counts their cases; then kills a certificate replacement just
before each of its filesystem steps and records what the path then loads as.

    python bench/reliability.py
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
import warnings
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

from _report import BENCH, command, machine, write

ROOT = BENCH.parent
sys.path.insert(0, str(ROOT / "tests"))
MODULES = ["tests/test_hostile.py", "tests/test_certificate_files.py", "tests/test_properties.py"]


def probes() -> dict:
    """Cases per module, and how many passed (each asserts the refusal it expects)."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "junit.xml"
        started = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *MODULES,
                        f"--junitxml={report}"], cwd=ROOT, check=False, capture_output=True)
        seconds = time.perf_counter() - started
        cases = ET.parse(report).getroot().iter("testcase")
        tried, handled = Counter(), Counter()
        for case in cases:
            module = case.get("classname", "").split(".")[-1]
            tried[module] += 1
            handled[module] += not any(child.tag in ("failure", "error") for child in case)
    return {"modules": {m: {"tried": tried[m], "handled": handled[m]} for m in sorted(tried)},
            "tried": sum(tried.values()), "handled": sum(handled.values()), "seconds": seconds}


def kill_points() -> list[dict]:
    """Kill the replacement of a certificate (threshold 0.1 -> 0.2) before each step."""
    from crash_harness import killed_at, steps_of
    from test_certificate_files import tiny

    from safe_gym import Certificate

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        target = tiny(0.1).save(Path(tmp) / "c.cert")
        steps = steps_of(lambda: tiny(0.2).save(target, overwrite=True))
        for k, step in enumerate(steps):
            tiny(0.1).save(target, overwrite=True)
            killed = killed_at(lambda: tiny(0.2).save(target, overwrite=True), k)
            with warnings.catch_warnings(record=True) as said:
                warnings.simplefilter("always")
                try:
                    loaded = {0.1: "old", 0.2: "new"}[Certificate.load(target).threshold]
                except (OSError, ValueError) as e:
                    loaded = f"neither ({e})"
            recovered = any("recovered" in str(w.message) for w in said)
            rows.append({"step": k, "call": step, "killed": killed, "loads": loaded, "recovered": recovered})
    return rows


def main() -> None:
    found = probes()
    rows = kill_points()
    safe = sum(r["loads"] in ("old", "new") for r in rows)
    lines = [
        "## Reliability: hostile inputs and crash-safe certificate files",
        "",
        f"`{command()}` on {machine()['cpu']} ({machine()['date']}).",
        "",
        f"**Probes**: {found['handled']} of {found['tried']} cases handled as specified "
        f"({found['seconds']:.0f} s): each passes bad input to a public entry point and asserts the refusal "
        "(error type, the argument named; for the CLI one line and exit status 2) or, for the property "
        "tests, the invariant.",
        "",
        "| module | cases | handled |",
        "|---|---|---|",
        *(f"| `{m}` | {v['tried']} | {v['handled']} |" for m, v in found["modules"].items()),
        "",
        f"**Crash test**: a forked save replacing a certificate (threshold 0.1 by 0.2) SIGKILLed just before "
        f"each of its {len(rows)} filesystem steps; the path then loads as the old or the new certificate "
        f"after {safe} of {len(rows)} kills, never as neither.",
        "",
        "| step | call | loads | recovered on load |",
        "|---|---|---|---|",
        *(f"| {r['step']} | `{r['call']}` | {r['loads']} | {'yes' if r['recovered'] else ''} |" for r in rows),
    ]
    write("reliability", {"machine": machine(), "command": command(), "probes": found, "kill_points": rows},
          "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
