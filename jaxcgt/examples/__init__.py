"""Worked examples, runnable as ``python -m jaxcgt.examples.<name>``."""
