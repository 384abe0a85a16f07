"""egophi.sim: MuJoCo/MJX label simulator for hand-object contact and force (EgoPHI).

Public API re-exported from the stage modules; see DESIGN.md for the data contracts.
"""

__version__ = "0.1.0"
