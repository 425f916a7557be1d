"""Textbook optimal control problems with published optima, written from the mathematics of Betts,
*Practical Methods for Optimal Control* (2010) and Dolan, More and Munson, *Benchmarking Optimization
Software with COPS 3.0* (2004). Tests and `benchmarks/textbook.py` solve them against those optima.
"""
