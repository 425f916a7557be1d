"""Peer implementations (CasADi + IPOPT, scipy SLSQP) for benchmarks/compare_peers.py."""
