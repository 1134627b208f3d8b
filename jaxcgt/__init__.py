"""jaxcgt: Coherent Grid Traversal ray tracing in JAX."""
