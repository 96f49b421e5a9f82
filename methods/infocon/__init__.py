"""InfoCon (ICLR 2024) and its ablations as registered labellers (see labeller.py)."""

from methods.infocon.config import PRESETS, InfoConConfig
from methods.infocon.labeller import InfoConLabeller
from methods.infocon.model import InfoCon

__all__ = ["PRESETS", "InfoCon", "InfoConConfig", "InfoConLabeller"]
