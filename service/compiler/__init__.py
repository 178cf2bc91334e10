"""The factor compiler: expressions on manifolds -> CasADi -> native residual/Jacobian kernels."""
