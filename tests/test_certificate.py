import json
import math
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_gym
from safe_gym import Certificate


def test_round_trip_is_bit_exact(small_certificate, bicycle, tmp_path):
    path = small_certificate.save(tmp_path / "c.cert")
    back = Certificate.load(path, env=bicycle)
    assert torch.equal(back.value_function.values, small_certificate.value_function.values)
    assert back.method == "ham-ca" and back.threshold == small_certificate.threshold
    assert back.problem_data == small_certificate.problem_data
    assert back.provenance == json.loads(json.dumps(small_certificate.provenance))
    x = torch.tensor([[-3.0, 1.0, 2.0, 0.5, 0.1], [4.0, -4.0, 0.5, -2.0, 0.0]], dtype=torch.float64)
    assert torch.equal(back.value(x), small_certificate.value(x))
    assert torch.equal(back.safe_action(x), small_certificate.safe_action(x))


def test_provenance_says_how_it_was_made(small_certificate):
    p = small_certificate.provenance
    assert p["env_id"] == "safe_gym/Bicycle-v0" and p["method"] == "ham-ca" and p["solver"] == "grid"
    assert p["grid_shape"] == [9, 9, 5, 9, 5] and p["package_version"] == safe_gym.__version__
    assert p["solver_info"]["steps"] > 0 and "created" in p


def test_single_state_paths_match_the_batched_ones(small_certificate):
    x = torch.tensor([-3.0, 1.2, 2.2, 0.5, 0.1], dtype=torch.float64)
    assert small_certificate.value_at(x.numpy()) == pytest.approx(float(small_certificate.value(x)[0]), abs=1e-6)
    assert small_certificate.contains_at([7.0, 0, 0, 0, 0]) is False
    assert (small_certificate.safe_action_at(x.numpy()) == small_certificate.safe_action(x)[0].numpy()).all()
    many = small_certificate.problem.state_box.sample(100, generator=torch.Generator().manual_seed(2),
                                                      dtype=torch.float64)
    many[:10, 3] = math.pi - 1e-3  # between the heading axis's last node and its first
    batched = small_certificate.safe_action(many).numpy()
    single = np.array([small_certificate.safe_action_at(s) for s in many.numpy()])
    assert (single == batched).all()
    values = np.array([small_certificate.value_at(s) for s in many.numpy()])
    assert np.allclose(values, small_certificate.value(many).numpy(), atol=1e-6)
    assert (values <= small_certificate.problem.margin(many).numpy() + 1e-12).all()  # V <= l


def test_mismatched_env_raises(small_certificate, tmp_path):
    path = small_certificate.save(tmp_path / "c.cert")
    with pytest.raises(ValueError, match="another problem: env id"):
        Certificate.load(path, env=gym.make("Pendulum-v1"), state_low=(-3.0, -8.0), state_high=(3.0, 8.0),
                         failure_margin=lambda x: x[:, 0], horizon=1.0)
    with pytest.raises(ValueError, match="state_high differ"):
        Certificate.load(path, env=gym.make("safe_gym/Bicycle-v0"), state_high=(6, 5, 5, 3.14159, 0.5236))


def test_edited_truncated_or_missing_files_raise(small_certificate, tmp_path):
    path = small_certificate.save(tmp_path / "c.cert")
    edited = tmp_path / "edited.cert"
    shutil.copytree(path, edited)
    manifest = json.loads((edited / "manifest.json").read_text())
    manifest["threshold"] = 0.5
    (edited / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="edited or damaged"):
        Certificate.load(edited)
    truncated = tmp_path / "truncated.cert"
    shutil.copytree(path, truncated)
    data = (truncated / "value.safetensors").read_bytes()
    (truncated / "value.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="SHA-256 does not match"):
        Certificate.load(truncated)
    with pytest.raises(FileNotFoundError, match="no certificate at"):
        Certificate.load(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="not a certificate directory"):
        Certificate.load(tmp_path)


def test_unbound_certificate_has_no_policy(small_certificate, tmp_path):
    cert = Certificate.load(small_certificate.save(tmp_path / "c.cert"))
    assert cert.value(torch.zeros(5)).shape == (1,)
    with pytest.raises(RuntimeError, match="not bound"):
        cert.safe_action(torch.zeros(5))


def test_compute_certificate_rejects_bad_arguments(bicycle):
    with pytest.raises(ValueError, match="unknown method"):
        safe_gym.compute_certificate(bicycle, method="magic", progress=False)
    with pytest.raises(ValueError, match="unknown solver"):
        safe_gym.compute_certificate(bicycle, solver="magic", progress=False)
    with pytest.raises(ValueError, match="axes for a 5-D state"):
        safe_gym.compute_certificate(bicycle, solver=safe_gym.GridSolver((9, 9)), progress=False)


def test_single_state_inputs_are_checked(small_certificate):
    for bad in ([0.0, 1.0], [float("nan"), 0, 0, 0, 0], [[0.0] * 5]):
        for method in (small_certificate.value_at, small_certificate.contains_at, small_certificate.safe_action_at):
            with pytest.raises(ValueError, match="5 finite numbers"):
                method(bad)


def test_brt_slice_draws_and_rejects_bad_axes(small_certificate, tmp_path):
    from safe_gym.plots import brt_slice

    state = [-3.0, 0.0, 2.0, 0.0, 0.0]
    brt_slice(small_certificate, state, resolution=21, path=tmp_path / "s.png")
    assert (tmp_path / "s.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="two different axes"):
        brt_slice(small_certificate, state, dims=(0, 0))
    with pytest.raises(ValueError, match="two different axes"):
        brt_slice(small_certificate, state[:3])


def test_a_black_box_returning_nan_raises_in_the_safe_action(small_certificate, monkeypatch):
    cert = small_certificate
    monkeypatch.setattr(cert.binding.box, "step_one", lambda x, u: np.full_like(x, np.nan))
    with pytest.raises(RuntimeError, match="non-finite"):
        cert.safe_action_at([-3.0, 1.0, 2.0, 0.0, 0.0])


def test_with_policy_deploys_another_estimators_argmax(small_certificate, bicycle, tmp_path):
    from reach.hamiltonian import GridHamiltonian

    verified = Certificate.load(small_certificate.save(tmp_path / "a.cert"), env=bicycle)
    verified.threshold, verified.epsilon = 0.7, 1e-3
    verified.provenance["verification"] = {"results": []}
    grid = verified.with_policy("grid", nodes=3)
    assert grid.threshold == 0.0 and grid.epsilon is None  # a verification holds for one policy
    assert "verification" not in grid.provenance and grid.provenance["env_id"] == "safe_gym/Bicycle-v0"
    assert grid.policy is not None and "policy='grid'" in repr(grid)
    x = grid.problem.state_box.sample(50, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    p = grid.value_function.grad(x).to(x.dtype)
    brute = GridHamiltonian(safe_gym.EnvBlackBox(bicycle), grid.problem, 3).optimal_control(x, p)
    assert torch.equal(grid.safe_action(x), brute)
    assert (grid.safe_action_at(x[0].numpy()) == brute[0].numpy()).all()
    assert torch.equal(grid.value(x), verified.value(x))
    path = grid.save(tmp_path / "g.cert")
    assert json.loads((path / "manifest.json").read_text())["policy"] == {"method": "grid", "options": {"nodes": 3}}
    back = Certificate.load(path, env=bicycle)
    assert back.policy_spec == grid.policy_spec and torch.equal(back.safe_action(x), brute)
    assert "policy" not in json.loads((tmp_path / "a.cert" / "manifest.json").read_text())
    assert Certificate.load(tmp_path / "a.cert").with_policy("grid").policy is None  # unbound stays unbound
    numpy_nodes = verified.with_policy("grid", nodes=np.int64(3))  # saved as the plain integer
    assert type(numpy_nodes.policy_spec["options"]["nodes"]) is int and numpy_nodes.save(tmp_path / "n.cert")
    for method in ("ham-nn", "nope"):
        with pytest.raises(ValueError, match="a policy comes from a black-box estimator"):
            verified.with_policy(method)
    with pytest.raises(ValueError, match=r"unknown policy options \['node'\]"):
        verified.with_policy("grid", node=3)


def test_values_at_a_batch_are_value_at_each(small_certificate):
    cert = small_certificate
    x = np.random.default_rng(0).uniform(cert.problem_data["state_low"], cert.problem_data["state_high"], (40, 5))
    np.testing.assert_allclose(cert.values_at(x), [cert.value_at(s) for s in x], rtol=0, atol=1e-9)
    inside = cert.contains_many(np.concatenate([x, [[5.5, 0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 9.0, 0.0]]]))
    assert inside[:40].all() and not inside[40] and inside[41]  # the heading wraps: never outside
    for bad in (x[0], np.full((2, 5), np.nan), np.zeros((2, 4))):
        with pytest.raises(ValueError, match="finite numbers"):
            cert.values_at(bad)


def test_value_at_remembers_recent_states_and_forgets_them_on_binding(small_certificate, tmp_path):
    cert = Certificate.load(small_certificate.save(tmp_path / "c.cert"), env=gym.make("safe_gym/Bicycle-v0"))
    x = np.array([-2.9, 0.1, 1.0, 0.2, 0.0])
    first = cert.value_at(x)
    assert cert.value_at(x.copy()) == first  # the remembered answer, by the state's bytes
    nearby = [cert.value_at(x + [0.01 * k, 0, 0, 0, 0]) for k in range(1, 12)]  # more states than it keeps
    assert cert.value_at(x) == first and nearby[0] == cert.value_at(x + [0.01, 0, 0, 0, 0])
    cert.bind(gym.make("safe_gym/Bicycle-v0"), failure_margin=lambda s: s[..., 0] * 0 - 1.0)
    assert cert.value_at(x) == -1.0  # the new problem's l, not the remembered value


def test_safe_states_clear_the_threshold_by_the_margin_and_follow_the_seed(small_certificate):
    cert = small_certificate
    states = cert.safe_states(50, seed=4, margin=0.2)
    assert states.shape == (50, 5) and (cert.values_at(states) >= cert.threshold + 0.2).all()
    assert np.array_equal(states, cert.safe_states(50, seed=4, margin=0.2))
    low, high = np.array(cert.problem_data["state_low"]), np.array(cert.problem_data["state_high"])
    assert ((states >= low) & (states <= high)).all()
    with pytest.raises(ValueError, match="n"):
        cert.safe_states(0)
    with pytest.raises(RuntimeError, match="fewer than 3"):
        cert.safe_states(3, margin=1e6)  # no state is that safe: an error, not a loop


def test_plots_leave_the_backend_to_the_user():
    """A notebook's inline backend shows the BRT slice only if importing the plots keeps it."""
    import subprocess
    import sys

    code = "import matplotlib; matplotlib.use('svg'); import safe_gym.plots; print(matplotlib.get_backend())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "svg"
