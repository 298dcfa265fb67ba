"""solvers_bench: benchmarks of mpcarm, a program of its own next to the package.

``python -m solvers_bench.micro`` times the per-step building blocks (dynamics, the qr
controller step) with one BLAS thread and reports medians and p99.
"""
