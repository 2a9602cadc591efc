"""Bad input to the aggregator registry (bev2pr.aggregators): broken plugins, bad options, unknown names.

Bad input, the contract (tests/conftest.py): every class of it gets one clear error and leaves the user's
files as they were. Each case goes through the real CLI or the public API and asserts on the message and on
what is left on disk. Every new command adds its cases to the test_bad_input_*.py of its area.
"""
import os
import subprocess
import sys
import warnings

import pytest
import torch

import bev2pr.aggregators as aggs
from helpers import re_search

BAD_PLUGINS = {
    "malformed": ("bad_value:Agg:extra!!", "x = 1\n", r"is not of the form 'module:Class'"),
    "exits": ("bad_exit:Agg", "import sys\nsys.exit('usage: tool [-h]')\n", r"called sys\.exit: usage: tool \[-h\]"),
    "raises": ("bad_raise:Agg", "raise RuntimeError('boom')\n", "RuntimeError: boom"),
    "missing": ("bad_missing:Nope", "x = 1\n", "AttributeError"),
    "notaclass": ("bad_func:agg", "def agg():\n    pass\n", "not a torch.nn.Module class"),
    "notamodule": ("bad_cls:Agg", "class Agg:\n    pass\n", "not a torch.nn.Module class"),
}


def test_registry_survives_any_plugin(fake_plugins):
    fake_plugins({k: v[0] for k, v in BAD_PLUGINS.items()},
                 {v[0].split(":")[0]: v[1] for v in BAD_PLUGINS.values()})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        aggs.load_plugins(reload=True)
    assert aggs.create_aggregator("spoc", in_channels=8)(torch.randn(2, 8, 3, 3)).shape == (2, 8)
    texts = [str(w.message) for w in caught]
    for name, (value, _, why) in BAD_PLUGINS.items():
        assert any(f"plugin {name!r}" in t and "package 'badplugins'" in t and re_search(why, t) for t in texts), name
        with pytest.raises(KeyError) as err:
            aggs.create_aggregator(name, in_channels=8)
        assert f"aggregator plugin {name!r} ({name} = {value!r}) from package 'badplugins'" in str(err.value)
        assert re_search(why, str(err.value)) and "available aggregators: convap" in str(err.value)
    assert set(aggs.plugin_errors()) == set(BAD_PLUGINS)
    # Complete and idempotent: loading again gives the same registry.
    first = aggs.list_aggregators()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        aggs.load_plugins(reload=True)
    assert aggs.list_aggregators() == first and "spoc" in first


def test_plugin_calling_sys_exit_on_first_use(fake_plugins, tmp_path):
    """The reported case, in a fresh interpreter: the first use of the registry meets a plugin that exits."""
    fake_plugins({"exits": "bad_exit:Agg"}, {"bad_exit": "import sys\nsys.exit('usage: tool [-h]')\n"})
    code = ("import bev2pr.aggregators as a\n"
            "m = a.create_aggregator('spoc', in_channels=8)\n"
            "print('built', type(m).__name__)\n"
            "try:\n    a.create_aggregator('exits', in_channels=8)\n"
            "except KeyError as e:\n    print('refused:', e)\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "built SPoC" in out.stdout and "usage: tool" not in out.stdout.split("refused:")[0]
    assert "refused: aggregator plugin 'exits' (exits = 'bad_exit:Agg') from package 'badplugins' failed to " \
           "import: called sys.exit: usage: tool [-h]" in out.stdout
    assert "failed to import" in out.stderr  # the warning


def test_interrupted_plugin_import_leaves_the_registry_whole(fake_plugins):
    """A KeyboardInterrupt while importing a plugin goes through, but the registry loads the others first and
    remembers that one as failed: later calls work instead of raising the interrupt again and again."""
    fake_plugins({"good": "ok_plugin:Agg", "zz_interrupt": "bad_kbd:Agg", "zzz_after": "ok_plugin:Agg"},
                 {"ok_plugin": "from torch import nn\nclass Agg(nn.Module):\n    out_dim = 1\n",
                  "bad_kbd": "raise KeyboardInterrupt\n"})
    with warnings.catch_warnings(), pytest.raises(KeyboardInterrupt):
        warnings.simplefilter("ignore")
        aggs.load_plugins(reload=True)
    names = aggs.list_aggregators()  # no second interrupt
    assert {"good", "zzz_after", "spoc"} <= set(names) and "zz_interrupt" not in names
    with pytest.raises(KeyError, match="was interrupted while importing"):
        aggs.create_aggregator("zz_interrupt", in_channels=8)


def test_aggregator_options_checked():
    with pytest.raises(TypeError, match=r"aggregator 'gem' \(bev2pr\.aggregators\.gem\.GeM\) does not accept "
                                        r"in_channels=8, out_dim=None, foo=1: .*; its options: in_channels"):
        aggs.create_aggregator("gem", in_channels=8, foo=1)
    with pytest.raises(TypeError, match="aggregator name must be a string"):
        aggs.create_aggregator(None, in_channels=8)
    with pytest.raises(ValueError, match="in_channels must be a positive int"):
        aggs.create_aggregator("gem", in_channels=True)
    with pytest.raises(ValueError, match="out_dim must be a positive int or None"):
        aggs.create_aggregator("gem", in_channels=8, out_dim=2.5)
    with pytest.raises(ValueError, match=r"GeM needs a finite p > 0"):
        aggs.create_aggregator("gem", in_channels=8, p=float("nan"))
    with pytest.raises(ValueError, match=r"EigenPlaces needs a finite p > 0"):
        aggs.create_aggregator("eigenplaces", in_channels=8, p=0.0)
    with pytest.raises(ValueError, match="NetVLAD num_clusters must be a positive integer, got 0"):
        aggs.create_aggregator("netvlad", in_channels=8, num_clusters=0)


def test_unknown_aggregator_message_is_unquoted():
    with pytest.raises(aggs.AggregatorNotFoundError) as err:
        aggs.create_aggregator("netvlat", in_channels=8)
    assert str(err.value).startswith("unknown aggregator 'netvlat'; available aggregators:")
