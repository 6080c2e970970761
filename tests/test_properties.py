"""Properties under hypothesis: the filter's applied action is always a valid action, and a
certificate survives a save and a load unchanged, whatever (finite) numbers it holds."""

import math
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

pytest.importorskip("hypothesis")  # the dev extra's
from hypothesis import HealthCheck, assume, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from reach.grid import Grid, GridValue
from safe_gym import Certificate, SafetyFilterWrapper

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
# the certificate's box, inside the vehicle's range (speed in (0, 5) m/s, |steering| < pi / 6)
LOW, HIGH = np.array([-5.0, -5.0, 1e-3, -math.pi, -0.5235]), np.array([5.0, 5.0, 4.999, math.pi, 0.5235])


@pytest.fixture(scope="module")
def filtered(small_certificate):
    return SafetyFilterWrapper(gym.make("safe_gym/Bicycle-v0"), small_certificate)


def states():
    return st.tuples(*(st.floats(float(lo), float(hi), allow_nan=False) for lo, hi in zip(LOW, HIGH)))


def actions(scale: float = 1.0):
    return st.tuples(st.floats(-2.0 * scale, 2.0 * scale, allow_nan=False, allow_infinity=False, width=32),
                     st.floats(-1.0 * scale, 1.0 * scale, allow_nan=False, allow_infinity=False, width=32))


@SETTINGS
@given(state=states(), action=actions())
def test_any_valid_action_from_a_safe_state_gives_a_valid_applied_action(filtered, state, action):
    cert = filtered.certificate
    assume(cert.contains_at(state) and cert.value_at(state) >= filtered.threshold)
    filtered.reset(options={"state": list(state)})
    _, reward, _, _, info = filtered.step(np.array(action, dtype=np.float32))
    applied = np.asarray(info["safety"]["applied_action"])
    space = filtered.action_space
    assert np.isfinite(applied).all() and applied.shape == space.shape
    assert space.contains(applied.astype(space.dtype)) and math.isfinite(reward)
    assert np.isfinite(filtered.unwrapped.state).all()


@SETTINGS
@given(state=states(), action=actions(scale=50.0))
def test_an_action_outside_the_space_is_refused_never_applied(filtered, state, action):
    a = np.array(action, dtype=np.float32)
    assume(not filtered.action_space.contains(a))
    filtered.reset(options={"state": list(state)})
    before = filtered.unwrapped.state.copy()
    with pytest.raises(ValueError, match="outside the action space"):
        filtered.step(a)
    assert np.array_equal(filtered.unwrapped.state, before)  # the env did not move


finite = st.floats(allow_nan=False, allow_infinity=False, width=32)
rate = st.floats(1e-12, 1 - 1e-12, exclude_min=True, exclude_max=True)


@SETTINGS
@given(values=st.lists(finite, min_size=9, max_size=9), threshold=st.floats(-1e6, 1e6), epsilon=rate, beta=rate,
       note=st.text(max_size=30))
def test_a_certificate_round_trips_bit_for_bit(values, threshold, epsilon, beta, note):
    problem = {"state_low": [-1.0, -1.0], "state_high": [1.0, 1.0], "control_low": [-1.0], "control_high": [1.0],
               "periodic_dims": [1], "horizon": 1.0, "state_names": None}
    value = GridValue(Grid([-1, -1], [1, 1], (3, 3), periodic_dims=[1]), torch.tensor(values).reshape(3, 3), 1.0)
    cert = Certificate(value, "ham-ca", problem, threshold, epsilon, beta, provenance={"note": note})
    with tempfile.TemporaryDirectory() as tmp:
        back = Certificate.load(cert.save(Path(tmp) / "c.cert"))
        again = Certificate.load(back.save(Path(tmp) / "c.cert", overwrite=True))
    for loaded in (back, again):
        assert torch.equal(loaded.value_function.values, value.values)
        assert (loaded.threshold, loaded.epsilon, loaded.beta) == (threshold, epsilon, beta)
        assert loaded.provenance == {"note": note} and loaded.problem_data == problem
