"""Tests of the example plugin: the aggregator contract, and that bev2pr's registry finds it.

Run them after installing the package: ``pip install -e examples/aggregator_plugin`` then
``pytest examples/aggregator_plugin/tests``.
"""
import warnings

import pytest
import torch
from bev2pr_example_plugin import MACWhiten

NAME = "mac_whiten"


@pytest.mark.parametrize(("out_dim", "expected"), [(None, 8), (8, 8), (5, 5), (12, 12)])
def test_shape_and_unit_rows(out_dim, expected):
    torch.manual_seed(0)
    agg = MACWhiten(8, out_dim=out_dim)
    out = agg(torch.randn(3, 8, 4, 6))
    assert agg.out_dim == expected and out.shape == (3, expected)
    assert torch.allclose(out.norm(dim=1), torch.ones(3), atol=1e-6)


def test_differentiable_in_input_and_parameters():
    agg = MACWhiten(4, out_dim=3)
    x = torch.randn(2, 4, 3, 5, requires_grad=True)
    (agg(x) * torch.randn(2, 3)).sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    assert all(p.grad is not None for p in agg.parameters())


def test_without_whitening_is_normalised_mac():
    x = torch.randn(2, 4, 3, 3)
    ref = torch.nn.functional.normalize(x.amax(dim=(2, 3)), dim=1)
    assert torch.allclose(MACWhiten(4, whiten=False)(x), ref)
    with pytest.raises(ValueError, match="whiten=False"):
        MACWhiten(4, out_dim=3, whiten=False)


def test_rejects_a_wrong_map():
    with pytest.raises(ValueError, match=r"\(B, 4, H, W\)"):
        MACWhiten(4)(torch.randn(2, 5, 3, 3))


def test_registry_lists_and_builds_it():
    """Needs the package installed: the registry reads the entry point from its metadata."""
    import bev2pr.aggregators as aggs

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # other installed plugins may warn; not ours to judge
        aggs.load_plugins(reload=True)
    assert NAME in aggs.list_aggregators(), (
        f"{NAME!r} is not among {aggs.list_aggregators()}; install the package "
        f"(pip install -e examples/aggregator_plugin); {aggs.plugin_errors().get(NAME, '')}")
    assert aggs.get_aggregator_class(NAME) is MACWhiten
    agg = aggs.create_aggregator(NAME, in_channels=320, out_dim=48)  # what BEV2PRModule does
    assert isinstance(agg, MACWhiten) and agg.out_dim == 48
    assert agg(torch.randn(2, 320, 2, 6)).shape == (2, 48)
