"""Aggregators: the heads that turn a feature map into one global place descriptor.

Contract (all a plugin author needs)
------------------------------------
An aggregator is a :class:`torch.nn.Module` that

* is constructed as ``Cls(in_channels: int, out_dim: int | None = None, **kwargs)``;
  ``in_channels`` is the channel count ``C`` of the feature map it will see, ``out_dim`` the
  descriptor length asked for (``None``: the aggregator's natural size);
* has an integer attribute ``out_dim``: the length ``D`` of the descriptor it returns;
* implements ``forward(x: Tensor[B, C, H, W]) -> Tensor[B, D]`` whose rows are L2-normalised
  (``‖row‖₂ = 1``), differentiable with respect to ``x`` and to its parameters.

Registering
-----------
Inside bev2pr, decorate the class with :func:`register_aggregator`. A third-party package needs no
change to bev2pr: it declares an entry point in the group ``bev2pr.aggregators``::

    [project.entry-points."bev2pr.aggregators"]
    myagg = "mypkg:MyAgg"

and, once installed, ``create_aggregator("myagg", in_channels=320, out_dim=640)`` builds it.
Entry points are imported lazily, on the first call to :func:`list_aggregators`,
:func:`create_aggregator` or :func:`get_aggregator_class`. A plugin that fails in any way (its import
raises anything, ``SystemExit`` included, or it names no ``nn.Module`` class) is skipped with a warning
naming the entry point, its package and the error; asking for it by name raises
:class:`AggregatorNotFoundError` saying why, and :func:`plugin_errors` lists them. A plugin whose name
is already taken (by a built-in or an earlier plugin) is skipped with a warning: built-ins always win,
so an installed package can never silently change what ``"netvlad"`` means.

Built-ins (paper §III-D): ``spoc``, ``netvlad``, ``gem``, ``convap``, ``eigenplaces``, ``mixvpr``.
"""

from bev2pr.aggregators.convap import ConvAP
from bev2pr.aggregators.eigenplaces import EigenPlaces
from bev2pr.aggregators.gem import GeM, gem_pool
from bev2pr.aggregators.mixvpr import MixVPR
from bev2pr.aggregators.netvlad import NetVLAD
from bev2pr.aggregators.registry import (
    ENTRY_POINT_GROUP,
    AggregatorNotFoundError,
    aggregator_title,
    builtin_aggregators,
    create_aggregator,
    get_aggregator_class,
    is_aggregator,
    list_aggregators,
    load_plugins,
    paper_640_options,
    plugin_errors,
    register_aggregator,
)
from bev2pr.aggregators.spoc import SPoC

#: The built-ins' options that give the paper's 640-d descriptor (each class's ``paper_640``, set where it
#: registers): ``create_aggregator(name, C, out_dim=640, **PAPER_640[name])``; for any name, plugins
#: included, :func:`paper_640_options`.
PAPER_640: dict[str, dict] = {name: dict(cls.paper_640) for name, cls in builtin_aggregators().items()}

__all__ = [
    "ENTRY_POINT_GROUP",
    "AggregatorNotFoundError",
    "PAPER_640",
    "ConvAP",
    "EigenPlaces",
    "GeM",
    "MixVPR",
    "NetVLAD",
    "SPoC",
    "aggregator_title",
    "builtin_aggregators",
    "create_aggregator",
    "gem_pool",
    "get_aggregator_class",
    "is_aggregator",
    "list_aggregators",
    "load_plugins",
    "paper_640_options",
    "plugin_errors",
    "register_aggregator",
]
