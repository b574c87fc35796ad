"""ROS 1/ROS 2 bags and MCAP files -> recorded runs (``python -m host import``)."""

from host.bags.importer import import_bag
from host.bags.mapping import BagMapping, load_mapping

__all__ = ["BagMapping", "import_bag", "load_mapping"]
