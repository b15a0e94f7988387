"""Warp kernels of shapematch-warp (installed as ``shapematch_warp.kernels``).

Kernels only: the host functions that launch them live in ``shapematch_warp``.
"""
