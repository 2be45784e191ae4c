"""Sparse coders: patches ``x (N, P)`` against a dictionary ``(K, P)`` give codes ``(N, K)``."""
