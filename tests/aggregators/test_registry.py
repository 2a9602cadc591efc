"""The aggregator registry: names, errors and entry-point plugins."""
import subprocess
import sys
import textwrap
import warnings

import pytest
import torch

import bev2pr.aggregators as aggs

GOOD = """
import torch
import torch.nn.functional as F
from torch import nn

class MaxAgg(nn.Module):
    def __init__(self, in_channels, out_dim=None):
        super().__init__()
        self.out_dim = in_channels
    def forward(self, x):
        return F.normalize(x.amax(dim=(2, 3)), dim=1)
"""


def test_unknown_name_lists_available():
    with pytest.raises(KeyError) as err:
        aggs.create_aggregator("netvlat", in_channels=8)
    for name in ["netvlad", "gem", "mixvpr"]:
        assert name in str(err.value)


def test_names_case_insensitive():
    assert isinstance(aggs.create_aggregator("NetVLAD", 8, num_clusters=2), aggs.NetVLAD)
    assert isinstance(aggs.create_aggregator("conv-ap".replace("-", ""), 8, out_dim=32), aggs.ConvAP)


def test_plugin_discovered(fake_plugins):
    fake_plugins({"maxagg": "myplug_good:MaxAgg"}, {"myplug_good": GOOD})
    aggs.load_plugins(reload=True)
    assert "maxagg" in aggs.list_aggregators()
    agg = aggs.create_aggregator("maxagg", in_channels=4)
    x = torch.randn(2, 4, 3, 3)
    assert torch.allclose(agg(x).norm(dim=1), torch.ones(2))


def test_broken_plugin_warns_and_others_work(fake_plugins):
    fake_plugins(
        {"broken": "myplug_broken:Agg", "maxagg2": "myplug_good2:MaxAgg"},
        {"myplug_broken": "raise ImportError('no such thing')\n", "myplug_good2": GOOD},
    )
    with pytest.warns(RuntimeWarning, match=r"broken = .myplug_broken:Agg.\) from package .badplugins. "
                                            r"failed to import: ImportError: no such thing"):
        aggs.load_plugins(reload=True)
    names = aggs.list_aggregators()
    assert "broken" not in names and "maxagg2" in names and "netvlad" in names
    aggs.create_aggregator("gem", 4)


def test_builtin_wins_name_clash(fake_plugins):
    fake_plugins({"gem": "myplug_clash:MaxAgg"}, {"myplug_clash": GOOD})
    with pytest.warns(RuntimeWarning, match="built-in"):
        aggs.load_plugins(reload=True)
    assert aggs.get_aggregator_class("gem") is aggs.GeM


def test_aggregator_without_out_dim_rejected(fake_plugins):
    src = (
        "from torch import nn\n"
        "class NoDim(nn.Module):\n"
        "    def __init__(self, c, out_dim=None):\n"
        "        super().__init__()\n"
    )
    fake_plugins({"nodim": "myplug_nodim:NoDim"}, {"myplug_nodim": src})
    aggs.load_plugins(reload=True)
    with pytest.raises(TypeError, match="out_dim"):
        aggs.create_aggregator("nodim", 4)


def test_pip_installed_plugin(tmp_path):
    """A separate package declaring the entry point, pip-installed into a target dir, is found."""
    pkg = tmp_path / "src_pkg"
    (pkg / "mypkg").mkdir(parents=True)
    (pkg / "mypkg" / "__init__.py").write_text(textwrap.dedent(GOOD).replace("MaxAgg", "MyAgg"))
    (pkg / "pyproject.toml").write_text(textwrap.dedent("""
        [build-system]
        requires = ["setuptools>=64"]
        build-backend = "setuptools.build_meta"
        [project]
        name = "mypkg"
        version = "0.1"
        [project.entry-points."bev2pr.aggregators"]
        myagg = "mypkg:MyAgg"
    """))
    target = tmp_path / "site"
    with warnings.catch_warnings():
        subprocess.run(
            [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--no-index",
             "--target", str(target), str(pkg)],
            check=True, capture_output=True,
        )
    code = (
        f"import sys; sys.path.insert(0, {str(target)!r})\n"
        "import torch, bev2pr.aggregators as a\n"
        "assert 'myagg' in a.list_aggregators(), a.list_aggregators()\n"
        "m = a.create_aggregator('myagg', in_channels=4)\n"
        "print(type(m).__module__, m(torch.randn(1, 4, 2, 2)).shape)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    assert "mypkg torch.Size([1, 4])" in out.stdout


def test_metadata_lives_with_the_registration(fake_plugins):
    """A built-in's title and 640-d preset are set where it registers; a plugin declares both as class
    attributes; a plugin without them gets its name and no options."""
    assert aggs.aggregator_title("convap") == "Conv-AP" and aggs.aggregator_title("NetVLAD") == "NetVLAD"
    assert aggs.paper_640_options("mixvpr") == {"in_h": 8, "in_w": 22, "out_rows": 4}
    assert aggs.PAPER_640 == {name: aggs.paper_640_options(name) for name in aggs.builtin_aggregators()}
    assert set(aggs.PAPER_640) == {"spoc", "netvlad", "gem", "convap", "eigenplaces", "mixvpr"}
    fake_plugins({"maxagg3": "myplug_meta:MaxAgg", "maxagg4": "myplug_plain:MaxAgg"},
                 {"myplug_meta": GOOD + "\nMaxAgg.title = 'Max-Pool'\nMaxAgg.paper_640 = {'p': 1}\n",
                  "myplug_plain": GOOD})
    aggs.load_plugins(reload=True)
    assert aggs.aggregator_title("maxagg3") == "Max-Pool" and aggs.paper_640_options("maxagg3") == {"p": 1}
    assert aggs.aggregator_title("maxagg4") == "maxagg4" and aggs.paper_640_options("maxagg4") == {}
    with pytest.raises(aggs.AggregatorNotFoundError, match="unknown aggregator 'nope'"):
        aggs.paper_640_options("nope")
