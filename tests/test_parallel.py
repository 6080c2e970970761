"""Ray as the backend of the embarrassingly parallel work, on a local cluster of 2 CPUs: the same
seed gives the same delta and the same dataset, bit for bit, on 1 or 2 workers as in process,
and a worker killed mid-shard costs nothing but its rerun."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

ray = pytest.importorskip("ray")
cloudpickle = pytest.importorskip("cloudpickle")

import safe_gym  # noqa: E402
from envs.bicycle import BicycleEnv  # noqa: E402
from reach.dataset import CollectSettings, collect  # noqa: E402
from reach.parallel import Ray, as_executor, run_shards  # noqa: E402

# test-sized verification: beta 1e-2 lets 4,603 rollouts certify epsilon = 1e-3; shards of 2,500
# states (not the 16,384 of a real run) give each run two of them
SETTINGS = safe_gym.VerifySettings(n_samples=5000, epsilons=(1e-2, 1e-3), beta=1e-2)


@pytest.fixture(scope="module")
def cluster():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this file
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(safe_gym.verification, "SHARD", 2500)
        yield
    ray.shutdown()


def _results(cert):
    return [(r.epsilon, r.delta, r.mu, r.k, r.unsafe_samples) for r in cert.verification]


def _certificate(env_id, shape):
    env = gym.make(env_id)
    return env, safe_gym.compute_certificate(env, solver=safe_gym.GridSolver(shape), verify=False, progress=False)


@pytest.mark.parametrize("env_id, shape", [("safe_gym/Bicycle-v0", (9, 9, 5, 9, 5)),
                                           ("safe_gym/SlipCar-v0", (5, 5, 5, 5, 5, 5))], ids=["bicycle", "car"])
def test_the_same_delta_on_1_and_2_workers_as_in_process(cluster, env_id, shape):
    env, cert = _certificate(env_id, shape)
    here = safe_gym.verify(cert, env, SETTINGS, progress=False)
    one = safe_gym.verify(cert, env, SETTINGS, progress=False, backend=Ray(workers=1))
    two = safe_gym.verify(cert, env, SETTINGS, progress=False, backend=Ray(workers=2))
    assert _results(here) == _results(one) == _results(two)
    assert here.threshold == one.threshold == two.threshold  # delta(1e-3), to the bit
    assert np.isfinite(here.threshold) and here.verification[1].unsafe_samples > 0  # a delta rollouts set


class DiesOnce(BicycleEnv):
    """The bicycle, whose worker process dies the first time it simulates in one (the marker
    file says a worker died already)."""

    def __init__(self, marker: str):
        super().__init__()
        self.marker = marker

    def simulate(self, x, u, dt):
        if os.getpid() != self.parent and not os.path.exists(self.marker):
            Path(self.marker).write_text("a worker died here")
            os._exit(1)  # a killed worker: no cleanup, no exception
        return super().simulate(x, u, dt)


def test_a_worker_killed_mid_shard_costs_only_its_rerun(cluster, tmp_path):
    env, cert = _certificate("safe_gym/Bicycle-v0", (9, 9, 5, 9, 5))
    expected = safe_gym.verify(cert, env, SETTINGS, progress=False)
    mortal = DiesOnce(str(tmp_path / "died"))
    mortal.parent = os.getpid()  # the driver never dies: only a Ray worker does
    again = safe_gym.verify(cert, mortal, SETTINGS, progress=False, backend=Ray(workers=2),
                            checkpoint=tmp_path / "rollouts.safetensors")
    assert (tmp_path / "died").exists()  # a worker did die mid-shard
    assert _results(again) == _results(expected) and again.threshold == expected.threshold


def test_the_same_dataset_on_ray_as_in_process(cluster, tmp_path):
    env = gym.make("safe_gym/Bicycle-v0")
    box, problem = safe_gym.EnvBlackBox(env), safe_gym.problem_from_env(env)
    labels = CollectSettings(n_states=1200, n_controls=16, seed=3, chunk_states=300, refine_steps=1)
    here = collect(box, problem, labels, out_dir=tmp_path / "here", progress=False)
    there = collect(box, problem, labels, out_dir=tmp_path / "ray", backend=Ray(workers=2), progress=False)
    for name in ("x", "p", "p_norm", "h", "u", "flow_abs_max"):
        assert torch.equal(getattr(here, name), getattr(there, name)), name
    assert len(here) == len(there) == 1200


def test_ham_nn_labels_on_ray(cluster, tmp_path):
    from reach.ham_nn import HamNNSettings
    from reach.training import FitSettings

    env = gym.make("safe_gym/Bicycle-v0")
    fit = FitSettings(epochs=2, batch_size=256)
    hs = HamNNSettings(n_states=600, n_controls=8, chunk_states=200, hidden=(16,), fit=fit, control_hidden=(16,),
                       control_fit=fit, augment_rounds=0)
    grid = safe_gym.GridSolver((7, 7, 5, 7, 5))
    cert = safe_gym.compute_certificate(env, safe_gym.HamNN(hs, backend=Ray(workers=2)), grid, verify=False,
                                        work_dir=tmp_path / "w", progress=False)
    assert cert.method == "ham-nn" and cert.provenance["ham_nn"]["collect"]["chunks_last_run"] == 3


def test_shards_run_in_process_in_order_and_backends_are_named():
    assert list(run_shards(None, pow, [(2, 3), (3, 2)], ())) == [(0, 8), (1, 9)]
    assert as_executor("local") is None and as_executor("ray") == Ray()
    with pytest.raises(ValueError, match="backend must be one of"):
        as_executor("threads")
    for bad in (0, True, 1.5):  # a bool is an int to Python, not a count of workers
        with pytest.raises(ValueError, match="workers must be a positive integer"):
            Ray(workers=bad)
