"""The benchmarks' --device: a device this machine has, or an argparse error before any work."""

import argparse
import subprocess
import sys
from pathlib import Path

import pytest
import torch

BENCH = Path(__file__).resolve().parents[1] / "bench"
sys.path.insert(0, str(BENCH))
from _report import add_device, device  # noqa: E402

TORCH_BENCHES = ("bicycle_table", "car_table", "deepreach_bicycle", "grid_boundaries", "grid_solver", "quadruped",
                 "table_one", "training")


def test_a_device_is_one_torch_names_and_this_machine_has():
    assert device("cpu") == "cpu"
    for bad in ("gpu0", "tpu"):
        with pytest.raises(argparse.ArgumentTypeError, match="--device"):
            device(bad)
    if not torch.cuda.is_available():
        with pytest.raises(argparse.ArgumentTypeError, match="no CUDA device"):
            device("cuda")
    parser = argparse.ArgumentParser()
    add_device(parser)
    assert parser.parse_args([]).device == "cpu"


REFUSE = """
import contextlib, importlib, io, sys
sys.path.insert(0, sys.argv[1])
for name in sys.argv[2:]:
    sys.argv = [name + ".py", "--device", "cuda"]
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            importlib.import_module(name).main()
    except SystemExit as e:
        assert e.code == 2 and "no CUDA device" in err.getvalue(), (name, e.code, err.getvalue())
    else:
        raise AssertionError(name + " ran on --device cuda without a GPU")
"""


@pytest.mark.skipif(torch.cuda.is_available(), reason="the refusal is for a machine without a GPU")
def test_every_torch_benchmark_refuses_a_device_it_cannot_use_before_any_work():
    done = subprocess.run([sys.executable, "-c", REFUSE, str(BENCH), *TORCH_BENCHES], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
