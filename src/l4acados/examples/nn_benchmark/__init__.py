"""Benchmark of NN residual models against L4CasADi and the original loop (paper, Fig. 2).

``l4acados bench nn --help``; modules: :mod:`.problem` (the double integrator and the
zero-weight MLP), :mod:`.tools` (the tools and the closed-loop harness), :mod:`.original`
(the replica of the paper's per-stage loop), :mod:`.targets`, :mod:`.report`,
:mod:`.benchmark` (the CLI).
"""
