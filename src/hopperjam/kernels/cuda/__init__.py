"""CUDA kernels (numba.cuda) for many hopper replicas stepped together.

Importing this package imports ``numba.cuda``; set ``NUMBA_ENABLE_CUDASIM=1``
*before* the first ``from numba import cuda`` in the process to run the kernels on
the CPU with numba's CUDA simulator. Only :mod:`hopperjam.engines.cuda` imports it.
"""
