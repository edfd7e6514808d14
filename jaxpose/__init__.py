"""jaxpose: differentiable PPN + MARN 6D object pose estimation in JAX."""
