"""The network's inference form: Mish written out, and the traced, frozen module the sampler calls."""
import pytest
import torch

from flowmp.models.field.checkpoint import load_checkpoint
from flowmp.models.field.network import Mish, NetworkConfig, TemporalUNet, inference_module

from .conftest import write_tiny_checkpoint


def test_mish_is_torchs_mish_without_autograd_and_torchs_with_it():
    x = torch.cat([torch.linspace(-120.0, 120.0, 20001), torch.randn(10000) * 3])
    with torch.inference_mode():
        fast = Mish()(x.clone())
    assert torch.isfinite(fast).all()
    assert float((fast - torch.nn.functional.mish(x)).abs().max()) < 2e-5   # float32 ulps at |x| ~ 100
    large = x > 20
    assert torch.equal(fast[large], x[large]) and -0.31 < float(fast.min()) < -0.30  # x beyond 20; its minimum -0.3088
    # with autograd the gradient is torch's, and the input is left as it was
    leaf = x[:50].clone().requires_grad_(True)
    Mish()(leaf).sum().backward()
    reference = x[:50].clone().requires_grad_(True)
    torch.nn.functional.mish(reference).sum().backward()
    assert torch.equal(leaf.grad, reference.grad)


@pytest.mark.parametrize("dof, extra", [(2, 0), (7, 0), (2, 6)])
def test_the_traced_network_gives_the_eager_networks_bits_at_any_batch(dof, extra):
    torch.manual_seed(0)
    network = TemporalUNet(NetworkConfig(dof=dof, horizon=32, base_channels=8, embed_dim=16, groups=4,
                                         extra_input_channels=extra)).eval()
    traced = inference_module(network, rows=32)
    channels = 3 * dof + extra
    for rows in (32, 7, 1, 64):
        x, cond = torch.randn(rows, channels, 32), torch.randn(rows, 2 * dof)
        t = torch.rand(rows)
        with torch.inference_mode():
            assert torch.equal(traced(x, t, cond), network(x, t, cond)), rows


def test_a_loaded_model_traces_once_and_samples_with_the_traced_network(tmp_path):
    model = load_checkpoint(write_tiny_checkpoint(tmp_path))
    first = model.inference_network()
    assert isinstance(first, torch.jit.ScriptModule)
    assert model.inference_network() is first
    dof, horizon = model.card.network.dof, model.horizon
    x, t, cond = torch.randn(5, 3 * dof, horizon), torch.full((5,), 0.3), torch.randn(5, 2 * dof)
    with torch.inference_mode():
        assert torch.equal(first(x, t, cond), model.network(x, t, cond))
