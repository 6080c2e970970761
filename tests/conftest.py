import gymnasium as gym
import pytest
import torch

import safe_gym
from envs.bicycle import BicycleEnv


@pytest.fixture(autouse=True, scope="session")
def _test_sized_verification():
    """compute_certificate verifies the bicycle with 30,000 rollouts in the tests, not its 300,000
    (a minute each): the tests check what verification does, not its size."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(BicycleEnv, "verify_samples", 30_000)
        yield


@pytest.fixture
def bicycle():
    return gym.make("safe_gym/Bicycle-v0")


@pytest.fixture
def paper_bicycle():
    """The paper's system: vehicle limits outside the box, so f = the equations in it."""
    return gym.make("safe_gym/Bicycle-v0", envelope="paper")


@pytest.fixture
def bicycle_problem(bicycle):
    return safe_gym.problem_from_env(bicycle)


@pytest.fixture
def pairs(bicycle_problem):
    """10,000 random (x, p): states uniform in the box, costates normal, float64."""
    gen = torch.Generator().manual_seed(7)
    x = bicycle_problem.state_box.sample(10_000, generator=gen, dtype=torch.float64)
    p = torch.randn(10_000, 5, generator=gen, dtype=torch.float64)
    return x, p


@pytest.fixture(scope="session")
def small_certificate():
    """A Ham-CA certificate of the bicycle on a tiny grid (seconds to compute)."""
    env = gym.make("safe_gym/Bicycle-v0")
    return safe_gym.compute_certificate(env, solver=safe_gym.GridSolver((9, 9, 5, 9, 5)), progress=False)


@pytest.fixture(scope="session")
def default_certificates():
    """The bicycle's default certificates of this session, by compute_certificate's verify=."""
    return {}


@pytest.fixture
def shared_default(default_certificates, monkeypatch):
    """safe_gym.compute_certificate, the bicycle's default call computed once a session."""
    real = safe_gym.compute_certificate

    def compute(env, *args, **kwargs):
        default = (not args and set(kwargs) <= {"verify", "progress"} and env.spec is not None
                   and env.spec.id == "safe_gym/Bicycle-v0" and not env.spec.kwargs)
        if not default:
            return real(env, *args, **kwargs)
        key = kwargs.get("verify", "auto")
        if key not in default_certificates:
            default_certificates[key] = real(env, verify=key, progress=False)
        return default_certificates[key].copy(env)

    monkeypatch.setattr(safe_gym, "compute_certificate", compute)
    return compute
