"""gpsjax: Guided Policy Search for dexterous in-hand manipulation, in JAX + MuJoCo MJX."""

__version__ = "0.1.0"
