"""Benchmarks (``python -m harness bench``): ``passes`` times tracer, method and neural-guide passes;
``roofline`` measures the machine's reference rates (GEMM, gather) and each guide's floor.
"""
