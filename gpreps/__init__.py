"""gpreps: data-efficient contextual policy search (GPREPS, Kupcsik et al. AAAI 2013)."""

__version__ = "0.1.0"
