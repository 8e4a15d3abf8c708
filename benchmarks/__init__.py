"""Performance benchmarks of torch_incsfa (see docs/performance.md).

Run ``python -m benchmarks.throughput`` for the whole set, side by side in one process;
each module also runs on its own (``python -m benchmarks.scaling --help``).
"""
