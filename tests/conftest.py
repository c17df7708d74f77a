"""The test session draws figures off-screen (matplotlib's Agg backend), as gpreps-train does,
whatever display the machine has; ``MPLBACKEND`` set by the caller wins."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
