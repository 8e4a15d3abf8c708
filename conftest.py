"""What `pytest` collects besides tests/: the doctests of the library and of the docs.

Doctests import every module of ``torch_incsfa``. The optional glue modules need their
extra (``torchrl``, ``sklearn``); without it they are skipped here, as their tests in
tests/ skip themselves. ``tests/distributed_worker.py`` is a script the distributed
tests launch (importing it would change torch's thread count), and ``docs/conf.py`` is
Sphinx's configuration, not a module with examples.
"""

from __future__ import annotations

import importlib.util

collect_ignore = ["tests/distributed_worker.py", "docs/conf.py"]
collect_ignore_glob = ["docs/_build/*"]

_OPTIONAL = {
    "torch_incsfa/contrib/torchrl.py": "torchrl",
    "tests/torchrl_batches.py": "torchrl",
    "torch_incsfa/sklearn.py": "sklearn",
    "docs/sklearn.md": "sklearn",
}
collect_ignore += [
    path for path, package in _OPTIONAL.items() if importlib.util.find_spec(package) is None
]


def pytest_report_header(config) -> list[str]:
    """What the numbers of this run depend on: the instruction set of torch's kernels and
    of the native build (see README, "Tested platforms")."""
    import os

    import torch

    from torch_incsfa import _native, backends

    mkl = os.environ.get("MKL_ENABLE_INSTRUCTIONS", "the CPU's")
    build = _native.build_kind() if backends.native.enabled else "not used"
    return [
        f"torch {torch.__version__}: CPU capability {torch.backends.cpu.get_cpu_capability()}, "
        f"MKL instructions {mkl}; torch_incsfa backend {backends.native.mode}, "
        f"native build {build}"
    ]
