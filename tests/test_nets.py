"""The networks: encodings, the support form, SIREN's initialisation, files without pickle."""

import math

import pytest
import torch

from reach.nets import MLP, SIREN, SupportNet, load_net, save_net


def test_mlp_encodes_scaled_and_periodic_inputs():
    net = MLP(3, 1, (4,), low=[0.0, -2.0, -math.pi], high=[10.0, 2.0, math.pi], periodic=[2])
    z = net.encode(torch.tensor([[10.0, 0.0, math.pi]]))
    assert torch.allclose(z, torch.tensor([[1.0, 0.0, -1.0, 0.0]]), atol=1e-6)  # x scaled, then cos, sin
    a, b = net(torch.tensor([[1.0, 1.0, -math.pi]])), net(torch.tensor([[1.0, 1.0, math.pi]]))
    assert torch.allclose(a, b, atol=1e-6)  # the angle wraps
    with pytest.raises(ValueError, match="activation"):
        MLP(3, 1, activation="gelu")


def test_support_net_is_a_max_of_linear_forms():
    net = SupportNet(2, vertices=3, hidden=(8,), scale=[2.0, 1.0])
    x, p = torch.randn(50, 2), torch.randn(50, 2)
    g = net.vertices(x)
    assert g.shape == (50, 3, 2)
    assert torch.allclose(net(x, p), torch.einsum("bkn,bn->bk", g, p).amax(1))
    assert torch.allclose(net(x, 3 * p), 3 * net(x, p), atol=1e-5)


def test_siren_initialisation_follows_the_recipe():
    torch.manual_seed(0)
    net = SIREN(8, width=64, hidden_layers=3)
    first, *rest = net.hidden
    assert first.weight.abs().max() <= 1 / 8
    for layer in [*rest, net.out]:
        assert layer.weight.abs().max() <= math.sqrt(6 / 64) / 30
    assert net(torch.randn(5, 8)).shape == (5,)


@pytest.mark.parametrize("make", [lambda: MLP(3, 2, (5,), periodic=[1]), lambda: SupportNet(2, 2, (4,)),
                                  lambda: SIREN(4, 16, 1)])
def test_round_trip_without_pickle(tmp_path, make):
    net = make()
    save_net(net, tmp_path / "n.safetensors", note="x")
    loaded, meta = load_net(tmp_path / "n.safetensors")
    assert meta == {"note": "x"} and loaded.config == net.config
    for a, b in zip(net.state_dict().values(), loaded.state_dict().values()):
        assert torch.equal(a, b)
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(tmp_path / "plain.safetensors"))  # weights, no architecture
    with pytest.raises(ValueError, match="not a saved network"):
        load_net(tmp_path / "plain.safetensors")
