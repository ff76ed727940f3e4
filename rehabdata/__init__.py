"""rehabdata: open software for low-cost home upper-limb rehabilitation robots."""

__version__ = "0.1.0"
