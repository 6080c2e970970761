"""The docs' third-party examples (examples/), certified through the adapter at a small size.

Their figures (a random agent from 1,000 starts called safe, on the full verification) are
bench/filter.py's; here the certificate must know the physics and the filter must run."""

import importlib.util
import warnings
from pathlib import Path

import numpy as np
import pytest

import safe_gym

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def example(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# (grid, a state the env can keep safe, one it cannot)
CASES = {"pendulum": ((41, 41), [0.0, 0.0], [1.0, 0.0]),  # upright at rest; 1 rad off, beyond what 2 N m holds
         "mountain_car": ((37, 29), [-0.5, 0.0], [-1.05, -0.04])}  # the valley's floor; rushing at its left end


@pytest.mark.parametrize("name", sorted(CASES))
def test_an_example_env_is_certified_and_filtered_through_the_adapter_alone(name):
    grid, safe, doomed = CASES[name]
    env = example(name).make_env()
    cert = safe_gym.compute_certificate(env, solver=safe_gym.GridSolver(grid), progress=False, verify=False)
    assert cert.value_at(safe) > 0.1 and cert.value_at(doomed) < 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", safe_gym.filters.UnverifiedCertificateWarning)
        filtered = safe_gym.SafetyFilterWrapper(env, cert)
    filtered.reset(seed=0, options={"state": safe})
    _, _, _, _, info = filtered.step(np.asarray(env.action_space.high))
    assert filtered.look.path == "copies" and info["safety"]["predicted_value"] is not None
